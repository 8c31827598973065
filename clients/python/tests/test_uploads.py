"""Resumable uploads against the real server: a script killed mid-upload and started again
continues at the server's offset, a connection that drops after the server stored a chunk
costs no resend, and the whole file's SHA-256 is verified at the end."""

from __future__ import annotations

import asyncio
import hashlib
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from flyscan_client import AsyncClient, ChecksumError, NetworkError, ResumeState

CHUNK = 256 << 10

KILLED_UPLOAD = """
import os, sys
sys.path.insert(0, sys.argv[1])
from flyscan_client import Client
url, token, path, state = sys.argv[2:6]

def progress(sent, total):
    if sent >= total // 2:
        os._exit(17)  # the script dies here: no cleanup, no goodbye to the server

with Client(url, token) as client:
    client.upload_file(path, chunk_size=%d, state=state, progress=progress)
sys.exit("the upload finished before the script was killed")
""" % CHUNK


def _random_file(path: Path, size: int) -> str:
    data = os.urandom(size)
    path.write_bytes(data)
    return hashlib.sha256(data).hexdigest()


def test_an_upload_killed_mid_way_resumes_after_a_restart(server, tmp_path: Path):
    source = tmp_path / "scan.e57"
    sha256 = _random_file(source, 12 * CHUNK + 1234)
    state = tmp_path / "state"
    client_root = Path(__file__).resolve().parents[1]
    run = subprocess.run(
        [sys.executable, "-c", KILLED_UPLOAD, str(client_root), server.url,
         server.tokens["uploader"], str(source), str(state)],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 17, run.stderr
    records = list((state / "uploads").glob("*.json"))
    assert len(records) == 1, "the upload was not recorded as soon as it was created"
    upload_id = ResumeState(state).get("uploads", records[0].stem)["upload_id"]

    reports = []
    with server.client("uploader") as client:
        held = client.upload(upload_id)
        assert not held.complete and 0 < held.offset < held.length
        info = client.upload_file(
            source, chunk_size=CHUNK, state=state, progress=lambda s, t: reports.append(s)
        )
        assert info.id == upload_id, "a second upload was created instead of resuming"
        assert reports[0] == held.offset, "the restart did not begin at the server's offset"
        assert info.complete and info.sha256 == sha256 and info.length == source.stat().st_size
        # Asked again, the completed upload is answered without sending a byte.
        again = client.upload_file(source, chunk_size=CHUNK, state=state)
        assert again.id == upload_id


class _DropAfterSending(httpx.AsyncBaseTransport):
    """Forwards requests, but loses the answer of the n-th PATCH after the server stored
    it, as a connection cut at the worst moment does."""

    def __init__(self, drop_patch: int) -> None:
        self.inner = httpx.AsyncHTTPTransport()
        self.drop_patch = drop_patch
        self.patches = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await self.inner.handle_async_request(request)
        if request.method == "PATCH":
            self.patches += 1
            if self.patches == self.drop_patch:
                await response.aclose()
                raise httpx.ReadError("connection reset by peer", request=request)
        return response

    async def aclose(self) -> None:
        await self.inner.aclose()


def test_a_dropped_connection_continues_from_the_servers_offset(server, tmp_path: Path):
    source = tmp_path / "frames.bin"
    sha256 = _random_file(source, 6 * CHUNK)
    transport = _DropAfterSending(drop_patch=3)
    with server.client("uploader", transport=transport) as client:
        info = client.upload_file(source, chunk_size=CHUNK)
    assert info.complete and info.sha256 == sha256
    # The lost answer's chunk had been stored: asking the offset avoided sending it again.
    assert transport.patches == 6


def test_a_file_that_changes_during_upload_fails_its_checksum(server, tmp_path: Path):
    source = tmp_path / "moving.bin"
    _random_file(source, 4 * CHUNK)
    changed = []

    def change_once(sent: int, total: int) -> None:
        if sent >= CHUNK and not changed:
            with open(source, "r+b") as f:  # same size, other bytes
                f.seek(3 * CHUNK)
                f.write(os.urandom(16))
            changed.append(sent)

    with server.client("uploader") as client:
        with pytest.raises(ChecksumError):
            client.upload_file(source, chunk_size=CHUNK, progress=change_once)


def test_an_archive_is_uploaded_and_unpacked_into_a_capture(server, captures, tmp_path: Path):
    import tarfile

    archive = tmp_path / "north-packed.tar"
    with tarfile.open(archive, "w") as tar:
        tar.add(captures["north"], arcname="north-packed")
    with server.client("uploader") as client:
        capture = client.upload_capture(archive, state=tmp_path / "state")
        assert capture.name == "north-packed"
        assert str(capture.state) in ("open", "valid"), capture
        paths = {f.path for f in capture.files}
        assert {"rig.json", "scan.e57", "frames.csv"} <= paths, sorted(paths)
        # Run again with the same state: the same capture, not a second one.
        again = client.upload_capture(archive, state=tmp_path / "state")
        assert again.id == capture.id


class _CaptureCreationTrouble(httpx.AsyncBaseTransport):
    """Forwards ``POST /v1/captures`` to the server, then either holds the answer for half
    a second (a window to interrupt the client in) or loses it (a connection dropped after
    the server did the work)."""

    def __init__(self, lose_answer: bool) -> None:
        self.inner = httpx.AsyncHTTPTransport()
        self.lose_answer = lose_answer
        self.created = False

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await self.inner.handle_async_request(request)
        if request.method == "POST" and request.url.path == "/v1/captures":
            await response.aread()
            self.created = True
            if self.lose_answer:
                raise httpx.ReadError("connection reset by peer", request=request)
            await asyncio.sleep(0.5)
        return response

    async def aclose(self) -> None:
        await self.inner.aclose()


def _capture_record(state: Path) -> dict:
    records = list((state / "captures").glob("*.json"))
    assert len(records) == 1
    return ResumeState(state).get("captures", records[0].stem) or {}


def test_an_interrupt_during_capture_creation_still_records_the_capture(server, captures, tmp_path):
    """Ctrl-C while the server creates a capture: the request is let finish and recorded,
    so the rerun answers that capture without searching for it."""
    state, name = tmp_path / "state", "south-interrupted"

    async def interrupted_then_again():
        transport = _CaptureCreationTrouble(lose_answer=False)
        async with AsyncClient(server.url, server.tokens["uploader"], transport=transport) as client:
            task = asyncio.ensure_future(client.upload_capture(captures["south"], name=name, state=state))
            while not transport.created:
                await asyncio.sleep(0.01)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        recorded = _capture_record(state).get("capture_id")
        async with AsyncClient(server.url, server.tokens["uploader"]) as client:
            again = await client.upload_capture(captures["south"], name=name, state=state)
            same_name = [c async for c in client.iter_captures() if c.name == name]
        return recorded, again, same_name

    recorded, again, same_name = asyncio.run(interrupted_then_again())
    assert recorded == again.id, "the interrupted creation was not recorded"
    assert [c.id for c in same_name] == [again.id]


def test_a_capture_whose_creation_answer_was_lost_is_found_not_made_again(server, captures, tmp_path):
    state, name = tmp_path / "state", "south-lost-answer"
    transport = _CaptureCreationTrouble(lose_answer=True)
    with server.client("uploader", transport=transport) as client:
        with pytest.raises(NetworkError):
            client.upload_capture(captures["south"], name=name, state=state)
    assert "pending_since" in _capture_record(state) and "capture_id" not in _capture_record(state)
    with server.client("uploader") as client:
        again = client.upload_capture(captures["south"], name=name, state=state)
        same_name = [c for c in client.iter_captures() if c.name == name]
    assert [c.id for c in same_name] == [again.id], "the rerun made a second capture"
    assert _capture_record(state)["capture_id"] == again.id
