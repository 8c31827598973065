"""The protocol pieces with no I/O: tus 1.0 headers, Server-Sent Events parsing, problem
documents, path encoding, hashing and retry delays. Kept apart from the HTTP client so they
are tested without a server and read the way ``api/src/tus.rs`` and ``api/src/sse.rs`` do on
the Rust side.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import urllib.parse
from dataclasses import dataclass
from typing import Iterable, List, Mapping, Optional, Tuple

from . import _codec
from .errors import FlyscanError, HTTPStatusError, ProblemError, ProtocolError, problem_error
from .models import Problem

# ---- tus 1.0 ----

TUS_VERSION = "1.0.0"
TUS_RESUMABLE = "Tus-Resumable"
UPLOAD_OFFSET = "Upload-Offset"
UPLOAD_LENGTH = "Upload-Length"
UPLOAD_METADATA = "Upload-Metadata"
UPLOAD_CHECKSUM = "Upload-Checksum"
OFFSET_OCTET_STREAM = "application/offset+octet-stream"
PROBLEM_JSON = "application/problem+json"
IDEMPOTENCY_KEY = "Idempotency-Key"
#: Metadata keys the server reads: the file name, and the whole file's hex SHA-256 that it
#: verifies when the last byte arrives.
META_FILENAME = "filename"
META_SHA256 = "sha256"


def encode_metadata(pairs: Iterable[Tuple[str, str]]) -> str:
    """``Upload-Metadata``: comma-separated ``key base64(value)`` pairs."""
    items = []
    for key, value in pairs:
        if value:
            items.append(f"{key} {base64.b64encode(value.encode()).decode()}")
        else:
            items.append(key)
    return ",".join(items)


def checksum_header(chunk: bytes) -> str:
    """``Upload-Checksum`` of one PATCH body (sha256): the server keeps none of a chunk that
    does not match, so a corrupted transfer costs one chunk, not the file."""
    return "sha256 " + base64.b64encode(hashlib.sha256(chunk).digest()).decode()


def tus_headers() -> dict:
    return {TUS_RESUMABLE: TUS_VERSION}


def parse_offset(headers: Mapping[str, str]) -> int:
    """The ``Upload-Offset`` of an answer."""
    value = headers.get(UPLOAD_OFFSET)
    try:
        offset = int(value) if value is not None else -1
    except ValueError:
        offset = -1
    if offset < 0:
        raise ProtocolError(f"answer has no valid Upload-Offset ({value!r})")
    return offset


def upload_id_from_location(location: Optional[str]) -> str:
    """The upload id at the end of a creation answer's ``Location``."""
    if not location:
        raise ProtocolError("upload creation answered without Location")
    upload_id = location.rstrip("/").rsplit("/", 1)[-1]
    if not upload_id:
        raise ProtocolError(f"Location {location!r} names no upload")
    return upload_id


def sha256_file(path: "os.PathLike[str] | str", block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            data = f.read(block)
            if not data:
                return digest.hexdigest()
            digest.update(data)


def encode_segment(text: str) -> str:
    """Percent-encodes one path segment (artifact names contain ``/``)."""
    return urllib.parse.quote(text, safe="-._~")


# ---- errors ----


def error_from_response(status: int, headers: Mapping[str, str], body: bytes) -> FlyscanError:
    """The exception for an error answer: a :class:`ProblemError` when the body is an RFC 9457
    problem document, else :class:`HTTPStatusError` (a proxy's page, say)."""
    content_type = headers.get("content-type", "")
    if content_type.startswith(PROBLEM_JSON) or content_type.startswith("application/json"):
        try:
            problem = _codec.from_json(Problem, json.loads(body))
        except (ValueError, UnicodeDecodeError):
            problem = None
        if problem is not None:
            return problem_error(problem)
    text = body.decode("utf-8", errors="replace")[:500]
    return HTTPStatusError(status, text)


def is_retryable(error: BaseException) -> bool:
    """Whether sending the same request again may succeed: a network failure, a 5xx, or a
    problem the server marks ``retryable`` (a busy database)."""
    if isinstance(error, FlyscanError):
        return error.retryable
    return False


def resumable_upload_error(error: BaseException) -> bool:
    """Whether an upload can go on after this failure of a chunk: the network's, the
    server's, or a conflict that asking the server's offset resolves (a chunk the server
    stored part of, a checksum broken in transit, a concurrent write)."""
    if is_retryable(error):
        return True
    return isinstance(error, ProblemError) and error.code in (
        "offset_mismatch",
        "checksum_mismatch",
        "upload_locked",
    )


def backoff(failures: int, base: float = 0.5, cap: float = 10.0) -> float:
    """Seconds to wait after the n-th consecutive failure: doubling from ``base`` up to
    ``cap``, with jitter so that many clients do not retry in step."""
    delay = min(cap, base * (2 ** max(0, failures - 1)))
    return delay * (0.5 + random.random() / 2)


# ---- Server-Sent Events ----


@dataclass
class Event:
    """One event of a ``text/event-stream``."""

    event: str
    data: str
    id: Optional[str] = None


class SSEParser:
    """Incremental parser of the ``text/event-stream`` format (HTML standard): feed it bytes
    as they arrive, get complete events back. Comments and ``retry`` are skipped; an event
    over 4 MiB is an error (a bound on what a misbehaving server can make us buffer)."""

    MAX_EVENT_BYTES = 4 << 20

    def __init__(self) -> None:
        self._buffer = b""

    def feed(self, chunk: bytes) -> List[Event]:
        self._buffer += chunk
        events: List[Event] = []
        while True:
            end = self._find_end()
            if end is None:
                break
            raw, self._buffer = self._buffer[: end[0]], self._buffer[end[0] + end[1] :]
            event = self._parse(raw)
            if event is not None:
                events.append(event)
        if len(self._buffer) > self.MAX_EVENT_BYTES:
            raise ProtocolError("event stream: an event is larger than 4 MiB")
        return events

    def _find_end(self) -> Optional[Tuple[int, int]]:
        found = [
            (i, len(sep))
            for sep in (b"\n\n", b"\r\n\r\n", b"\r\r")
            for i in [self._buffer.find(sep)]
            if i >= 0
        ]
        return min(found) if found else None

    @staticmethod
    def _parse(raw: bytes) -> Optional[Event]:
        name, data, event_id = "", [], None
        for line in raw.decode("utf-8", errors="replace").splitlines():
            if not line or line.startswith(":"):
                continue
            field, _, value = line.partition(":")
            if value.startswith(" "):
                value = value[1:]
            if field == "event":
                name = value
            elif field == "data":
                data.append(value)
            elif field == "id":
                event_id = value
        if not data:
            return None
        return Event(event=name or "message", data="\n".join(data), id=event_id)
