"""The exceptions of the client. Each says whose fault a failure is: the server refused the
request (:class:`ProblemError`, carrying the RFC 9457 problem document), the network failed
(:class:`NetworkError`), a file did not arrive intact (:class:`ChecksumError`), or the
server's answer broke the protocol (:class:`ProtocolError`). ``retryable`` says whether the
same request may succeed later; the client already retries those a few times.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Dict, List, Optional, Type

if TYPE_CHECKING:
    from .models import ItemProblem, Problem

__all__ = [
    "FlyscanError",
    "ProblemError",
    "BadRequestError",
    "UnauthorizedError",
    "ForbiddenError",
    "NotFoundError",
    "ConflictError",
    "GoneError",
    "UnprocessableError",
    "HTTPStatusError",
    "NetworkError",
    "ProtocolError",
    "ChecksumError",
]


class FlyscanError(Exception):
    """Base of every error this client raises."""

    #: Whether the same request may succeed if sent again later.
    retryable: bool = False


class ProblemError(FlyscanError):
    """The server refused a request with a problem document (RFC 9457).

    ``problem`` is the whole document; ``status``, ``code`` (stable, machine-readable),
    ``detail`` and ``errors`` (per field or per file of a capture) are shortcuts to it.
    """

    def __init__(self, problem: "Problem") -> None:
        self.problem = problem
        super().__init__(self._message())

    @property
    def status(self) -> int:
        return self.problem.status

    @property
    def code(self) -> str:
        return self.problem.code

    @property
    def detail(self) -> Optional[str]:
        return self.problem.detail

    @property
    def errors(self) -> "List[ItemProblem]":
        return list(self.problem.errors)

    @property
    def request_id(self) -> Optional[str]:
        return self.problem.request_id

    @property
    def retryable(self) -> bool:  # type: ignore[override]
        return bool(self.problem.retryable)

    def _message(self) -> str:
        p = self.problem
        text = f"{p.status} {p.code}: {p.detail or p.title}"
        for item in p.errors:
            text += f"\n  {item.path}: {item.message}"
        return text


class BadRequestError(ProblemError):
    """400: the request is malformed (a bad header, cursor or offset)."""


class UnauthorizedError(ProblemError):
    """401: no token, or an unknown or revoked one."""


class ForbiddenError(ProblemError):
    """403: the token's role does not allow this (a viewer uploading, say)."""


class NotFoundError(ProblemError):
    """404: no such resource in the token's project."""


class ConflictError(ProblemError):
    """409: the resource's state forbids this (cancelling a finished job, an upload offset
    that is not the server's)."""


class GoneError(ProblemError):
    """410: the resource expired (an incomplete upload past its expiry)."""


class UnprocessableError(ProblemError):
    """422: the content is unacceptable: ``code`` ``invalid`` (captures, structure) or
    ``invalid_params`` (a job's params), with the items in ``errors``."""


_BY_STATUS: Dict[int, Type[ProblemError]] = {
    400: BadRequestError,
    401: UnauthorizedError,
    403: ForbiddenError,
    404: NotFoundError,
    409: ConflictError,
    410: GoneError,
    422: UnprocessableError,
}


def problem_error(problem: "Problem") -> ProblemError:
    """The most specific :class:`ProblemError` subclass for a problem document."""
    return _BY_STATUS.get(problem.status, ProblemError)(problem)


class HTTPStatusError(FlyscanError):
    """An error status without a problem document (a proxy or load balancer answered)."""

    def __init__(self, status: int, body: str) -> None:
        self.status = status
        self.body = body
        super().__init__(f"HTTP {status}: {body[:200]}")

    @property
    def retryable(self) -> bool:  # type: ignore[override]
        return self.status >= 500 or self.status == 429


class NetworkError(FlyscanError):
    """The connection failed, broke or timed out. ``sent`` is False when the request
    certainly never reached the server (safe to send again even when not idempotent)."""

    retryable = True

    def __init__(self, message: str, *, sent: bool = True) -> None:
        self.sent = sent
        super().__init__(message)


class ProtocolError(FlyscanError):
    """The server's answer broke the protocol (a missing header, an offset going back)."""


class ChecksumError(FlyscanError):
    """A file's SHA-256 after transfer is not the one expected: nothing was kept."""

    def __init__(self, name: str, expected: str, actual: str) -> None:
        self.name = name
        self.expected = expected
        self.actual = actual
        super().__init__(f"checksum mismatch for {name}: expected {expected}, got {actual}")
