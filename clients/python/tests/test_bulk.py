"""Bulk rectification end to end: the example script on four tiny captures (two good, one
without its extrinsic, one with a truncated scan), killed once the first job runs and run
again; then the async API over the same state. Each capture's outcome is reported, the good
ones' results are downloaded and verified, and nothing is created twice."""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

import pytest

from flyscan_client import (
    AsyncClient,
    CaptureState,
    ChecksumError,
    JobState,
    Outcome,
    RectifyParams,
    TERMINAL_STATES,
)

CLIENT_ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = CLIENT_ROOT / "examples" / "bulk_rectify.py"
ORDER = ("north", "uncalibrated", "south", "truncated")


@dataclasses.dataclass
class BulkRun:
    out: Path
    state: Path
    paths: List[Path]
    killed_output: str
    rerun: "subprocess.CompletedProcess[str]"
    rerun_seconds: float


def _example(server, out: Path, state: Path, paths: List[Path]) -> List[str]:
    return [
        sys.executable, str(EXAMPLE), "--server", server.url, "--token", server.tokens["uploader"],
        "--out", str(out), "--state", str(state), "--concurrency", "2", *map(str, paths),
    ]


def _env() -> Dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(CLIENT_ROOT), env.get("PYTHONPATH", "")])
    return env


@pytest.fixture(scope="module")
def bulk(server, captures, tmp_path_factory) -> BulkRun:
    root = tmp_path_factory.mktemp("bulk")
    out, state = root / "results", root / "state"
    paths = [captures[name] for name in ORDER]
    first = subprocess.Popen(
        _example(server, out, state, paths), env=_env(),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        with server.client("admin") as admin:
            deadline = time.monotonic() + 300
            while not admin.jobs(kind="rectify", state=JobState.RUNNING).jobs:
                assert first.poll() is None, "the first run ended before it could be interrupted"
                assert time.monotonic() < deadline, "no rectify job started within 300 s"
                time.sleep(0.1)
    finally:
        first.kill()  # as a crash or a closed laptop would: no cleanup at all
        killed_output, _ = first.communicate()
    started = time.monotonic()
    rerun = subprocess.run(
        _example(server, out, state, paths), env=_env(), capture_output=True, text=True,
        timeout=900,
    )
    return BulkRun(out, state, paths, killed_output, rerun, time.monotonic() - started)


def _lines(run: BulkRun) -> Dict[str, str]:
    lines = [line for line in run.rerun.stdout.splitlines() if line.strip()]
    assert len(lines) == len(ORDER), run.rerun.stdout + run.rerun.stderr
    return {line.split(":", 1)[0]: line for line in lines}


def test_the_example_reports_each_capture_and_fails_if_any_failed(bulk: BulkRun):
    lines = _lines(bulk)
    assert bulk.rerun.returncode == 1, bulk.rerun.stdout + bulk.rerun.stderr
    assert lines["north"].startswith("north: succeeded"), lines["north"]
    assert lines["south"].startswith("south: succeeded"), lines["south"]
    assert lines["uncalibrated"].startswith("uncalibrated: failed"), lines["uncalibrated"]
    assert "extrinsic" in lines["uncalibrated"]
    # Refused by validation before its job was asked for, or failed by the job: either way
    # failed, and the reason names the file.
    assert lines["truncated"].startswith("truncated: failed"), lines["truncated"]
    assert "scan.e57" in lines["truncated"]


def test_results_are_downloaded_per_capture_and_verified(server, bulk: BulkRun):
    with server.client("viewer") as viewer:
        for name in ("north", "south"):
            folder = bulk.out / name
            for expected in ("rectified.e57", "trajectory.tum", "calibration.json", "diagnostics.json"):
                assert (folder / expected).is_file(), f"{name}/{expected} missing"
            job_id = _lines(bulk)[name].split("(job ", 1)[1].split(")", 1)[0]
            for artifact in viewer.artifacts(job_id):
                local = folder / artifact.name
                assert hashlib.sha256(local.read_bytes()).hexdigest() == artifact.sha256, local
        assert not list(bulk.out.rglob("*.part")), "a partial download was left behind"
        for name in ("uncalibrated", "truncated"):
            assert not (bulk.out / name).exists()


def test_the_interrupted_run_created_nothing_twice(server, bulk: BulkRun):
    """Each capture was created once and has one rectify job. One exception is the server's,
    not the client's: when the kill lands while the server is writing a capture from files
    (one row, then a row per file), the server drops the request there and keeps a capture
    with some of its files and no validate job. No rerun can complete or adopt that leftover
    (the API cannot add files to a capture or delete one), so it is tolerated here, and must
    be the only kind of duplicate."""
    with server.client("viewer") as viewer:
        per_name: Dict[str, list] = {}
        for capture in viewer.iter_captures():
            if capture.name in ORDER:
                per_name.setdefault(capture.name, []).append(capture)
        rectify_jobs = list(viewer.iter_jobs(kind="rectify", page_size=200))
    assert set(per_name) == set(ORDER)
    for name, found in per_name.items():
        whole = [c for c in found if c.validate_job is not None]
        assert len(whole) == 1, f"{name}: {len(whole)} complete captures"
        for leftover in (c for c in found if c.validate_job is None):
            assert len(leftover.files) < len(whole[0].files), f"{name}: a second whole capture"
        on_name = [j.captures for j in rectify_jobs if set(j.captures) & {c.id for c in found}]
        if name == "truncated" and not on_name:
            continue  # validation refused it before its job was asked for: no job at all
        assert on_name == [[whole[0].id]], f"{name}: {len(on_name)} jobs"


def test_async_submit_many_over_the_same_state_finds_the_same_jobs(server, bulk: BulkRun):
    events = []

    async def again():
        async with AsyncClient(server.url, server.tokens["uploader"]) as client:
            before = [j.id async for j in client.iter_jobs(kind="rectify")]
            results = await client.submit_many(
                bulk.paths, state=bulk.state, download_to=bulk.out, concurrency=4,
                on_progress=events.append,
            )
            after = [j.id async for j in client.iter_jobs(kind="rectify")]
            return before, results, after

    before, results, after = asyncio.run(again())
    assert sorted(before) == sorted(after), "the rerun created jobs"
    by_name = {r.name: r for r in results}
    assert [r.name for r in results] == list(ORDER)
    assert by_name["north"].outcome is Outcome.SUCCEEDED and by_name["north"].ok
    assert by_name["south"].outcome is Outcome.SUCCEEDED
    assert by_name["north"].output_dir == bulk.out / "north"
    assert {p.name for p in by_name["north"].files} >= {"rectified.e57", "trajectory.tum"}
    uncalibrated = by_name["uncalibrated"]
    assert uncalibrated.outcome is Outcome.FAILED and uncalibrated.job is not None
    assert uncalibrated.code == uncalibrated.job.last_error.code
    assert "extrinsic" in (uncalibrated.reason or "")
    truncated = by_name["truncated"]
    assert truncated.outcome is Outcome.FAILED and truncated.code and truncated.reason
    assert "scan.e57" in truncated.reason
    phases = {e.phase for e in events}
    assert phases >= {"job", "done"}
    assert "upload" not in phases, "the rerun uploaded again what the state says is there"
    for result in results:
        assert result.job is None or result.job.id in after


def test_a_jobs_log_events_and_downloads(server, bulk: BulkRun, tmp_path: Path):
    job_id = _lines(bulk)["north"].split("(job ", 1)[1].split(")", 1)[0]
    with server.client("viewer") as viewer:
        events = list(viewer.job_events(job_id))  # a finished job: one snapshot, then the end
        assert [e.state for e in events] == [JobState.SUCCEEDED]
        lines = list(viewer.iter_log(job_id))
        assert lines and lines[0].seq == 0 and any("downloaded capture" in l.line for l in lines)
        artifact = next(a for a in viewer.artifacts(job_id) if a.name == "rectified.e57")
        # A download cut half-way resumes with a Range request.
        whole = (bulk.out / "north" / "rectified.e57").read_bytes()
        dest = tmp_path / "rectified.e57"
        (tmp_path / "rectified.e57.part").write_bytes(whole[: len(whole) // 2])
        reports = []
        viewer.download_artifact(job_id, artifact, dest, progress=lambda d, t: reports.append(d))
        assert dest.read_bytes() == whole and reports[0] > len(whole) // 2
        # A wrong checksum is refused and nothing is left in place.
        forged = dataclasses.replace(artifact, sha256="0" * 64)
        other = tmp_path / "forged.e57"
        with pytest.raises(ChecksumError):
            viewer.download_artifact(job_id, forged, other)
        assert not other.exists() and not (tmp_path / "forged.e57.part").exists()


def test_a_running_job_is_cancelled_live_and_retried(server, bulk: BulkRun):
    with server.client("viewer") as viewer:
        capture_id = next(c.id for c in viewer.iter_captures() if c.name == "south")
    with server.client("uploader") as client:
        job = client.create_job(RectifyParams(captures=[capture_id], baselines=True))
        seen = []
        for snapshot in client.job_events(job.id):
            seen.append(snapshot.state)
            if snapshot.state in (JobState.QUEUED, JobState.RUNNING) and not snapshot.cancel_requested:
                client.cancel_job(job.id)
        assert seen[-1] == JobState.CANCELLED, seen
        retried = client.retry_job(job.id)
        assert retried.state not in TERMINAL_STATES
        client.cancel_job(job.id)
        final = client.wait_job(job.id, timeout=120)
        assert final.state == JobState.CANCELLED


def test_a_cancelled_job_is_reported_cancelled_and_retry_failed_retries(server, bulk: BulkRun):
    """The third outcome: a job cancelled while it runs (here by the script itself, from its
    progress callback) is ``cancelled``; a later run with ``retry_failed`` queues it again."""
    params = RectifyParams(config={})  # other params than the bulk run's: another job

    async def cancelled_then_retried():
        async with AsyncClient(server.url, server.tokens["uploader"]) as client:
            cancelling = []

            def cancel_once(event):
                if event.phase == "job" and event.job is not None and not cancelling:
                    cancelling.append(asyncio.ensure_future(client.cancel_job(event.job.id)))

            (first,) = await client.submit_many(
                [bulk.paths[2]], params=params, state=bulk.state, on_progress=cancel_once
            )
            await asyncio.gather(*cancelling)
            retried = []

            def cancel_retried(event):
                if event.phase == "job" and event.job is not None and not retried:
                    retried.append(event.job)
                    asyncio.ensure_future(client.cancel_job(event.job.id))

            (second,) = await client.submit_many(
                [bulk.paths[2]], params=params, state=bulk.state, retry_failed=True,
                on_progress=cancel_retried,
            )
            return first, second, retried

    first, second, retried = asyncio.run(cancelled_then_retried())
    assert first.outcome is Outcome.CANCELLED, first.summary()
    assert first.reason and first.job is not None
    assert second.job is not None and second.job.id == first.job.id  # the same job, again
    assert retried[0].state not in TERMINAL_STATES, "retry_failed did not queue the job again"
    assert second.outcome is Outcome.CANCELLED


def test_a_capture_validation_refused_fails_with_its_problems(server, captures, tmp_path: Path):
    """Whether validation or the job finds the truncated scan first depends on timing in the
    bulk run; here validation is let finish first, so the refusal path is the one taken."""
    import shutil

    folder = tmp_path / "truncated-validated"
    shutil.copytree(captures["truncated"], folder)
    state = tmp_path / "state"
    with server.client("uploader") as client:
        capture = client.upload_capture(folder, state=state)
        assert capture.validate_job is not None
        validation = client.wait_job(capture.validate_job, timeout=120)
        assert validation.state == JobState.SUCCEEDED  # it ran; what it found is on the capture
        assert client.capture(capture.id).state == CaptureState.INVALID
        (result,) = client.submit_many([folder], state=state)
        assert result.capture_id == capture.id
        assert result.outcome is Outcome.FAILED and result.job is None
        assert result.code == "invalid_capture" and "scan.e57" in (result.reason or ""), result
        assert all(j.captures != [capture.id] for j in client.iter_jobs(kind="rectify"))
