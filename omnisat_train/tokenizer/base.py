"""What every action tokenizer in this project shares: input validation, the relaxed-decode result, the protocol.

OmniSAT and the baselines (FAST, BEAST, binning) implement :class:`ActionTokenizer`, so the benchmark loop and
the training plugin treat them alike. They also share one contract for bad input, implemented here once:

- encode: chunks are checked by :func:`as_chunk_list` / :func:`as_chunk_batches` (shape, dtype, NaN); values the
  tokenizer cannot represent are found by :func:`range_violations` and either raise (the default, naming the chunk,
  step or coefficient, DoF and value: :func:`check_in_range`) or, with ``clip=True``, are clipped and reported in an
  :class:`EncodeReport`;
- decode: ids and horizon are checked by :func:`as_id_batch` / :func:`as_horizon` (integers only: no float, str,
  bool or nested ids, no float or bool horizon).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import chain
from typing import Protocol, runtime_checkable

import numpy as np
import torch

ChunkInput = np.ndarray | torch.Tensor | Sequence[np.ndarray] | Sequence[torch.Tensor]


@dataclass
class DecodeResult:
    """Output of a relaxed (``strict=False``) decode: never a silent all-zero chunk."""

    actions: np.ndarray
    """``[B, H, D]`` float32 actions in original units (best effort where invalid)."""
    valid: np.ndarray
    """``[B]`` bool: True where the id sequence was exactly well formed."""
    repairs: list[str] = field(default_factory=list)
    """Per chunk, what was repaired (empty string for valid chunks)."""

    @property
    def invalid_fraction(self) -> float:
        return float(1.0 - self.valid.mean()) if len(self.valid) else 0.0


class TokenizerInputError(ValueError):
    """Bad input to an action tokenizer (NaN, wrong shape, wrong dtype...). Raised before any state changes."""


@dataclass
class EncodeReport:
    """Ids plus which chunks fell outside what the tokenizer can represent (and were clipped to fit)."""

    ids: list[list[int]]
    """Token ids per chunk, each in ``[0, vocab_size)``."""
    clipped: np.ndarray
    """``[B]`` bool: True where some value was outside the fitted range and was clipped before coding."""
    reasons: list[str] = field(default_factory=list)
    """Per chunk, what was clipped (empty string where nothing was)."""

    @property
    def clipped_fraction(self) -> float:
        return float(self.clipped.mean()) if len(self.clipped) else 0.0


def range_violations(
    values: np.ndarray,
    lo: np.ndarray | float,
    hi: np.ndarray | float,
    *,
    what: str,
    locate: Callable[[int, tuple[int, ...]], str],
) -> tuple[np.ndarray, list[str]]:
    """Which chunks of ``values`` ``[B, ...]`` leave ``[lo, hi]`` (broadcast over the trailing axes), and why.

    One vectorized pass; Python work only for the offending chunks, whose reason names how many ``what`` are out,
    where the first one is (``locate(chunk, index)``, e.g. "step 3, dof 2"), its value and its allowed range.
    """
    reasons = [""] * len(values)
    if len(values) and (values.min(axis=0) >= lo).all() and (values.max(axis=0) <= hi).all():
        return np.zeros(len(values), dtype=bool), reasons  # the usual case: two reductions, no [B, ...] masks
    out = (values < lo) | (values > hi)
    bad = out.reshape(len(values), -1).any(axis=1)
    if bad.any():
        lo_b, hi_b = np.broadcast_to(lo, values.shape[1:]), np.broadcast_to(hi, values.shape[1:])
        for b in np.flatnonzero(bad):
            idx = tuple(int(i) for i in np.argwhere(out[b])[0])
            reasons[b] = (
                f"{int(out[b].sum())} {what} outside the fitted range (first: {locate(int(b), idx)}: "
                f"{float(values[b][idx]):.4g} not in [{float(lo_b[idx]):.4g}, {float(hi_b[idx]):.4g}])"
            )
    return bad, reasons


def check_in_range(clipped: np.ndarray, reasons: Sequence[str], *, clip: bool) -> None:
    """Unless ``clip``, raise :class:`TokenizerInputError` naming the first out-of-range chunk (``clipped[i]``)."""
    if not clip and clipped.any():
        bad = np.flatnonzero(clipped)
        raise TokenizerInputError(
            f"{len(bad)} of {len(clipped)} chunks are outside the fitted range and cannot be represented "
            f"faithfully (first: chunk {bad[0]}: {reasons[bad[0]]}); pass clip=True to clip them"
        )


def as_horizon(horizon: object, what: str = "decode") -> int:
    """A horizon as an ``int`` >= 1; a bool, float (even 30.0), str or None is an error, never truncated."""
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise TokenizerInputError(f"{what}: horizon must be a positive integer, got {horizon!r}")
    return int(horizon)


def as_id_batch(ids: object) -> tuple[np.ndarray, np.ndarray]:
    """Validate id sequences -> (every id concatenated, ``[N]`` int64; ids per sequence, ``[B]`` int64).

    Accepts a non-empty list of integer sequences (ragged) or a 2-D integer array / tensor. Float, str, bool,
    None or nested ids raise :class:`TokenizerInputError` naming the sequence (``ids[i]``); nothing is rounded.
    The well-formed case is one numpy conversion of the flattened list (no per-sequence Python work).
    """
    if isinstance(ids, torch.Tensor):
        ids = ids.detach().cpu().numpy()
    if isinstance(ids, np.ndarray) and ids.dtype == object and ids.ndim == 1:
        ids = list(ids)  # a ragged array of sequences
    if isinstance(ids, np.ndarray):
        if ids.ndim != 2 or not len(ids) or (ids.size and ids.dtype.kind not in "iu"):
            raise TokenizerInputError(
                f"decode: expected a non-empty [B, L] integer array of ids, got {ids.dtype} {ids.shape}"
            )
        return ids.astype(np.int64).ravel(), np.full(len(ids), ids.shape[1], dtype=np.int64)
    if isinstance(ids, str | bytes) or not isinstance(ids, Sequence) or len(ids) == 0:
        raise TokenizerInputError(
            f"decode: expected a non-empty list of id sequences, got {type(ids).__name__} {ids!r:.60}"
        )
    try:
        lengths = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
        flat = np.array(list(chain.from_iterable(ids)))
    except (TypeError, ValueError):
        flat = None  # some entry is not a sequence (or is ragged inside): found below
    well_formed = flat is not None and flat.ndim == 1 and len(flat) == lengths.sum()
    if well_formed and (flat.dtype.kind in "iu" or not len(flat)):
        return flat.astype(np.int64, copy=False), lengths
    for i, seq in enumerate(ids):  # slow path, only to name the first bad sequence
        if isinstance(seq, str | bytes) or not isinstance(seq, Sequence | np.ndarray | torch.Tensor):
            raise TokenizerInputError(
                f"decode: ids[{i}] must be a 1-D sequence of integers, got {type(seq).__name__} {seq!r:.40}"
            )
        try:
            arr = np.asarray(seq.cpu() if isinstance(seq, torch.Tensor) else seq)
        except ValueError as e:
            raise TokenizerInputError(f"decode: ids[{i}] must be a 1-D sequence of integers ({e})") from None
        if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
            raise TokenizerInputError(
                f"decode: ids[{i}] must be a 1-D sequence of integers, got {arr.dtype} values of shape {arr.shape}"
            )
    raise TokenizerInputError(
        "decode: ids must be sequences of integers"
    )  # e.g. mixed int and float sequences


def id_lists(flat: np.ndarray, lengths: np.ndarray) -> list[list[int]]:
    """The inverse of :func:`as_id_batch`: one Python list of ints per sequence."""
    return [a.tolist() for a in np.split(flat, np.cumsum(lengths)[:-1])]


def as_chunk_list(
    chunks: ChunkInput, dim: int, *, what: str = "chunks", min_len: int = 2
) -> list[np.ndarray]:
    """Validate ``[B, T, D]`` or a list of ``[T_i, D]`` and return float32 numpy arrays.

    Raises :class:`TokenizerInputError` (a ValueError) naming the problem: empty input, wrong rank, wrong D,
    non-float dtype, T < ``min_len``, NaN/inf.
    """
    if isinstance(chunks, torch.Tensor | np.ndarray):
        if chunks.ndim == 2:
            raise TokenizerInputError(
                f"{what}: got a 2-D array {tuple(chunks.shape)}; pass [B, T, D] or a list of [T, D]"
            )
        if chunks.ndim != 3:
            raise TokenizerInputError(f"{what}: expected [B, T, D], got shape {tuple(chunks.shape)}")
        items = list(chunks)
    elif isinstance(chunks, Sequence) and not isinstance(chunks, str | bytes):
        items = list(chunks)
    else:
        raise TokenizerInputError(
            f"{what}: expected an array [B, T, D] or a list of [T, D], got {type(chunks).__name__}"
        )
    if not items:
        raise TokenizerInputError(f"{what}: empty input (no chunks)")
    out = []
    for i, c in enumerate(items):
        if isinstance(c, torch.Tensor):
            if not torch.is_floating_point(c):
                raise TokenizerInputError(f"{what}[{i}]: dtype {c.dtype} is not floating point")
            c = c.detach().to("cpu", torch.float32).numpy()
        else:
            c = np.asarray(c)
            if not np.issubdtype(c.dtype, np.floating):
                raise TokenizerInputError(f"{what}[{i}]: dtype {c.dtype} is not floating point")
        if c.ndim != 2:
            raise TokenizerInputError(f"{what}[{i}]: expected [T, D], got shape {tuple(c.shape)}")
        if c.shape[1] != dim:
            raise TokenizerInputError(
                f"{what}[{i}]: has D={c.shape[1]} action dims, the layout expects D={dim}"
            )
        if c.shape[0] < min_len:
            raise TokenizerInputError(f"{what}[{i}]: T={c.shape[0]} steps; at least {min_len} are needed")
        c = c.astype(np.float32, copy=False)
        if not np.isfinite(c).all():
            bad = np.argwhere(~np.isfinite(c))[0]
            raise TokenizerInputError(
                f"{what}[{i}]: non-finite value {c[tuple(bad)]} at step {bad[0]}, dim {bad[1]}"
            )
        out.append(c)
    return out


def as_chunk_batches(
    chunks: ChunkInput, dim: int, *, what: str = "chunks"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Like :func:`as_chunk_list`, grouped by length: ``[(row indices, [b, T, D] float32)]``.

    A ``[B, T, D]`` array is validated in one vectorized pass (no per-chunk Python work).
    """
    if isinstance(chunks, torch.Tensor):
        if not torch.is_floating_point(chunks):
            raise TokenizerInputError(f"{what}: dtype {chunks.dtype} is not floating point")
        chunks = chunks.detach().to("cpu", torch.float32).numpy()
    if (
        isinstance(chunks, np.ndarray)
        and chunks.ndim == 3
        and len(chunks)
        and chunks.shape[2] == dim
        and chunks.shape[1] >= 2
    ):
        if not np.issubdtype(chunks.dtype, np.floating):
            raise TokenizerInputError(f"{what}: dtype {chunks.dtype} is not floating point")
        x = chunks.astype(np.float32, copy=False)
        finite = np.isfinite(x)
        if not finite.all():
            return [(np.arange(len(x)), np.stack(as_chunk_list(x, dim, what=what)))]  # the per-chunk message
        return [(np.arange(len(x)), x)]
    items = as_chunk_list(chunks, dim, what=what)
    by_len: dict[int, list[int]] = {}
    for i, c in enumerate(items):
        by_len.setdefault(len(c), []).append(i)
    return [(np.array(rows), np.stack([items[i] for i in rows])) for _, rows in sorted(by_len.items())]


@runtime_checkable
class ActionTokenizer(Protocol):
    """The small interface shared by OmniSAT and the baselines."""

    @property
    def vocab_size(self) -> int:
        """Number of distinct token ids; every id is in ``[0, vocab_size)``."""
        ...

    @property
    def content_hash(self) -> str:
        """Hash of everything that determines the id mapping; models store it to detect a mismatched tokenizer."""
        ...

    @property
    def embodiments(self) -> list[str]:
        """Names of the embodiments this tokenizer has normalization stats and layouts for."""
        ...

    def encode(self, chunks: ChunkInput, embodiment: str | None = None) -> list[list[int]]: ...

    def decode(
        self, ids: Sequence[Sequence[int]], horizon: int, embodiment: str | None = None, strict: bool = True
    ) -> np.ndarray | DecodeResult: ...

    def save_pretrained(self, path: str) -> None: ...
