"""Local files: what a capture folder holds, safe output paths for artifacts, and the
fingerprint that tells a restarted script whether a folder changed since its last run."""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath
from typing import List, Tuple

from .errors import ProtocolError

ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz")


def capture_name(path: Path) -> str:
    """The name a capture gets from its folder or archive (``site-3.zip`` -> ``site-3``)."""
    name = path.name
    for suffix in ARCHIVE_SUFFIXES:
        if path.is_file() and name.lower().endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return name


def list_capture_files(root: Path) -> List[Tuple[str, int, int]]:
    """The files under ``root`` as (``/``-separated relative path, size, mtime in ns), sorted;
    hidden files and folders (``.DS_Store``, ``.git``) are skipped, as ``flyscan submit``
    does."""
    out: List[Tuple[str, int, int]] = []
    for directory, subdirs, files in os.walk(root):
        subdirs[:] = sorted(d for d in subdirs if not d.startswith("."))
        for name in files:
            if name.startswith("."):
                continue
            full = Path(directory) / name
            if not full.is_file():
                continue
            stat = full.stat()
            relative = full.relative_to(root).as_posix()
            out.append((relative, stat.st_size, stat.st_mtime_ns))
    out.sort()
    return out


def fingerprint(path: Path) -> List[List[object]]:
    """What identifies a capture's local content cheaply: paths, sizes and mtimes."""
    if path.is_file():
        stat = path.stat()
        return [[path.name, stat.st_size, stat.st_mtime_ns]]
    return [list(item) for item in list_capture_files(path)]


def safe_join(root: Path, name: str) -> Path:
    """``root/name`` for an artifact name from the server, refusing names that would leave
    ``root`` (absolute, ``..``, drive letters, backslashes)."""
    pure = PurePosixPath(name)
    parts = [p for p in pure.parts if p not in ("", ".")]
    if (
        not parts
        or pure.is_absolute()
        or ".." in parts
        or any("\\" in p or ":" in p or "\x00" in p for p in parts)
    ):
        raise ProtocolError(f"artifact name {name!r} is not a safe relative path")
    return root.joinpath(*parts)
