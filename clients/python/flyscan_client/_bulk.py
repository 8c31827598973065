"""Bulk processing: one job per capture over many captures, with bounded concurrency, an
outcome per capture, and nothing lost or done twice when the script is interrupted and run
again.

How a rerun finds its work: uploads and captures are recorded in a :class:`ResumeState`
folder (see :mod:`flyscan_client.state`), and each job's ``Idempotency-Key`` is derived from
its capture, kind and params, so creating it again answers the job that exists.
"""

from __future__ import annotations

import asyncio
import dataclasses
import enum
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Sequence, Union

from . import _codec, _files
from .errors import (
    ChecksumError,
    FlyscanError,
    ForbiddenError,
    NetworkError,
    ProblemError,
    UnauthorizedError,
    UnprocessableError,
)
from .models import PARAMS_KINDS, Capture, CaptureKind, CaptureState, Job, JobCreate, JobState
from .state import ResumeState, StateLike, default_state_dir, resolve

if TYPE_CHECKING:
    from .aio import AsyncClient
    from .models import JobParams

__all__ = ["Outcome", "CaptureResult", "BulkProgress", "submit_many", "job_idempotency_key"]


class Outcome(str, enum.Enum):
    """How one capture of a bulk run ended."""

    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    def __str__(self) -> str:
        return str(self.value)


@dataclasses.dataclass
class CaptureResult:
    """The outcome of one capture of :func:`submit_many`.

    Attributes:
        path: The capture folder or archive as given.
        name: The capture's name (its folder name, or the archive's without extension).
        outcome: ``succeeded``, ``failed`` or ``cancelled``.
        capture_id: The server's capture, once created.
        job: The job's final status, once created.
        code: Why it failed, as a stable code: the job's error code, the server's problem
            code, ``network``, ``checksum`` or ``local`` (a file could not be read).
        reason: Why it failed or was cancelled, for people.
        output_dir: Where the artifacts were downloaded (``download_to/<name>``).
        files: The downloaded artifacts.
    """

    path: Path
    name: str
    outcome: Outcome
    capture_id: Optional[str] = None
    job: Optional[Job] = None
    code: Optional[str] = None
    reason: Optional[str] = None
    output_dir: Optional[Path] = None
    files: List[Path] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when the capture's job succeeded (and its artifacts, if asked, arrived)."""
        return self.outcome == Outcome.SUCCEEDED

    def summary(self) -> str:
        """One line for people: name, outcome, job and the reason when there is one."""
        text = f"{self.name}: {self.outcome}"
        if self.job is not None:
            text += f" (job {self.job.id})"
        if self.reason:
            text += f": {self.reason}"
        if self.output_dir is not None and self.ok:
            text += f" -> {self.output_dir}"
        return text


@dataclasses.dataclass
class BulkProgress:
    """What :func:`submit_many` reports to ``on_progress`` as a capture advances.

    Attributes:
        path: The capture as given.
        phase: ``upload``, ``job`` (queued or running: see ``job``), ``download`` or
            ``done`` (see ``result``).
        done: Bytes sent or received in this phase, or the job's progress (0-1).
        total: Bytes to transfer in this phase, or 1 for a job.
        job: The job's latest status in the ``job`` phase.
        result: The capture's result in the ``done`` phase.
    """

    path: Path
    phase: str
    done: float = 0.0
    total: float = 0.0
    job: Optional[Job] = None
    result: Optional[CaptureResult] = None


#: Kinds whose job reads several captures or jobs: not one job per capture.
_MULTI_INPUT_KINDS = ("survey", "align", "evaluate")


def _params_body(kind: str, params: Any) -> Dict[str, Any]:
    if params is None:
        return {}
    if isinstance(params, dict):
        body = dict(params)
    else:
        expected = PARAMS_KINDS.get(type(params))
        if expected is None:
            raise TypeError(f"{type(params).__name__} is not the params of a job kind")
        if expected != kind:
            raise ValueError(f"{type(params).__name__} are the params of {expected}, not {kind}")
        body = _codec.to_json(params)
    if body.pop("captures", None):
        raise ValueError("submit_many names each job's capture itself: leave params.captures empty")
    return body


def job_idempotency_key(kind: str, capture_id: str, params: Dict[str, Any]) -> str:
    """The ``Idempotency-Key`` of a capture's job: the same capture, kind and params always
    give the same key, so a rerun gets the job it created before instead of a second one."""
    digest = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
    return f"flyscan-client:{kind}:{capture_id}:{digest}"


def _failure(error: BaseException) -> tuple:
    if isinstance(error, ProblemError):
        return error.code, str(error)
    if isinstance(error, NetworkError):
        return "network", str(error)
    if isinstance(error, ChecksumError):
        return "checksum", str(error)
    if isinstance(error, FlyscanError):
        return "protocol", str(error)
    return "local", f"{type(error).__name__}: {error}"


async def submit_many(
    client: "AsyncClient",
    captures: Sequence[Union[str, "os.PathLike[str]"]],
    *,
    kind: str = "rectify",
    params: "Optional[JobParams]" = None,
    capture_kind: Union[CaptureKind, str, None] = None,
    concurrency: int = 2,
    state: StateLike = None,
    download_to: Union[str, "os.PathLike[str]", None] = None,
    retry_failed: bool = False,
    on_progress: Optional[Callable[[BulkProgress], None]] = None,
) -> List[CaptureResult]:
    """The work of :meth:`flyscan_client.AsyncClient.submit_many` (documented there)."""
    if concurrency < 1:
        raise ValueError("concurrency must be at least 1")
    if kind in _MULTI_INPUT_KINDS:
        raise ValueError(
            f"a {kind} job reads several inputs, not one per capture: use create_job for it"
        )
    paths = [Path(p) for p in captures]
    names = [_files.capture_name(p.resolve()) for p in paths]
    resolved = [p.resolve() for p in paths]
    if len(set(resolved)) != len(resolved):
        raise ValueError("a capture is listed twice")
    if download_to is not None:
        seen: Dict[str, Path] = {}
        for path, name in zip(paths, names):
            if name in seen:
                raise ValueError(
                    f"{path} and {seen[name]} would both download into {name}/: rename one"
                )
            seen[name] = path
    body = _params_body(kind, params)
    if capture_kind is None:
        capture_kind = CaptureKind.STATIC if kind == "calibrate" else CaptureKind.AERIAL
    store = resolve(state) if state is not None else ResumeState(default_state_dir())
    gate = asyncio.Semaphore(concurrency)

    def report(event: BulkProgress) -> None:
        if on_progress is not None:
            on_progress(event)

    async def one(path: Path, name: str) -> CaptureResult:
        async with gate:
            result = CaptureResult(path=path, name=name, outcome=Outcome.FAILED)
            try:
                await _run_one(client, path, name, kind, body, CaptureKind(capture_kind), store,
                               download_to, retry_failed, report, result)
            except (UnauthorizedError, ForbiddenError):
                raise
            except (FlyscanError, OSError, ValueError) as error:
                result.outcome = Outcome.FAILED
                result.code, result.reason = _failure(error)
            report(BulkProgress(path=path, phase="done", result=result))
            return result

    tasks = [asyncio.ensure_future(one(p, n)) for p, n in zip(paths, names)]
    try:
        return list(await asyncio.gather(*tasks))
    except BaseException:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        raise


async def _run_one(
    client: "AsyncClient",
    path: Path,
    name: str,
    kind: str,
    body: Dict[str, Any],
    capture_kind: CaptureKind,
    store: ResumeState,
    download_to: Union[str, "os.PathLike[str]", None],
    retry_failed: bool,
    report: Callable[[BulkProgress], None],
    result: CaptureResult,
) -> None:
    """One capture's way through upload, job, wait and download; fills in ``result``."""

    def uploaded(done: int, total: int) -> None:
        report(BulkProgress(path=path, phase="upload", done=done, total=total))

    capture = await client.upload_capture(
        path, kind=capture_kind, name=name, state=store, progress=uploaded
    )
    result.capture_id = capture.id
    if capture.state == CaptureState.INVALID:
        _invalid(result, capture)
        return
    request = JobCreate(kind=kind, captures=[capture.id], params=body)
    key = job_idempotency_key(kind, capture.id, body)
    try:
        job = await client.create_job(request, idempotency_key=key)
    except UnprocessableError:
        # Validation may have found the capture invalid since it was created: say why.
        capture = await client.capture(capture.id)
        if capture.state != CaptureState.INVALID:
            raise
        _invalid(result, capture)
        return
    if retry_failed and job.state in (JobState.FAILED, JobState.CANCELLED):
        job = await client.retry_job(job.id)

    def changed(snapshot: Job) -> None:
        report(BulkProgress(path=path, phase="job", done=snapshot.progress, total=1.0, job=snapshot))

    job = await client.wait_job(job.id, on_change=changed)
    result.job = job
    if job.state == JobState.SUCCEEDED:
        if download_to is not None:
            target = Path(download_to) / name

            def received(done: int, total: int) -> None:
                report(BulkProgress(path=path, phase="download", done=done, total=total))

            result.files = await client.download_artifacts(job.id, target, progress=received)
            result.output_dir = target
        result.outcome = Outcome.SUCCEEDED
        return
    error = job.last_error
    if job.state == JobState.CANCELLED:
        result.outcome = Outcome.CANCELLED
        result.code = error.code if error else "cancelled"
        result.reason = error.message if error else "the job was cancelled"
    else:
        result.outcome = Outcome.FAILED
        result.code = error.code if error else "failed"
        result.reason = error.message if error else "the job failed without a reason"


def _invalid(result: CaptureResult, capture: Capture) -> None:
    """Fills in the failure of a capture that validation refused, with its problems."""
    problems = list(capture.problems)
    problems += [f"{f.path}: {'; '.join(f.problems)}" for f in capture.files if f.problems]
    result.outcome = Outcome.FAILED
    result.code = "invalid_capture"
    result.reason = "; ".join(problems) or "the capture failed validation"
