#!/usr/bin/env python3
"""Load benchmark of the service as deployed for scale-out (not a test): one `flyscan serve
--workers 0` and two `flyscan worker` processes (each running jobs two at a time: four
workers) on one database, driven over loopback through the HTTP API.

1. Uploads: N concurrent tus uploads of random files, a share of them cut off mid-PATCH (the
   client drops the connection partway through a body, then asks the server's offset and
   goes on, as a resuming client does). Each upload carries its SHA-256, which the server
   verifies when the last byte arrives; afterwards every upload must read back `complete`
   with that SHA-256.
2. Jobs: M `validate` jobs (the cheapest real kind: download a tiny simulated capture from
   the object store into a scratch folder and open it with the pipeline's readers) queued
   at once, then drained by the four workers.
3. Checks, in the database itself (sqlite3 / psql): every job `succeeded` on its first
   attempt and was claimed exactly once, no job left queued or running, no upload left
   incomplete.

Two latencies of the jobs: queue wait (`started_at - created_at`: mostly the backlog ahead of
a job) and claim latency, the time from the moment a job was claimable *and* a worker slot
free until the claim (see `claim_latencies`).

The database is migrated once by `flyscan migrate` before the processes start (as deployed:
they refuse a database whose schema is behind).

Prints the figures as a Markdown table row (and the details above it). Started by
bench/load/run.sh, which builds the binary and provides PostgreSQL.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import heapq
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "clients" / "python"))
from flyscan_client import aio, errors  # noqa: E402
from flyscan_client.models import CaptureKind, JobCreate  # noqa: E402

CHUNK = 1 << 20
TERMINAL = ("succeeded", "failed", "cancelled")


def percentile(values: List[float], p: float) -> float:
    """Nearest-rank percentile (p in 0..100) of a non-empty list."""
    ordered = sorted(values)
    rank = max(1, min(len(ordered), int(round(p / 100.0 * len(ordered) + 0.5))))
    return ordered[rank - 1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """The server and the worker processes, each started and stopped by its own PID."""

    def __init__(self, binary: str, work: Path, database_url: str, workers: int, concurrency: int):
        self.binary = binary
        self.work = work
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("FLYSCAN_")},
            "DATABASE_URL": database_url,
            "FLYSCAN_STORE_URL": str(work / "objects"),
            "RUST_LOG": "warn",
        }
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.workers = workers
        self.concurrency = concurrency
        self.procs: List[Tuple[str, subprocess.Popen]] = []

    def _spawn(self, name: str, args: List[str]) -> subprocess.Popen:
        log = open(self.work / f"{name}.log", "ab")
        proc = subprocess.Popen(
            [self.binary, *args], env=self.env, stdin=subprocess.DEVNULL, stdout=log, stderr=log
        )
        self.procs.append((name, proc))
        return proc

    def migrate(self) -> str:
        out = subprocess.run([self.binary, "migrate"], env=self.env, check=True,
                             capture_output=True, text=True)
        return out.stderr.strip()

    def token(self) -> str:
        out = subprocess.run(
            [self.binary, "token", "create", "--project", "load", "--role", "admin",
             "--data", str(self.work / "server")],
            env=self.env, check=True, capture_output=True, text=True,
        )
        return out.stdout.strip()

    def start(self) -> None:
        server = self._spawn(
            "server",
            ["serve", "--workers", "0", "--listen", f"127.0.0.1:{self.port}",
             "--data", str(self.work / "server")],
        )
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                break
            except OSError:
                if server.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"the server did not start; see {self.work}/server.log")
                time.sleep(0.1)
        for i in range(self.workers):
            self._spawn(
                f"worker{i + 1}",
                ["worker", "--data", str(self.work / f"w{i + 1}"),
                 "--concurrency", str(self.concurrency)],
            )

    def alive(self) -> List[str]:
        return [name for name, p in self.procs if p.poll() is None]

    def stop(self) -> None:
        for _, proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for name, proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                print(f"{name} ignored SIGTERM for 30 s: killed", file=sys.stderr)
                proc.kill()
                proc.wait()


def sql(database_url: str, query: str) -> str:
    """One query through the database's own command-line client (not through flyscan)."""
    if database_url.startswith("sqlite:"):
        path = database_url.split("://", 1)[1].split("?", 1)[0]
        cmd = ["sqlite3", "-batch", "-noheader", path, query]
    else:
        cmd = ["psql", database_url, "-tAc", query]
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()


# ---- uploads ----------------------------------------------------------------------------


async def cut_patch(base: str, token: str, upload_id: str, offset: int, data: bytes, cut: int,
                    errors_seen: Counter) -> None:
    """A PATCH whose client goes away after `cut` bytes of the body: a real dropped
    connection (httpx aborts the request mid-body), no checksum, so the server may keep
    what arrived."""

    async def body():
        yield data[:cut]
        await asyncio.sleep(0.05)
        raise ConnectionResetError("the load driver drops the connection")

    headers = {
        "Authorization": f"Bearer {token}",
        "Tus-Resumable": "1.0.0",
        "Content-Type": "application/offset+octet-stream",
        "Upload-Offset": str(offset),
        "Content-Length": str(len(data)),
    }
    async with httpx.AsyncClient(timeout=30) as raw:
        try:
            await raw.patch(f"{base}/v1/uploads/{upload_id}", headers=headers, content=body())
            errors_seen["a cut PATCH was answered"] += 1
        except (httpx.HTTPError, ConnectionResetError):
            errors_seen["disconnects (injected)"] += 1


async def one_upload(client: aio.AsyncClient, base: str, token: str, path: Path, rng: random.Random,
                     disconnect: bool, errors_seen: Counter) -> Tuple[str, str, float]:
    """Uploads `path` (cut off once mid-body when `disconnect`); answers (id, sha256, seconds)."""
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    started = time.monotonic()
    upload_id = await client.create_upload(len(data), filename=path.name, sha256=sha)
    offset = 0
    cut_at = rng.randrange(len(data)) if disconnect else None
    failures = 0
    while offset < len(data):
        chunk = data[offset:offset + CHUNK]
        if cut_at is not None and offset <= cut_at < offset + len(chunk):
            await cut_patch(base, token, upload_id, offset, chunk, cut_at - offset, errors_seen)
            cut_at = None
            offset = await client.upload_offset(upload_id)
            continue
        try:
            offset = await client.upload_chunk(upload_id, offset, chunk)
            failures = 0
        except errors.FlyscanError as e:
            errors_seen[f"PATCH: {type(e).__name__} {getattr(e, 'status', '')}".strip()] += 1
            failures += 1
            if failures > 8:
                raise
            await asyncio.sleep(0.2 * failures)
            offset = await client.upload_offset(upload_id)
    return upload_id, sha, time.monotonic() - started


async def uploads(client: aio.AsyncClient, base: str, token: str, work: Path, n: int, mib: float,
                  disconnect_share: float, errors_seen: Counter) -> Dict[str, object]:
    rng = random.Random(16)
    folder = work / "upload-files"
    folder.mkdir()
    size = int(mib * (1 << 20))
    files = []
    for i in range(n):
        path = folder / f"file{i:03}.bin"
        path.write_bytes(rng.randbytes(size + rng.randrange(1 << 16)))
        files.append(path)
    cut = set(rng.sample(range(n), int(round(n * disconnect_share))))
    started = time.monotonic()
    results = await asyncio.gather(
        *(one_upload(client, base, token, p, random.Random(i), i in cut, errors_seen)
          for i, p in enumerate(files)),
        return_exceptions=True,
    )
    wall = time.monotonic() - started
    done = [r for r in results if not isinstance(r, BaseException)]
    for r in results:
        if isinstance(r, BaseException):
            errors_seen[f"upload failed: {type(r).__name__}: {r}"] += 1
    verified = 0
    for upload_id, sha, _ in done:
        info = await client.upload(upload_id)
        if info.complete and info.sha256 == sha:
            verified += 1
        else:
            errors_seen[f"upload {upload_id} not verified: {info}"] += 1
    total_bytes = sum(p.stat().st_size for p in files)
    seconds = [s for _, _, s in done]
    return {
        "n": n,
        "cut": len(cut),
        "verified": verified,
        "wall": wall,
        "mib_s": total_bytes / (1 << 20) / wall,
        "p50": percentile(seconds, 50) if seconds else float("nan"),
        "p95": percentile(seconds, 95) if seconds else float("nan"),
        "max": max(seconds) if seconds else float("nan"),
        "mib_each": mib,
    }


# ---- jobs -------------------------------------------------------------------------------


def claim_latencies(jobs: List[Tuple[float, float, float]], slots: int) -> List[float]:
    """Claim latency of each job from its (created, claimed, finished) times (seconds, one
    attempt each): the time from the moment the job was claimable and a worker slot was free
    until the claim. The `slots` slots (worker processes x concurrency) are free from the
    first creation; a job's finish frees its slot again. Slots are alike, so claims, in time
    order, take the slot freed earliest (first in, first out): a claim's latency is
    `claimed - max(created, slot free)`. With a backlog this is the worker's own turnaround
    (finish, record, claim the next); with an idle worker it is notice + claim. Queue wait
    (`claimed - created`) adds the time the job waited for a slot."""
    if not jobs:
        return []
    start = min(created for created, _, _ in jobs)
    free = [start] * slots
    heapq.heapify(free)
    out = []
    for created, claimed, finished in sorted(jobs, key=lambda j: j[1]):
        slot_free = heapq.heappop(free)
        out.append(max(0.0, claimed - max(created, slot_free)))
        heapq.heappush(free, finished)
    return out



async def jobs(client: aio.AsyncClient, service: Service, capture_id: str, n: int, timeout: float,
               errors_seen: Counter) -> Dict[str, object]:
    url = service.env["DATABASE_URL"]
    created: List[str] = []
    gate = asyncio.Semaphore(16)

    async def create(i: int) -> None:
        async with gate:
            job = await client.create_job(
                JobCreate(kind="validate", captures=[capture_id]), idempotency_key=f"load-{i}"
            )
            created.append(job.id)

    started = time.monotonic()
    results = await asyncio.gather(*(create(i) for i in range(n)), return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            errors_seen[f"job creation failed: {type(r).__name__}: {r}"] += 1
    queued_in = time.monotonic() - started
    ids = ",".join(f"'{i}'" for i in created)
    deadline = time.monotonic() + timeout
    while True:
        open_jobs = int(sql(url, f"SELECT COUNT(*) FROM jobs WHERE id IN ({ids}) "
                                 "AND state NOT IN ('succeeded', 'failed', 'cancelled')"))
        if open_jobs == 0:
            break
        if time.monotonic() > deadline:
            errors_seen[f"{open_jobs} jobs still open after {timeout:.0f} s"] += 1
            break
        if len(service.alive()) != len(service.procs):
            errors_seen["a process died"] += 1
            break
        await asyncio.sleep(1.0)
    drained_in = time.monotonic() - started

    # Timings from the server's own timestamps.
    wait, e2e, states, timeline = [], [], Counter(), []
    first_created, last_finished = None, None
    for job_id in created:
        job = await client.job(job_id)
        states[job.state.value] += 1
        if job.state.value != "succeeded":
            errors_seen[f"job {job.state.value}: {job.last_error}"] += 1
            continue
        wait.append((job.started_at - job.created_at).total_seconds())
        timeline.append((job.created_at.timestamp(), job.started_at.timestamp(),
                         job.finished_at.timestamp()))
        e2e.append((job.finished_at - job.created_at).total_seconds())
        first_created = min(first_created or job.created_at, job.created_at)
        last_finished = max(last_finished or job.finished_at, job.finished_at)
    span = (last_finished - first_created).total_seconds() if e2e else float("nan")
    claim = claim_latencies(timeline, service.workers * service.concurrency)

    # Exactly once, in the database.
    once = int(sql(url, f"SELECT COUNT(*) FROM jobs WHERE id IN ({ids}) "
                        "AND state = 'succeeded' AND attempt = 1"))
    claimed_not_once = int(sql(url, "SELECT COUNT(*) FROM (SELECT job_id FROM job_events "
                                    f"WHERE kind = 'claimed' AND job_id IN ({ids}) "
                                    "GROUP BY job_id HAVING COUNT(*) <> 1) t"))
    never_claimed = int(sql(url, f"SELECT COUNT(*) FROM jobs j WHERE j.id IN ({ids}) AND NOT "
                                 "EXISTS (SELECT 1 FROM job_events e WHERE e.job_id = j.id "
                                 "AND e.kind = 'claimed')"))
    stuck = int(sql(url, "SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')"))
    return {
        "n": n,
        "created": len(created),
        "queued_in": queued_in,
        "drained_in": drained_in,
        "span": span,
        "jobs_s": len(e2e) / span if e2e else float("nan"),
        "wait_p50": percentile(wait, 50) if wait else float("nan"),
        "wait_p95": percentile(wait, 95) if wait else float("nan"),
        "claim_p50": percentile(claim, 50) if claim else float("nan"),
        "claim_p95": percentile(claim, 95) if claim else float("nan"),
        "claim_max": max(claim) if claim else float("nan"),
        "e2e_p50": percentile(e2e, 50) if e2e else float("nan"),
        "e2e_p95": percentile(e2e, 95) if e2e else float("nan"),
        "e2e_max": max(e2e) if e2e else float("nan"),
        "states": dict(states),
        "once": once,
        "claimed_not_once": claimed_not_once,
        "never_claimed": never_claimed,
        "stuck": stuck,
    }


async def tiny_capture(client: aio.AsyncClient, binary: str, work: Path) -> str:
    """A tiny simulated capture, uploaded file by file; its id once its own validation ran."""
    root = work / "capture"
    subprocess.run(
        [binary, "sim", "--scene", "hall", "--motion", "crane", "--scale", "tiny", "--seed", "3",
         "--give-extrinsic", "-o", str(root)],
        check=True, capture_output=True,
    )
    shutil.rmtree(root / "truth", ignore_errors=True)
    (root / "preview.png").unlink(missing_ok=True)
    capture = await client.upload_capture(root, kind=CaptureKind.AERIAL, name="load")
    if capture.validate_job:
        job = await client.wait_job(capture.validate_job, timeout=300)
        if job.state.value != "succeeded":
            raise SystemExit(f"the capture's own validation failed: {job.last_error}")
    return capture.id


async def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--binary", required=True)
    parser.add_argument("--backend", choices=["sqlite", "postgres"], required=True)
    parser.add_argument("--database-url", help="PostgreSQL (an empty database of its own)")
    parser.add_argument("--uploads", type=int, default=50)
    parser.add_argument("--upload-mib", type=float, default=4.0)
    parser.add_argument("--disconnect-share", type=float, default=0.5)
    parser.add_argument("--jobs", type=int, default=1000)
    parser.add_argument("--worker-processes", type=int, default=2)
    parser.add_argument("--worker-concurrency", type=int, default=2)
    parser.add_argument("--drain-timeout", type=float, default=1800)
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix=f"flyscan-load-{args.backend}-"))
    if args.backend == "sqlite":
        (work / "server").mkdir()
        database_url = f"sqlite://{work / 'server' / 'load.db'}?mode=rwc"
    else:
        if not args.database_url:
            raise SystemExit("--backend postgres needs --database-url")
        database_url = args.database_url
    service = Service(args.binary, work, database_url, args.worker_processes,
                      args.worker_concurrency)
    errors_seen: Counter = Counter()
    try:
        print(f"migrate: {service.migrate()}")
        token = service.token()
        service.start()
        async with aio.AsyncClient(service.url, token, timeout=120) as client:
            up = await uploads(client, service.url, token, work, args.uploads, args.upload_mib,
                               args.disconnect_share, errors_seen)
            capture = await tiny_capture(client, args.binary, work)
            jb = await jobs(client, service, capture, args.jobs, args.drain_timeout, errors_seen)
        incomplete = sql(database_url, "SELECT COUNT(*) FROM uploads WHERE state <> 'completed'")
        died = [n for n, p in service.procs if p.poll() is not None]
    finally:
        service.stop()
    if died:
        errors_seen[f"processes died: {died}"] += 1
    if int(incomplete) != 0:
        errors_seen[f"{incomplete} uploads left incomplete"] += 1
    lost = (up["n"] - up["verified"]) + (jb["n"] - jb["once"])
    print(f"work folder: {work}")
    print(f"uploads: {up}")
    print(f"jobs: {jb}")
    print(f"errors: {dict(errors_seen) or 'none'}")
    print()
    print("| backend | uploads (cut mid-body) | upload MiB/s | upload p50 / p95 / max s "
          "| jobs | jobs/s | claim latency p50 / p95 / max ms | queue wait p50 / p95 s "
          "| end-to-end p50 / p95 / max s "
          "| errors | lost |")
    print(f"| {args.backend} | {up['verified']}/{up['n']} verified ({up['cut']}) "
          f"| {up['mib_s']:.1f} | {up['p50']:.2f} / {up['p95']:.2f} / {up['max']:.2f} "
          f"| {jb['once']}/{jb['n']} once | {jb['jobs_s']:.1f} "
          f"| {jb['claim_p50'] * 1000:.0f} / {jb['claim_p95'] * 1000:.0f} / "
          f"{jb['claim_max'] * 1000:.0f} "
          f"| {jb['wait_p50']:.1f} / {jb['wait_p95']:.1f} "
          f"| {jb['e2e_p50']:.1f} / {jb['e2e_p95']:.1f} / {jb['e2e_max']:.1f} "
          f"| {sum(v for k, v in errors_seen.items() if 'injected' not in k)} | {lost} |")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    unexpected = {k: v for k, v in errors_seen.items() if "injected" not in k}
    return 1 if unexpected or lost or jb["claimed_not_once"] or jb["never_claimed"] else 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
