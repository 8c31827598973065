"""Fixtures: a real ``flyscan serve`` on the embedded default (SQLite, a local folder, two
in-process workers) with tokens of every role, and tiny simulated captures, made once per
session. The binary is ``$FLYSCAN_BIN``, else the workspace's ``target/debug/flyscan`` (or
``$CARGO_TARGET_DIR/debug/flyscan``), which ``cargo test --workspace`` builds; a missing
binary fails the tests that need it, it never skips them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Dict

import pytest

CLIENT_ROOT = Path(__file__).resolve().parents[1]
REPO = CLIENT_ROOT.parents[1]
sys.path.insert(0, str(CLIENT_ROOT))

from flyscan_client import Client, LocalServer, find_binary  # noqa: E402

PROJECT = "pytest"


@pytest.fixture(scope="session")
def binary() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR") or REPO / "target")
    default = target / "debug" / "flyscan"
    try:
        return find_binary(os.environ.get("FLYSCAN_BIN") or default)
    except FileNotFoundError as error:
        pytest.fail(
            f"{error}, or set FLYSCAN_BIN to one (scripts/test runs cargo test first, "
            "which builds target/debug/flyscan)",
            pytrace=False,
        )


@dataclasses.dataclass
class Server:
    url: str
    tokens: Dict[str, str]
    process: LocalServer

    def client(self, role: str = "uploader", **options: object) -> Client:
        return Client(self.url, self.tokens[role], **options)


@pytest.fixture(scope="session")
def server(binary: Path, tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("serve")
    local = LocalServer(binary=binary, data_dir=data, workers=2)
    # Tokens first: the bootstrap command writes the SQLite file the server then opens.
    tokens = {role: local.create_token(PROJECT, role) for role in ("admin", "uploader", "viewer")}
    local.start()
    try:
        yield Server(url=local.url or "", tokens=tokens, process=local)
    finally:
        local.stop()
        if os.environ.get("FLYSCAN_TEST_SHOW_LOG"):
            print(local.log()[-20000:])


def _sim(binary: Path, seed: int, out: Path) -> subprocess.Popen:
    args = [str(binary), "sim", "--scene", "temple", "--motion", "balloon", "--scale", "tiny"]
    args += ["--seed", str(seed), "--give-extrinsic", "-o", str(out)]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="session")
def captures(binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Dict[str, Path]:
    """Four tiny captures: two that rectify (``north``, ``south``), and two that the server
    accepts but whose jobs fail for realistic reasons: ``uncalibrated`` (a rig.json without
    the extrinsic, as before calibration) and ``truncated`` (a scan cut short, as by an
    interrupted copy)."""
    root = tmp_path_factory.mktemp("captures")
    runs = {"north": _sim(binary, 1, root / "north"), "south": _sim(binary, 2, root / "south")}
    for name, run in runs.items():
        _, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, f"flyscan sim for {name} failed:\n{stderr}"
    out = {name: root / name for name in runs}

    uncalibrated = root / "uncalibrated"
    shutil.copytree(out["north"], uncalibrated)
    rig_path = uncalibrated / "rig.json"
    rig = json.loads(rig_path.read_text())
    assert "extrinsic" in rig, f"the simulator's rig.json has no extrinsic: {sorted(rig)}"
    del rig["extrinsic"]
    rig_path.write_text(json.dumps(rig, indent=2))
    out["uncalibrated"] = uncalibrated

    truncated = root / "truncated"
    shutil.copytree(out["south"], truncated)
    scan = truncated / "scan.e57"
    data = scan.read_bytes()
    scan.write_bytes(data[: len(data) // 3])
    out["truncated"] = truncated
    return out
