"""What every action tokenizer in this project shares: input validation, the relaxed-decode result, the protocol.

OmniSAT and the baselines (FAST, BEAST, binning) implement :class:`ActionTokenizer`, so the benchmark loop and
the training plugin treat them alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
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
