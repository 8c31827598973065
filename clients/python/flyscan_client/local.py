"""Runs a local ``flyscan serve`` on the embedded default (SQLite, a local folder, in-process
workers) from Python: for notebooks that want a private server, for the tests, and for
regenerating the models from a binary.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Union

__all__ = ["LocalServer", "find_binary"]

PathLike = Union[str, "os.PathLike[str]"]

#: Variables that would point ``flyscan`` at a shared database or object store, or change its
#: flags (scripts/test exports some for the Rust tests): a local server inherits none of them.
def _inherited(name: str) -> bool:
    return name != "DATABASE_URL" and not name.startswith("FLYSCAN_")


_SERVING = re.compile(r"serving on (http://\S+)")


def find_binary(binary: Optional[PathLike] = None) -> Path:
    """The ``flyscan`` binary: ``binary``, else ``$FLYSCAN_BIN``, else ``flyscan`` on PATH.

    Raises ``FileNotFoundError`` naming what was looked for, so a missing build is a clear
    failure rather than a skipped test.
    """
    candidates: List[str] = []
    if binary is not None:
        candidates.append(str(binary))
    elif os.environ.get("FLYSCAN_BIN"):
        candidates.append(os.environ["FLYSCAN_BIN"])
    else:
        found = shutil.which("flyscan")
        if found:
            candidates.append(found)
    for candidate in candidates:
        path = Path(candidate)
        if path.is_file() and os.access(path, os.X_OK):
            return path.resolve()
    looked = candidates[0] if candidates else "flyscan on PATH (set FLYSCAN_BIN)"
    raise FileNotFoundError(f"no flyscan binary at {looked}: build it (cargo build -p flyscan)")


class LocalServer:
    """A ``flyscan serve`` child process listening on a free local port.

    Use as a context manager; ``url`` is the base URL once started. Its log goes to
    ``data_dir/serve.log`` (read :meth:`log` when something fails). Tokens are made with the
    ``flyscan token create`` command, the service's bootstrap.
    """

    def __init__(
        self,
        binary: Optional[PathLike] = None,
        data_dir: Optional[PathLike] = None,
        *,
        workers: int = 1,
        startup_timeout: float = 120.0,
        env: Optional[Dict[str, str]] = None,
    ) -> None:
        self.binary = find_binary(binary)
        self._scratch: Optional[tempfile.TemporaryDirectory] = None  # type: ignore[type-arg]
        if data_dir is None:
            self._scratch = tempfile.TemporaryDirectory(prefix="flyscan-serve-")
            data_dir = self._scratch.name
        self.data_dir = Path(data_dir)
        self.workers = workers
        self.startup_timeout = startup_timeout
        self.env = {k: v for k, v in os.environ.items() if _inherited(k)}
        self.env.setdefault("RUST_LOG", "warn,flyscan=info")
        self.env.update(env or {})
        self.url: Optional[str] = None
        self._process: Optional[subprocess.Popen] = None  # type: ignore[type-arg]
        self._log_path = self.data_dir / "serve.log"

    def create_token(self, project: str, role: str, label: str = "") -> str:
        """A new token of ``role`` (``viewer``, ``uploader``, ``admin``) in ``project``."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        args = [str(self.binary), "token", "create", "--project", project, "--role", role]
        args += ["--data", str(self.data_dir)]
        if label:
            args += ["--label", label]
        done = subprocess.run(args, env=self.env, capture_output=True, text=True, timeout=60)
        if done.returncode != 0:
            raise RuntimeError(f"flyscan token create failed: {done.stderr.strip()}")
        return done.stdout.strip()

    def start(self) -> "LocalServer":
        """Starts the server and waits until it reports its address."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = open(self._log_path, "ab")
        args = [str(self.binary), "serve", "--listen", "127.0.0.1:0"]
        args += ["--data", str(self.data_dir), "--workers", str(self.workers)]
        try:
            self._process = subprocess.Popen(
                args, env=self.env, stdin=subprocess.DEVNULL, stdout=log, stderr=log
            )
        finally:
            log.close()
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            found = _SERVING.search(self.log())
            if found:
                self.url = found.group(1).rstrip(".,;")
                return self
            if self._process.poll() is not None:
                raise RuntimeError(
                    f"flyscan serve exited with {self._process.returncode}:\n{self.log()[-4000:]}"
                )
            time.sleep(0.05)
        self.stop()
        raise TimeoutError(f"flyscan serve did not start in {self.startup_timeout} s:\n{self.log()[-4000:]}")

    def log(self) -> str:
        """The server's output so far."""
        try:
            return self._log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def stop(self) -> None:
        """Stops the server (SIGTERM: it finishes requests in hand), killing it after 20 s."""
        process, self._process = self._process, None
        if process is not None and process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None

    def __enter__(self) -> "LocalServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
