"""What a restarted script needs to pick up where it stopped: the tus upload of each file
(so an upload continues at the server's offset instead of starting over), the SHA-256 of
each file (so a large file is not hashed again), and the capture made of a folder (so a
rerun does not create it twice). Job creation needs nothing here: its ``Idempotency-Key``
is derived from the capture, so the server answers the job it already has.

The state is a folder of small JSON records, one per item, each replaced atomically: a
script killed at any instant leaves every record either old or new, never torn, and
concurrent tasks of one script never write the same record.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Optional, Union

__all__ = ["ResumeState", "StateLike", "default_state_dir"]


def default_state_dir() -> Path:
    """``$FLYSCAN_CLIENT_STATE``, else the user's cache folder (``$XDG_CACHE_HOME`` or
    ``~/.cache``, ``%LOCALAPPDATA%`` on Windows) under ``flyscan-client``."""
    explicit = os.environ.get("FLYSCAN_CLIENT_STATE")
    if explicit:
        return Path(explicit)
    if os.name == "nt" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"]) / "flyscan-client"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "flyscan-client"


class ResumeState:
    """A folder of resume records (see the module's description)."""

    def __init__(self, directory: Union[str, "os.PathLike[str]"]) -> None:
        self.directory = Path(directory)

    def __repr__(self) -> str:
        return f"ResumeState({str(self.directory)!r})"

    @staticmethod
    def key(*parts: object) -> str:
        """A record name for the given identifying parts (hashed: parts may hold paths)."""
        text = "\x1f".join(str(p) for p in parts)
        return hashlib.sha256(text.encode()).hexdigest()[:40]

    def _file(self, kind: str, key: str) -> Path:
        return self.directory / kind / f"{key}.json"

    def get(self, kind: str, key: str) -> Optional[Dict[str, Any]]:
        """The record, or None when there is none (or it cannot be read)."""
        try:
            data = json.loads(self._file(kind, key).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    def put(self, kind: str, key: str, record: Dict[str, Any]) -> None:
        """Writes the record atomically (a temporary file renamed into place)."""
        target = self._file(kind, key)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, temporary = tempfile.mkstemp(dir=target.parent, prefix=".tmp-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(record, f, indent=1, sort_keys=True)
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, target)
        except BaseException:
            try:
                os.unlink(temporary)
            except OSError:
                pass
            raise

    def delete(self, kind: str, key: str) -> None:
        """Removes a record if it exists."""
        try:
            self._file(kind, key).unlink()
        except FileNotFoundError:
            pass


#: What the ``state`` arguments take: a :class:`ResumeState`, a folder for one, or None.
StateLike = Union[ResumeState, str, "os.PathLike[str]", None]


def resolve(state: StateLike) -> Optional[ResumeState]:
    if state is None or isinstance(state, ResumeState):
        return state
    return ResumeState(state)
