"""Atomic writes: build a file or directory in a temp path beside its target, then rename it into place.

Every artifact the package writes goes through here: a reader (or a process killed at any moment) sees the old
content or the new, never a prefix. Temp paths are ``.<name>.<random>`` (directories) and ``.<name>.<random>.tmp``
(files) in the target's folder -- the same file system, so the rename is atomic -- and are created with the
process's default permissions (``tempfile.mkstemp`` would make them, and so the artifact, private to the user).
"""

from __future__ import annotations

import glob
import json
import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

#: Name suffix of the temp files of :func:`atomic_file`.
TEMP_SUFFIX = ".tmp"


def _temp_beside(path: Path, suffix: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}{suffix}")


@contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp dir; on success it replaces ``path`` (an existing one is swapped out, then removed).

    Readers see either the old complete directory or the new one, never a half-written one; on any error the temp
    dir is removed and ``path`` is untouched.
    """
    path = Path(path)
    tmp = _temp_beside(path)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Yield a binary file open on a temp file beside ``path``; on success it is fsynced and renamed over ``path``.

    On any error the temp file is removed and ``path`` is untouched. For content written in pieces (a tar stream);
    content already in memory goes through :func:`atomic_write_bytes`.
    """
    path = Path(path)
    tmp = _temp_beside(path, TEMP_SUFFIX)
    f = open(tmp, "xb")  # noqa: SIM115 (closed below, before the rename)
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def stale_temp_files(path: str | os.PathLike) -> list[Path]:
    """The temp files :func:`atomic_file` left beside ``path`` in processes killed while writing it (SIGKILL skips
    the cleanup). Delete them only where no other process can be writing ``path`` now."""
    path = Path(path)
    return sorted(path.parent.glob(f".{glob.escape(path.name)}.*{TEMP_SUFFIX}"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_file`)."""
    with atomic_file(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 1, sort_keys: bool = True) -> Path:
    """:func:`atomic_write_text` of ``obj`` as JSON plus a newline (keys sorted by default: the same object gives
    the same bytes)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")
