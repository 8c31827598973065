"""flyscan-client: the Python client of the flyscan service, which rectifies motion-distorted
aerial laser scans.

- :class:`Client` (blocking) and :class:`AsyncClient` (asyncio): every operation of the API,
  with resumable checksummed uploads, typed job params, live job events, verified downloads.
- :meth:`Client.submit_many`: bulk processing of many captures, resumable across restarts.
- :mod:`flyscan_client.models`: one dataclass per schema of the server's OpenAPI document.
- Errors raise :class:`FlyscanError` subclasses; refusals carry the RFC 9457 problem
  document (:class:`ProblemError`).

Example::

    from flyscan_client import Client

    with Client("http://127.0.0.1:8080", token) as client:
        for result in client.submit_many(["flight-1", "flight-2"], download_to="out"):
            print(result.summary())
"""

from ._bulk import BulkProgress, CaptureResult, Outcome, job_idempotency_key
from ._codec import from_json, to_json
from .aio import TERMINAL_STATES, AsyncClient, ProgressCallback, __version__
from .client import Client
from .errors import (
    BadRequestError,
    ChecksumError,
    ConflictError,
    FlyscanError,
    ForbiddenError,
    GoneError,
    HTTPStatusError,
    NetworkError,
    NotFoundError,
    ProblemError,
    ProtocolError,
    UnauthorizedError,
    UnprocessableError,
)
from .local import LocalServer, find_binary
from .models import *  # noqa: F401,F403 - the wire types are part of the public surface
from .models import __all__ as _models_all
from .state import ResumeState, default_state_dir

__all__ = [
    "Client",
    "AsyncClient",
    "ProgressCallback",
    "TERMINAL_STATES",
    "Outcome",
    "CaptureResult",
    "BulkProgress",
    "job_idempotency_key",
    "ResumeState",
    "default_state_dir",
    "LocalServer",
    "find_binary",
    "from_json",
    "to_json",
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
    "__version__",
] + list(_models_all)
