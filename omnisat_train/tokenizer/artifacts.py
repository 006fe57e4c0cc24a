"""Reading the files of a saved action tokenizer, with errors that name the file and what is wrong with it.

Every loader (OmniSAT, FAST, BEAST, binning, the per-embodiment wrapper) reads its files through these helpers, so
a truncated, overwritten or hand-edited file gives a :class:`TokenizerFileError` (a ``ValueError``) such as
``.../bpe.json: not valid UTF-8 (byte 812: invalid start byte)`` or ``.../norm_stats.json: malformed norm stats
(missing key 'q01')`` instead of a bare ``JSONDecodeError``, ``SafetensorError`` or ``KeyError: 'lo'``. A missing
required file is a ``FileNotFoundError`` naming it. An optional file that is corrupt (OmniSAT's ``fit_report.json``)
is skipped with a warning: nothing that maps actions to ids is in it.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from safetensors import SafetensorError


class TokenizerFileError(ValueError):
    """A file of a saved tokenizer is corrupt or malformed; the message starts with its path."""


def read_text(path: Path) -> str:
    """The file as UTF-8 text."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (a saved tokenizer needs this file)")
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise TokenizerFileError(
            f"{path}: not valid UTF-8 (byte {e.start}: {e.reason}); the file is corrupt"
        ) from None


def read_json(path: Path, keys: Sequence[str] = (), text: str | None = None) -> dict[str, Any]:
    """A JSON object file that has at least ``keys`` (``text``: its contents, when already read)."""
    text = read_text(path) if text is None else text
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise TokenizerFileError(
            f"{path}: invalid JSON at line {e.lineno}, column {e.colno} ({e.msg}); the file is truncated or corrupt"
        ) from None
    if not isinstance(obj, dict):
        raise TokenizerFileError(f"{path}: expected a JSON object, got a {type(obj).__name__}")
    require_keys(path, obj, keys)
    return obj


def require_keys(path: Path, obj: dict[str, Any], keys: Sequence[str]) -> None:
    """Raise a :class:`TokenizerFileError` naming ``path`` unless ``obj`` has every key."""
    missing = [k for k in keys if k not in obj]
    if missing:
        raise TokenizerFileError(f"{path}: lacks the keys {missing}")


def read_optional_json(path: Path) -> dict[str, Any] | None:
    """A JSON object file that may be absent (None); a corrupt one warns and gives None."""
    if not path.exists():
        return None
    try:
        return read_json(path)
    except (TokenizerFileError, OSError) as e:
        warnings.warn(f"{e}; loading without it (the file is optional)", stacklevel=3)
        return None


def read_safetensors(path: Path, framework: Literal["np", "pt"]) -> dict[str, Any]:
    """The tensors of a safetensors file (numpy arrays or torch tensors)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (a saved tokenizer needs this file)")
    if framework == "pt":
        from safetensors.torch import load_file
    else:
        from safetensors.numpy import load_file
    try:
        return load_file(str(path))
    except SafetensorError as e:
        raise TokenizerFileError(
            f"{path}: not a readable safetensors file ({e}); the file is truncated or corrupt"
        ) from None


@contextmanager
def malformed(path: Path, what: str) -> Iterator[None]:
    """Parsing the contents of ``path``: a missing key or a wrong type, shape or value becomes a
    :class:`TokenizerFileError` naming the file and ``what`` was being read."""
    try:
        yield
    except TokenizerFileError:
        raise
    except KeyError as e:
        raise TokenizerFileError(f"{path}: malformed {what} (missing key {e})") from e
    except (TypeError, ValueError, IndexError, AttributeError, RuntimeError) as e:
        raise TokenizerFileError(f"{path}: malformed {what} ({type(e).__name__}: {e})") from e
