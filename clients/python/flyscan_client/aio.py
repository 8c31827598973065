"""The asyncio client of the flyscan API: one method per operation, resumable tus uploads,
live job events over SSE, and artifact downloads that resume and verify SHA-256. Every
operation is written once, here; :class:`flyscan_client.Client` runs these same coroutines
for synchronous code.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import hashlib
import json
import os
from pathlib import Path
from typing import (
    TYPE_CHECKING,
    Any,
    AsyncIterator,
    Callable,
    Dict,
    List,
    Mapping,
    Optional,
    Sequence,
    Type,
    TypeVar,
    Union,
)

import httpx

from . import _codec, _files, _protocol
from ._protocol import IDEMPOTENCY_KEY
from .errors import (
    ChecksumError,
    FlyscanError,
    GoneError,
    NetworkError,
    NotFoundError,
    ProblemError,
    ProtocolError,
)
from .models import (
    PARAMS_KINDS,
    Artifact,
    ArtifactList,
    Capture,
    CaptureCreate,
    CaptureFileRef,
    CaptureKind,
    CaptureList,
    CaptureState,
    Health,
    Job,
    JobCreate,
    JobList,
    JobLog,
    JobParams,
    JobState,
    LogLine,
    Project,
    ProjectCreate,
    ProjectCreated,
    ProjectList,
    Role,
    TokenCreate,
    TokenCreated,
    TokenInfo,
    TokenList,
    UploadInfo,
)
from .state import ResumeState, StateLike, resolve

if TYPE_CHECKING:
    from ._bulk import BulkProgress, CaptureResult

__all__ = ["AsyncClient", "ProgressCallback", "TERMINAL_STATES", "__version__"]

__version__ = "0.1.0"

M = TypeVar("M")

#: ``progress(done_bytes, total_bytes)``, called as a transfer advances (on the event loop's
#: thread: keep it quick).
ProgressCallback = Callable[[int, int], None]

TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})

_DEFAULT_CHUNK = 8 << 20


def _is_terminal(job: Job) -> bool:
    return job.state in TERMINAL_STATES


def _network_error(error: httpx.TransportError, method: str, url: str) -> NetworkError:
    # A connection that was never made cannot have delivered the request.
    sent = not isinstance(error, (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout))
    reason = str(error) or type(error).__name__
    return NetworkError(f"{method} {url}: {reason}", sent=sent)


class AsyncClient:
    """A client of one flyscan server, authenticated by one API token.

    ``retries`` bounds how often a request that failed for a transient reason (the network,
    a 5xx, a retryable problem) is sent again, with exponential backoff; requests that are
    not safe to repeat are sent again only when they certainly never reached the server.
    ``transport`` replaces httpx's (tests inject failures through it).

    Use as ``async with AsyncClient(url, token) as client:`` or call :meth:`aclose`.
    """

    def __init__(
        self,
        base_url: str,
        token: str,
        *,
        timeout: float = 120.0,
        retries: int = 4,
        transport: Optional[httpx.AsyncBaseTransport] = None,
        verify: Union[bool, str] = True,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retries = retries
        # Resume records are per server and per token (uploads belong to its project).
        self._identity = ResumeState.key(self.base_url, hashlib.sha256(token.encode()).hexdigest())
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers={
                "Authorization": f"Bearer {token}",
                "User-Agent": f"flyscan-client-python/{__version__}",
            },
            timeout=httpx.Timeout(timeout, connect=10.0),
            transport=transport,
            verify=verify,
        )

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Closes the connections."""
        await self._http.aclose()

    # ---- requests ----

    async def _send(
        self,
        method: str,
        path: str,
        *,
        json_body: Any = None,
        params: Optional[Mapping[str, Any]] = None,
        headers: Optional[Mapping[str, str]] = None,
        content: Optional[bytes] = None,
        idempotent: Optional[bool] = None,
        retries: Optional[int] = None,
    ) -> httpx.Response:
        """Sends one request, retrying transient failures (up to ``retries``, default the
        client's); answers a 2xx or 304 response or raises the error the answer means."""
        limit = self.retries if retries is None else retries
        if idempotent is None:
            idempotent = method in ("GET", "HEAD", "OPTIONS", "PUT", "DELETE")
        query = {k: v for k, v in (params or {}).items() if v is not None}
        failures = 0
        while True:
            error: FlyscanError
            try:
                response = await self._http.request(
                    method,
                    path,
                    json=json_body,
                    params=query or None,
                    headers=headers,
                    content=content,
                )
            except httpx.TransportError as e:
                error = _network_error(e, method, path)
            else:
                if response.is_success or response.status_code == 304:
                    return response
                error = _protocol.error_from_response(
                    response.status_code, response.headers, response.content
                )
            safe = idempotent or (isinstance(error, NetworkError) and not error.sent)
            if not (error.retryable and safe) or failures >= limit:
                raise error
            failures += 1
            await asyncio.sleep(_protocol.backoff(failures))

    async def _json(self, model: Type[M], method: str, path: str, **kwargs: Any) -> M:
        response = await self._send(method, path, **kwargs)
        try:
            return _codec.from_json(model, response.json())
        except ValueError as e:
            raise ProtocolError(f"{method} {path}: unexpected answer: {e}") from None

    # ---- projects and tokens ----

    async def projects(self) -> List[Project]:
        """The projects the token sees (its own)."""
        return (await self._json(ProjectList, "GET", "/v1/projects")).projects

    async def project(self, project_id: str) -> Project:
        """One project."""
        return await self._json(Project, "GET", f"/v1/projects/{project_id}")

    async def create_project(self, name: str) -> ProjectCreated:
        """Creates a project (admin); the answer holds its first admin token, shown once."""
        body = _codec.to_json(ProjectCreate(name=name))
        return await self._json(ProjectCreated, "POST", "/v1/projects", json_body=body)

    async def tokens(self) -> List[TokenInfo]:
        """The tokens of the caller's project (admin)."""
        return (await self._json(TokenList, "GET", "/v1/tokens")).tokens

    async def create_token(self, role: Union[Role, str], name: str = "") -> TokenCreated:
        """Creates a token in the caller's project (admin); ``token`` is shown only here."""
        body = _codec.to_json(TokenCreate(role=Role(role), name=name))
        return await self._json(TokenCreated, "POST", "/v1/tokens", json_body=body)

    async def delete_token(self, token_id: str) -> None:
        """Revokes a token (admin)."""
        await self._send("DELETE", f"/v1/tokens/{token_id}")

    # ---- uploads (tus 1.0) ----

    async def create_upload(
        self, length: int, *, filename: Optional[str] = None, sha256: Optional[str] = None
    ) -> str:
        """Creates a tus upload of ``length`` bytes and answers its id; ``sha256`` (hex) is
        verified by the server when the last byte arrives."""
        meta = []
        if filename:
            meta.append((_protocol.META_FILENAME, filename))
        if sha256:
            meta.append((_protocol.META_SHA256, sha256))
        headers = {
            **_protocol.tus_headers(),
            _protocol.UPLOAD_LENGTH: str(length),
            _protocol.UPLOAD_METADATA: _protocol.encode_metadata(meta),
        }
        response = await self._send("POST", "/v1/uploads", headers=headers)
        return _protocol.upload_id_from_location(response.headers.get("location"))

    async def upload_offset(self, upload_id: str) -> int:
        """The number of bytes the server holds of an upload (tus HEAD)."""
        response = await self._send(
            "HEAD", f"/v1/uploads/{upload_id}", headers=_protocol.tus_headers()
        )
        return _protocol.parse_offset(response.headers)

    async def upload_chunk(self, upload_id: str, offset: int, chunk: bytes) -> int:
        """Sends ``chunk`` at ``offset`` with its SHA-256 checksum; answers the new offset.
        Not retried here: after a failure the caller asks the server's offset and goes on."""
        headers = {
            **_protocol.tus_headers(),
            "Content-Type": _protocol.OFFSET_OCTET_STREAM,
            _protocol.UPLOAD_OFFSET: str(offset),
            _protocol.UPLOAD_CHECKSUM: _protocol.checksum_header(chunk),
        }
        response = await self._send(
            "PATCH",
            f"/v1/uploads/{upload_id}",
            headers=headers,
            content=chunk,
            idempotent=False,
            retries=0,
        )
        return _protocol.parse_offset(response.headers)

    async def upload(self, upload_id: str) -> UploadInfo:
        """An upload's record: length, offset, and the verified SHA-256 once complete."""
        return await self._json(UploadInfo, "GET", f"/v1/uploads/{upload_id}")

    async def delete_upload(self, upload_id: str) -> None:
        """Terminates an incomplete upload and deletes its bytes (tus termination)."""
        await self._send("DELETE", f"/v1/uploads/{upload_id}", headers=_protocol.tus_headers())

    async def _file_sha256(self, path: Path, state: Optional[ResumeState]) -> str:
        stat = path.stat()
        key = ResumeState.key(str(path.resolve()), stat.st_size, stat.st_mtime_ns)
        if state is not None:
            known = state.get("hashes", key)
            if known and isinstance(known.get("sha256"), str):
                return known["sha256"]
        digest = await asyncio.get_running_loop().run_in_executor(None, _protocol.sha256_file, path)
        if state is not None:
            state.put("hashes", key, {"path": str(path), "sha256": digest})
        return digest

    async def upload_file(
        self,
        path: Union[str, "os.PathLike[str]"],
        *,
        chunk_size: int = _DEFAULT_CHUNK,
        resume: Optional[str] = None,
        state: StateLike = None,
        progress: Optional[ProgressCallback] = None,
        max_retries: int = 8,
    ) -> UploadInfo:
        """Uploads a file resumably and answers the complete, verified upload.

        The file is hashed first (its SHA-256 goes in the upload's metadata and the server
        verifies it at the end); each chunk carries its own checksum. After a failed chunk
        the client asks the server for its offset and goes on from there, up to
        ``max_retries`` consecutive failures. To survive a restarted script, pass ``state``
        (a folder): the upload's id is recorded there as soon as it exists, and a later call
        for the same unchanged file continues it (or reuses it if it completed). ``resume``
        names an upload to continue explicitly.
        """
        path = Path(path)
        store = resolve(state)
        length = path.stat().st_size
        sha256 = await self._file_sha256(path, store)
        key = ResumeState.key(self._identity, str(path.resolve()), length, sha256)
        record = store.get("uploads", key) if store is not None else None
        upload_id = resume or (record or {}).get("upload_id")
        offset = 0
        if upload_id is not None:
            try:
                info = await self.upload(upload_id)
            except (NotFoundError, GoneError):
                info = None  # expired or terminated: start again
            if info is not None and info.length == length and info.sha256 in (None, sha256):
                if info.complete:
                    return info
                offset = info.offset
            else:
                upload_id = None
        if upload_id is None:
            upload_id = await self.create_upload(length, filename=path.name, sha256=sha256)
            if store is not None:
                store.put("uploads", key, {"path": str(path), "upload_id": upload_id})
        if progress:
            progress(offset, length)
        loop = asyncio.get_running_loop()
        failures = 0
        with open(path, "rb") as f:

            def read(at: int, size: int) -> bytes:
                f.seek(at)
                return f.read(size)

            while offset < length:
                chunk = await loop.run_in_executor(
                    None, read, offset, min(max(1, chunk_size), length - offset)
                )
                try:
                    new_offset = await self.upload_chunk(upload_id, offset, chunk)
                except FlyscanError as error:
                    if isinstance(error, ProblemError) and error.code == "file_checksum_mismatch":
                        # The bytes sent are not the file that was hashed: it changed while
                        # being sent (or the disk read back wrong). Start afresh next time.
                        if store is not None:
                            store.delete("uploads", key)
                        raise ChecksumError(
                            str(path), sha256, "other bytes (did the file change while sent?)"
                        ) from error
                    if not _protocol.resumable_upload_error(error) or failures >= max_retries:
                        raise
                    failures += 1
                    await asyncio.sleep(_protocol.backoff(failures))
                    # The server may hold part of the chunk: continue from its offset.
                    try:
                        offset = await self.upload_offset(upload_id)
                    except FlyscanError as head_error:
                        if not head_error.retryable:
                            raise
                    continue
                if not offset < new_offset <= length:
                    raise ProtocolError(f"server offset went from {offset} to {new_offset}")
                offset, failures = new_offset, 0
                if progress:
                    progress(offset, length)
        info = await self.upload(upload_id)
        if not info.complete or info.sha256 != sha256:
            if store is not None:
                store.delete("uploads", key)
            raise ChecksumError(str(path), sha256, info.sha256 or "(incomplete)")
        return info

    # ---- captures ----

    async def create_capture(self, body: CaptureCreate) -> Capture:
        """Creates a capture from complete uploads (``files``, or one ``archive``). Structure
        problems are an :class:`~flyscan_client.UnprocessableError` listing them per file."""
        return await self._json(Capture, "POST", "/v1/captures", json_body=_codec.to_json(body))

    async def capture(self, capture_id: str) -> Capture:
        """One capture with its files and validation state."""
        return await self._json(Capture, "GET", f"/v1/captures/{capture_id}")

    async def captures(self, *, limit: Optional[int] = None, cursor: Optional[str] = None) -> CaptureList:
        """A page of the project's captures, newest first."""
        return await self._json(
            CaptureList, "GET", "/v1/captures", params={"limit": limit, "cursor": cursor}
        )

    async def iter_captures(self, *, page_size: int = 200) -> AsyncIterator[Capture]:
        """Every capture of the project, newest first, page by page."""
        cursor: Optional[str] = None
        while True:
            page = await self.captures(limit=page_size, cursor=cursor)
            for capture in page.captures:
                yield capture
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    async def capture_unpacked(self, capture_id: str, *, timeout: Optional[float] = None) -> Capture:
        """The capture once the server has unpacked its archive (at once for a capture that
        is not ``unpacking``): polls with a growing delay, up to 2 s between looks."""
        deadline = None if timeout is None else asyncio.get_running_loop().time() + timeout
        delay = 0.1
        while True:
            capture = await self.capture(capture_id)
            if capture.state != CaptureState.UNPACKING:
                return capture
            if deadline is not None and asyncio.get_running_loop().time() + delay > deadline:
                raise TimeoutError(f"capture {capture_id} still unpacking after {timeout} s")
            await asyncio.sleep(delay)
            delay = min(delay * 2, 2.0)

    async def upload_capture(
        self,
        path: Union[str, "os.PathLike[str]"],
        *,
        kind: Union[CaptureKind, str] = CaptureKind.AERIAL,
        name: Optional[str] = None,
        state: StateLike = None,
        progress: Optional[ProgressCallback] = None,
        chunk_size: int = _DEFAULT_CHUNK,
        file_concurrency: int = 4,
    ) -> Capture:
        """Uploads a capture folder (file by file) or a .zip/.tar of one, and creates the
        capture; an archive's capture is answered once unpacked (``open`` or ``invalid``).

        ``progress(done, total)`` counts bytes over all files. With ``state`` the whole step
        is resumable: unchanged files continue or reuse their uploads, and a capture already
        created from this folder is answered instead of a new one (even when the script was
        killed between the server creating it and the client recording it).
        """
        path = Path(path)
        kind = CaptureKind(kind)
        name = name or _files.capture_name(path.resolve())
        store = resolve(state)
        key = ResumeState.key(self._identity, str(path.resolve()), kind.value, name)
        stamp = _files.fingerprint(path)
        record = store.get("captures", key) if store is not None else None
        if record and record.get("fingerprint") != stamp:
            record = None  # the folder changed since: a new capture
        if record and record.get("capture_id"):
            try:
                return await self.capture_unpacked(record["capture_id"])
            except NotFoundError:
                record = None
        if path.is_file():
            entries = [(path.name, path.stat().st_size)]
        elif path.is_dir():
            entries = [(rel, size) for rel, size, _ in _files.list_capture_files(path)]
            if not entries:
                raise FileNotFoundError(f"{path} holds no files")
        else:
            raise FileNotFoundError(f"{path}: no such capture folder or archive")
        total = sum(size for _, size in entries)
        sent: Dict[str, int] = {}

        def report(entry: str) -> Optional[ProgressCallback]:
            if progress is None:
                return None

            def update(done: int, _total: int) -> None:
                sent[entry] = done
                progress(sum(sent.values()), total)

            return update

        gate = asyncio.Semaphore(max(1, file_concurrency))

        async def one(entry: str) -> UploadInfo:
            async with gate:
                source = path if path.is_file() else path / entry
                return await self.upload_file(
                    source, chunk_size=chunk_size, state=store, progress=report(entry)
                )

        uploads = await _gather([one(entry) for entry, _ in entries])
        if path.is_file():
            body = CaptureCreate(name=name, kind=kind, archive=uploads[0].id)
        else:
            files = [CaptureFileRef(path=e, upload_id=u.id) for (e, _), u in zip(entries, uploads)]
            body = CaptureCreate(name=name, kind=kind, files=files)
        if record and record.get("pending_since"):
            # A creation was sent before the script stopped: adopt that capture if it exists.
            found = await self._find_created(body, uploads, record["pending_since"])
            if found is not None:
                if store is not None:
                    store.put("captures", key, {"fingerprint": stamp, "capture_id": found.id})
                return await self.capture_unpacked(found.id)
        started = _codec.format_datetime(_dt.datetime.now(_dt.timezone.utc))
        if store is not None:
            store.put("captures", key, {"fingerprint": stamp, "pending_since": started})

        async def create_and_record() -> Capture:
            made = await self.create_capture(body)
            if store is not None:
                store.put("captures", key, {"fingerprint": stamp, "capture_id": made.id})
            return made

        # Shielded from cancellation (Ctrl-C): a creation request cut off mid-way can leave
        # the server with a capture holding some of the files, which no rerun can complete
        # or adopt; letting the request finish and be recorded makes the rerun find it.
        creation = asyncio.ensure_future(create_and_record())
        try:
            capture = await asyncio.shield(creation)
        except asyncio.CancelledError:
            try:
                await asyncio.wait_for(asyncio.shield(creation), timeout=30)
            except Exception:
                pass
            raise
        return await self.capture_unpacked(capture.id)

    async def _find_created(
        self, body: CaptureCreate, uploads: Sequence[UploadInfo], since: str
    ) -> Optional[Capture]:
        """The capture a lost creation request made: same name, kind and files, created
        after ``since`` (less a minute of clock skew), and finished by the server (its
        validation queued; a request the server dropped half-way leaves a capture without).
        None when there is none."""
        after = _codec.parse_datetime(since) - _dt.timedelta(minutes=1)
        want = sorted((f.path, u.sha256) for f, u in zip(body.files, uploads))
        async for capture in self.iter_captures(page_size=50):
            if capture.created_at < after:
                return None
            if capture.name != body.name or capture.kind != body.kind:
                continue
            if body.archive is not None:
                return capture
            whole = capture.validate_job is not None
            if whole and sorted((f.path, f.sha256) for f in capture.files) == want:
                return capture
        return None

    # ---- jobs ----

    async def create_job(
        self,
        params: Union[JobParams, JobCreate],
        *,
        captures: Optional[Sequence[str]] = None,
        idempotency_key: Optional[str] = None,
    ) -> Job:
        """Queues a job.

        ``params`` is a kind's typed params (``RectifyParams(captures=[id])``,
        ``SurveyParams``, ``AlignParams``, ...; the kind follows from the class) or a
        :class:`JobCreate` for any kind (``JobCreate(kind="validate", captures=[id])``).
        ``captures`` overrides the params' own. With an ``idempotency_key``, sending the
        same request again answers the job the first one created (and the client retries
        it safely); the same key with other params is an error.
        """
        if isinstance(params, JobCreate):
            request = params
            if captures is not None:
                request = JobCreate(kind=request.kind, captures=list(captures), params=request.params)
        else:
            kind = PARAMS_KINDS.get(type(params))
            if kind is None:
                raise TypeError(f"{type(params).__name__} is not the params of a job kind")
            body = _codec.to_json(params)
            listed = body.pop("captures", [])
            request = JobCreate(
                kind=kind, captures=list(captures if captures is not None else listed), params=body
            )
        headers = {IDEMPOTENCY_KEY: idempotency_key} if idempotency_key else None
        return await self._json(
            Job,
            "POST",
            "/v1/jobs",
            json_body=_codec.to_json(request),
            headers=headers,
            idempotent=idempotency_key is not None,
        )

    async def job(self, job_id: str) -> Job:
        """One job's status."""
        return await self._json(Job, "GET", f"/v1/jobs/{job_id}")

    async def jobs(
        self,
        *,
        state: Union[JobState, str, None] = None,
        kind: Optional[str] = None,
        parent: Optional[str] = None,
        limit: Optional[int] = None,
        cursor: Optional[str] = None,
    ) -> JobList:
        """A page of the project's jobs, newest first, filtered by state, kind or parent
        (a survey's children); pass ``next_cursor`` as ``cursor`` for the next page."""
        query = {
            "state": JobState(state).value if state is not None else None,
            "kind": kind,
            "parent": parent,
            "limit": limit,
            "cursor": cursor,
        }
        return await self._json(JobList, "GET", "/v1/jobs", params=query)

    async def iter_jobs(
        self,
        *,
        state: Union[JobState, str, None] = None,
        kind: Optional[str] = None,
        parent: Optional[str] = None,
        page_size: int = 200,
    ) -> AsyncIterator[Job]:
        """Every job matching the filters, newest first, page by page."""
        cursor: Optional[str] = None
        while True:
            page = await self.jobs(state=state, kind=kind, parent=parent, limit=page_size, cursor=cursor)
            for job in page.jobs:
                yield job
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    async def job_children(self, parent: str) -> List[Job]:
        """Every child of a job (a survey's rectify jobs)."""
        return [job async for job in self.iter_jobs(parent=parent)]

    async def job_log(self, job_id: str, *, offset: int = 0, limit: Optional[int] = None) -> JobLog:
        """Lines of a job's log from line ``offset``; read on from ``next_offset``."""
        return await self._json(
            JobLog, "GET", f"/v1/jobs/{job_id}/log", params={"offset": offset, "limit": limit}
        )

    async def iter_log(self, job_id: str, *, offset: int = 0) -> AsyncIterator[LogLine]:
        """Every line of a job's log written so far, from line ``offset``."""
        while True:
            page = await self.job_log(job_id, offset=offset)
            for line in page.lines:
                yield line
            if not page.lines or page.next_offset <= offset:
                return
            offset = page.next_offset

    async def cancel_job(self, job_id: str) -> Job:
        """Cancels a job: a queued one at once, a running one when its worker sees it."""
        return await self._json(Job, "POST", f"/v1/jobs/{job_id}/cancel")

    async def retry_job(self, job_id: str) -> Job:
        """Queues a failed or cancelled job again."""
        return await self._json(Job, "POST", f"/v1/jobs/{job_id}/retry")

    async def delete_job(self, job_id: str) -> None:
        """Deletes a finished job with its artifacts and child jobs (admin). A job that has
        not finished, or that one not yet finished reads, raises a 409 (code ``in_use``)."""
        await self._send("DELETE", f"/v1/jobs/{job_id}")

    async def delete_capture(self, capture_id: str) -> None:
        """Deletes a capture with its files and uploads (admin). A capture that a job not
        yet finished uses raises a 409 (code ``in_use``)."""
        await self._send("DELETE", f"/v1/captures/{capture_id}")

    async def job_events(self, job_id: str) -> AsyncIterator[Job]:
        """A job's live status over one SSE connection: a snapshot at once and after every
        change, ending after a terminal state. A dropped connection raises
        :class:`NetworkError`; :meth:`wait_job` reconnects for you."""
        parser = _protocol.SSEParser()
        path = f"/v1/jobs/{job_id}/events"
        try:
            async with self._http.stream(
                "GET", path, headers={"Accept": "text/event-stream"}
            ) as response:
                if not response.is_success:
                    body = await response.aread()
                    raise _protocol.error_from_response(response.status_code, response.headers, body)
                async for chunk in response.aiter_bytes():
                    for event in parser.feed(chunk):
                        if event.event == "error":
                            raise ProtocolError(f"event stream of job {job_id}: {event.data}")
                        if event.event != "job":
                            continue
                        try:
                            job = _codec.from_json(Job, json.loads(event.data))
                        except ValueError as e:
                            raise ProtocolError(f"bad job event: {e}") from None
                        yield job
                        if _is_terminal(job):
                            return
        except httpx.TransportError as e:
            raise _network_error(e, "GET", path) from None
        raise NetworkError(f"the event stream of job {job_id} ended before the job did")

    async def wait_job(
        self,
        job_id: str,
        *,
        on_change: Optional[Callable[[Job], None]] = None,
        timeout: Optional[float] = None,
    ) -> Job:
        """Waits for a job to end and answers its final status, following its events live
        and calling ``on_change`` with every new snapshot. A dropped event stream is
        reopened (with backoff, up to ``retries`` consecutive failures to reconnect).
        Raises ``TimeoutError`` after ``timeout`` seconds."""

        async def follow() -> Job:
            failures = 0
            while True:
                last = await self.job(job_id)
                if on_change:
                    on_change(last)
                if _is_terminal(last):
                    return last
                try:
                    async for job in self.job_events(job_id):
                        failures = 0
                        if job == last:
                            continue  # the stream opens with the snapshot we have
                        last = job
                        if on_change:
                            on_change(job)
                        if _is_terminal(job):
                            return job
                except FlyscanError as error:
                    # A dropped stream (or one the server ended with an error event) is
                    # reopened; a refusal (the job is not ours, the token was revoked) is not.
                    if not (error.retryable or isinstance(error, ProtocolError)):
                        raise
                    failures += 1
                    if failures > 2 * self.retries + 2:
                        raise
                await asyncio.sleep(_protocol.backoff(max(failures, 1)))

        if timeout is None:
            return await follow()
        try:
            return await asyncio.wait_for(follow(), timeout)
        except asyncio.TimeoutError:
            raise TimeoutError(f"job {job_id} did not end within {timeout} s") from None

    # ---- artifacts ----

    async def artifacts(self, job_id: str) -> List[Artifact]:
        """The output files of a job, with sizes and SHA-256."""
        return (await self._json(ArtifactList, "GET", f"/v1/jobs/{job_id}/artifacts")).artifacts

    async def download_artifact(
        self,
        job_id: str,
        artifact: Artifact,
        dest: Union[str, "os.PathLike[str]"],
        *,
        progress: Optional[ProgressCallback] = None,
        max_retries: int = 5,
    ) -> Path:
        """Downloads one artifact to ``dest`` and answers the path.

        Bytes go to ``dest.part`` first, a broken transfer resumes with a ``Range`` request
        (``If-Range`` on the content's hash, so a changed file restarts), and the SHA-256 is
        verified before the file is renamed into place: ``dest`` is either complete and
        verified or absent. A ``dest`` that already holds the right bytes is kept.
        """
        dest = Path(dest)
        loop = asyncio.get_running_loop()
        if dest.is_file() and dest.stat().st_size == artifact.size:
            if await loop.run_in_executor(None, _protocol.sha256_file, dest) == artifact.sha256:
                if progress:
                    progress(artifact.size, artifact.size)
                return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        partial = dest.with_name(dest.name + ".part")
        path = f"/v1/jobs/{job_id}/artifacts/{_protocol.encode_segment(artifact.name)}"
        failures = 0
        while True:
            try:
                await self._fetch_into(path, partial, artifact, progress)
                break
            except FlyscanError as error:
                if not error.retryable or failures >= max_retries:
                    raise
                failures += 1
                await asyncio.sleep(_protocol.backoff(failures))
        actual = await loop.run_in_executor(None, _protocol.sha256_file, partial)
        if actual != artifact.sha256:
            partial.unlink()
            raise ChecksumError(artifact.name, artifact.sha256, actual)
        os.replace(partial, dest)
        return dest

    async def _fetch_into(
        self, path: str, partial: Path, artifact: Artifact, progress: Optional[ProgressCallback]
    ) -> None:
        have = partial.stat().st_size if partial.exists() else 0
        if have > artifact.size:
            have = 0
        if have == artifact.size and have > 0:
            return
        headers = {}
        if have:
            headers = {"Range": f"bytes={have}-", "If-Range": f'"{artifact.sha256}"'}
        try:
            async with self._http.stream("GET", path, headers=headers) as response:
                if not response.is_success:
                    body = await response.aread()
                    raise _protocol.error_from_response(response.status_code, response.headers, body)
                append = response.status_code == 206
                written = have if append else 0
                with open(partial, "ab" if append else "wb") as f:
                    async for chunk in response.aiter_bytes():
                        f.write(chunk)
                        written += len(chunk)
                        if progress:
                            progress(written, artifact.size)
        except httpx.TransportError as e:
            raise _network_error(e, "GET", path) from None
        if written != artifact.size:
            raise NetworkError(f"{artifact.name}: got {written} of {artifact.size} bytes")

    async def download_artifacts(
        self,
        job_id: str,
        directory: Union[str, "os.PathLike[str]"],
        *,
        progress: Optional[ProgressCallback] = None,
    ) -> List[Path]:
        """Downloads every artifact of a job into ``directory`` (names with ``/`` become
        subfolders), each verified; answers the paths. ``progress`` counts all bytes."""
        directory = Path(directory)
        artifacts = await self.artifacts(job_id)
        total = sum(a.size for a in artifacts)
        done = 0
        paths = []
        for artifact in artifacts:
            base = done

            def update(got: int, _size: int, base: int = base) -> None:
                if progress:
                    progress(base + got, total)

            target = _files.safe_join(directory, artifact.name)
            paths.append(await self.download_artifact(job_id, artifact, target, progress=update))
            done += artifact.size
        return paths

    # ---- operations ----

    async def health(self) -> Health:
        """``/healthz``: the server process answers."""
        return await self._json(Health, "GET", "/healthz")

    async def ready(self) -> Health:
        """``/readyz``: whether the database and object store answer (``status`` is
        ``unavailable`` with the failing ``checks`` otherwise)."""
        try:
            response = await self._http.get("/readyz")
        except httpx.TransportError as e:
            raise _network_error(e, "GET", "/readyz") from None
        try:
            return _codec.from_json(Health, response.json())
        except ValueError:
            raise _protocol.error_from_response(
                response.status_code, response.headers, response.content
            ) from None

    async def openapi(self) -> Dict[str, Any]:
        """The server's OpenAPI document."""
        return (await self._send("GET", "/openapi.json")).json()

    # ---- bulk ----

    async def submit_many(
        self,
        captures: Sequence[Union[str, "os.PathLike[str]"]],
        *,
        kind: str = "rectify",
        params: Optional[JobParams] = None,
        capture_kind: Union[CaptureKind, str, None] = None,
        concurrency: int = 2,
        state: StateLike = None,
        download_to: Union[str, "os.PathLike[str]", None] = None,
        retry_failed: bool = False,
        on_progress: Optional[Callable[["BulkProgress"], None]] = None,
    ) -> List["CaptureResult"]:
        """Uploads each capture, runs one ``kind`` job on it (``rectify`` by default, or any
        kind that takes one capture: ``calibrate``, ``validate``, ...) with the same ``params``
        for all, waits for the jobs, downloads each succeeded job's artifacts into
        ``download_to/<capture name>/`` if asked, and answers one :class:`CaptureResult` per
        capture, in the order given.

        At most ``concurrency`` captures are in progress at a time (uploading, queued, running
        or downloading), so a large batch neither floods the queue nor the link. Each capture's
        failure is its own: a capture that the server refuses, whose job fails or whose
        download breaks is reported ``failed`` with its code and reason while the others go on.
        Only a refused token (401/403) raises, since every capture would fail the same way.

        Interrupted and run again with the same ``state`` (default: the user's cache folder,
        see :func:`~flyscan_client.state.default_state_dir`), a run resumes: uploads continue
        at the server's offset, captures and jobs already created are found again rather than
        created twice, finished downloads are kept. With ``retry_failed`` a rerun also retries
        the jobs that failed or were cancelled.
        """
        from ._bulk import submit_many

        return await submit_many(
            self,
            captures,
            kind=kind,
            params=params,
            capture_kind=capture_kind,
            concurrency=concurrency,
            state=state,
            download_to=download_to,
            retry_failed=retry_failed,
            on_progress=on_progress,
        )


async def _gather(coroutines: Sequence[Any]) -> List[Any]:
    """``asyncio.gather`` that cancels the others (and waits for them) when one fails, so no
    upload goes on in the background after the call has raised."""
    tasks = [asyncio.ensure_future(c) for c in coroutines]
    try:
        return list(await asyncio.gather(*tasks))
    except BaseException:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        raise
