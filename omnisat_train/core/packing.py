"""Packing whole samples into fixed-length rows, and the collator that makes model inputs of them.

Samples are never cut: a row holds whole samples plus tail padding. Inside a row each sample attends only to
itself (block-diagonal causal attention) and its position ids restart at 0, so a packed forward gives the same
logits as running every sample alone. Two attention paths:

* ``sdpa`` / ``eager`` (CPU, and any GPU without flash-attn): an explicit 4-D additive mask ``[B, 1, L, L]``.
  Never rely on transformers inferring the blocks from position ids: it does so only without a cache and only in
  recent versions, and an all-ones 2-D mask silently lets packed samples attend to each other.
* ``flash_attention_2`` / ``flash_attention_3``: the rows are flattened into one padding-free row and the varlen
  kwargs (``cu_seq_lens_q/k``, ``max_length_q/k``) are passed, the format of transformers'
  ``DataCollatorWithFlattening``. No attention mask.

Labels follow the HF convention (aligned with ``input_ids``; the loss shifts them) and the first token of every
sample is never a label, so nothing is predicted across a sample boundary.

Bin packing: best-fit-decreasing (BFD) and a subset-sum "minimum bin slack" packer (each new row takes the longest
sample left plus the subset of the others that fills it best, found with a bitset DP); ``auto`` keeps whichever
needs fewer rows. :class:`SequencePacker` packs one group of samples (a *round*) at a time and can shuffle the rows
it makes: the mixing loader packs every round of draws with it (what training sees), evaluation its held-back
samples, the benchmark its synthetic lengths.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import numpy as np
import torch

from omnisat_train.core.sequence import Sample

IGNORE_INDEX = -100
T = TypeVar("T")
Strategy = Literal["bfd", "subset_sum", "auto"]
STRATEGIES: tuple[Strategy, ...] = ("bfd", "subset_sum", "auto")
FLASH_IMPLEMENTATIONS = ("flash_attention_2", "flash_attention_3")


# ----------------------------------------------------------------------------------------------------- bin packing
def _bfd(lengths: Sequence[int], capacity: int) -> list[list[int]]:
    order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    free: list[
        tuple[int, int]
    ] = []  # (remaining capacity, row) kept sorted: best fit = first row with enough room
    rows: list[list[int]] = []
    for i in order:
        j = bisect.bisect_left(free, (lengths[i], -1))
        if j < len(free):
            room, r = free.pop(j)
        else:
            room, r = capacity, len(rows)
            rows.append([])
        rows[r].append(i)
        bisect.insort(free, (room - lengths[i], r))
    return rows


def _best_subset(sizes: Sequence[int], capacity: int) -> list[int]:
    """Indices of a subset of ``sizes`` with the largest sum <= capacity (bitset subset-sum DP, exact)."""
    mask = (1 << (capacity + 1)) - 1
    reach, history = 1, []
    for s in sizes:
        history.append(reach)
        reach = (reach | (reach << s)) & mask
    target, chosen = reach.bit_length() - 1, []
    # Walk back: item i is needed iff the target was unreachable with items 0..i-1 (prefers earlier = longer items).
    for i in range(len(sizes) - 1, -1, -1):
        if target == 0:
            break
        if not (history[i] >> target) & 1:
            chosen.append(i)
            target -= sizes[i]
    return chosen


def _subset_sum(lengths: Sequence[int], capacity: int) -> list[list[int]]:
    left = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    rows = []
    while left:
        first, rest = left[0], left[1:]
        room = capacity - lengths[first]
        cand = [i for i in rest if lengths[i] <= room]
        row = [first] + [cand[j] for j in _best_subset([lengths[i] for i in cand], room)]
        rows.append(row)
        taken = set(row)
        left = [i for i in left if i not in taken]
    return rows


def pack_lengths(lengths: Sequence[int], capacity: int, strategy: Strategy = "auto") -> list[list[int]]:
    """Group item indices into rows whose lengths sum to at most ``capacity``; every item exactly once."""
    lengths = [int(n) for n in lengths]
    too_long = [n for n in lengths if n > capacity]
    if too_long:
        raise ValueError(
            f"{len(too_long)} samples are longer than the row ({max(too_long)} > {capacity} tokens)"
        )
    if any(n < 1 for n in lengths):
        raise ValueError("empty sample (0 tokens)")
    if strategy == "bfd":
        return _bfd(lengths, capacity)
    if strategy == "subset_sum":
        return _subset_sum(lengths, capacity)
    if strategy == "auto":
        a, b = _bfd(lengths, capacity), _subset_sum(lengths, capacity)
        return b if len(b) < len(a) else a
    raise ValueError(f"unknown packing strategy {strategy!r} ({', '.join(STRATEGIES)})")


class SequencePacker:
    """Packs a round of samples into rows of at most ``seq_len`` tokens (every sample exactly once, never cut).

    Samples are anything with a length in tokens (``length``, default ``len``): :class:`Sample` in training. A
    round is packed as a whole (:func:`pack_lengths`), so the rows are a pure function of the round's lengths and
    the generator: a resumed loader regenerates a round's rows exactly.
    """

    def __init__(
        self, seq_len: int, *, strategy: Strategy = "auto", length: Callable[[T], int] = len
    ) -> None:
        if seq_len < 1:
            raise ValueError(f"SequencePacker: seq_len must be >= 1, got {seq_len}")
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown packing strategy {strategy!r} ({', '.join(STRATEGIES)})")
        self.seq_len = seq_len
        self.strategy: Strategy = strategy
        self.length = length

    def pack(self, samples: Sequence[T], rng: np.random.Generator | None = None) -> list[list[T]]:
        """The rows of ``samples``; in packing order, or in the order of ``rng.permutation`` when given.

        Bin packing makes the rows of the longest samples first; a loader that feeds rows in that order gives the
        model all long (e.g. image-heavy) samples early in each round, hence the shuffle.
        """
        rows = pack_lengths([self.length(s) for s in samples], self.seq_len, self.strategy)
        order = range(len(rows)) if rng is None else rng.permutation(len(rows))
        return [[samples[i] for i in rows[r]] for r in order]


# ----------------------------------------------------------------------------------------------------- collation
@dataclass
class PackedBatch:
    """Model inputs plus everything the loss needs, for one micro-batch of packed rows."""

    input_ids: torch.Tensor
    """``[B, L]`` long."""
    position_ids: torch.Tensor
    """``[B, L]`` long, restarting at 0 for every sample (and for the padding tail)."""
    labels: torch.Tensor
    """``[B, L]`` long, HF convention (aligned with inputs): the token where it is a target, else -100."""
    vis_mask: torch.Tensor
    """``[B, L]`` bool: labels of the vision loss."""
    act_mask: torch.Tensor
    """``[B, L]`` bool: labels of the action loss."""
    token_type: torch.Tensor
    """``[B, L]`` int8 :class:`~omnisat_train.core.records.TokenType` (padding: SPECIAL)."""
    embodiment_id: torch.Tensor
    """``[B, L]`` long index into ``ActionVocab.embodiments``; -1 on padding."""
    seq_lens: list[list[int]]
    """Per row, the sample lengths in order (padding excluded)."""
    attention_mask: torch.Tensor | None = None
    """``[B, 1, L, L]`` additive mask (0 = attend, dtype min = blocked) for sdpa/eager; None for flash."""
    flash_kwargs: dict[str, torch.Tensor | int] = field(default_factory=dict)
    """``cu_seq_lens_q/k`` (int32) and ``max_length_q/k`` for flash-attention varlen; empty otherwise."""

    @property
    def num_tokens(self) -> int:
        return int(sum(map(sum, self.seq_lens)))

    @property
    def efficiency(self) -> float:
        return self.num_tokens / self.input_ids.numel()

    def model_inputs(self) -> dict[str, object]:
        """Keyword arguments for ``model(**batch.model_inputs())``; always ``use_cache=False`` (see module doc)."""
        kw: dict[str, object] = {
            "input_ids": self.input_ids,
            "position_ids": self.position_ids,
            "use_cache": False,
        }
        if self.attention_mask is not None:
            kw["attention_mask"] = self.attention_mask
        kw.update(self.flash_kwargs)
        return kw

    def to(self, device: torch.device | str) -> PackedBatch:
        moved = {
            k: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for k, v in self.__dict__.items()
            if k != "flash_kwargs"
        }
        flash = {
            k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.flash_kwargs.items()
        }
        return PackedBatch(**moved, flash_kwargs=flash)


def block_causal_mask(seq_lens: Sequence[Sequence[int]], seq_len: int, dtype: torch.dtype) -> torch.Tensor:
    """``[B, 1, L, L]`` additive mask: causal inside each sample (and inside the padding tail), blocked across."""
    seg = torch.empty(len(seq_lens), seq_len, dtype=torch.long)
    for r, lens in enumerate(seq_lens):
        ids = np.repeat(np.arange(len(lens) + 1), [*lens, seq_len - sum(lens)])
        seg[r] = torch.from_numpy(ids)
    causal = torch.ones(seq_len, seq_len, dtype=torch.bool).tril_()
    allowed = (seg[:, :, None] == seg[:, None, :]) & causal
    mask = torch.zeros(allowed.shape, dtype=dtype).masked_fill_(~allowed, torch.finfo(dtype).min)
    return mask[:, None]


class PackingCollator:
    """Rows of samples (from :class:`SequencePacker`) -> :class:`PackedBatch`.

    Args:
        seq_len: row length in tokens (rows are padded to it; unused with flash attention, which is padding-free).
        pad_id: id written in padding positions (never a label, attends only to the padding itself).
        attn_implementation: the model's ``config._attn_implementation``; ``sdpa``/``eager`` get a 4-D mask,
            ``flash_attention_2/3`` the varlen kwargs on one flattened row.
        mask_dtype: dtype of the 4-D mask; use the model's compute dtype.
    """

    def __init__(
        self,
        seq_len: int,
        pad_id: int,
        *,
        attn_implementation: str = "sdpa",
        mask_dtype: torch.dtype = torch.float32,
    ) -> None:
        if attn_implementation not in ("sdpa", "eager", *FLASH_IMPLEMENTATIONS):
            raise ValueError(
                f"attn_implementation {attn_implementation!r} cannot keep packed samples apart here; "
                "use sdpa, eager or flash_attention_2/3"
            )
        self.seq_len = seq_len
        self.pad_id = pad_id
        self.flash = attn_implementation in FLASH_IMPLEMENTATIONS
        self.mask_dtype = mask_dtype

    def __call__(self, rows: Sequence[Sequence[Sample]]) -> PackedBatch:
        if not rows or any(not row for row in rows):
            raise ValueError("PackingCollator: empty batch or empty row")
        hashes = {s.content_hash for row in rows for s in row}
        if len(hashes) > 1:
            raise ValueError(f"samples from different action tokenizers in one batch: {sorted(hashes)}")
        seq_lens = [[len(s) for s in row] for row in rows]
        if self.flash:
            # One padding-free row: the varlen kernels take the sample boundaries from cu_seq_lens.
            rows = [[s for row in rows for s in row]]
            seq_lens = [[n for lens in seq_lens for n in lens]]
            width = sum(seq_lens[0])
        else:
            width = self.seq_len
            longest = max(map(sum, seq_lens))
            if longest > width:
                raise ValueError(f"a row holds {longest} tokens, more than seq_len={width}")

        b = len(rows)
        input_ids = torch.full((b, width), self.pad_id, dtype=torch.long)
        position_ids = torch.zeros((b, width), dtype=torch.long)
        labels = torch.full((b, width), IGNORE_INDEX, dtype=torch.long)
        vis = torch.zeros((b, width), dtype=torch.bool)
        act = torch.zeros((b, width), dtype=torch.bool)
        token_type = torch.full((b, width), 3, dtype=torch.int8)  # TokenType.SPECIAL
        emb = torch.full((b, width), -1, dtype=torch.long)
        for r, row in enumerate(rows):
            at = 0
            for s in row:
                n = len(s)
                sl = slice(at, at + n)
                input_ids[r, sl] = torch.from_numpy(s.input_ids)
                position_ids[r, sl] = torch.arange(n)
                v, a = (
                    torch.tensor(s.vis_target),
                    torch.tensor(s.act_target),
                )  # copies: the sample stays intact
                v[0] = a[0] = (
                    False  # the first token of a sample is never predicted (it would be from the previous)
                )
                vis[r, sl], act[r, sl] = v, a
                tgt = v | a
                labels[r, sl] = torch.where(tgt, torch.from_numpy(s.input_ids), IGNORE_INDEX)
                token_type[r, sl] = torch.from_numpy(s.token_type)
                emb[r, sl] = torch.from_numpy(s.embodiment_id.astype(np.int64))
                at += n
            if at < width:
                position_ids[r, at:] = torch.arange(width - at)

        batch = PackedBatch(input_ids, position_ids, labels, vis, act, token_type, emb, seq_lens)
        if self.flash:
            cu = torch.tensor(np.concatenate([[0], np.cumsum(seq_lens[0])]), dtype=torch.int32)
            longest = max(seq_lens[0])
            batch.flash_kwargs = {
                "cu_seq_lens_q": cu,
                "cu_seq_lens_k": cu,
                "max_length_q": longest,
                "max_length_k": longest,
            }
        else:
            batch.attention_mask = block_causal_mask(seq_lens, width, self.mask_dtype)
        return batch
