"""The code stream of a chunk: where each base symbol comes from, and reading decoded symbols back into codes.

Per embodiment, a chunk's RVQ codes form one stream of ``S`` positions, one per (group, DoF, level): DoF-major
(``config.order="dof_major"``: each DoF's levels together, group by group) or level-major (every DoF's level 0, then
level 1, ...). Position ``s`` holds a group-local code ``c`` as the base symbol ``lo[s] + c``: the alphabet gives each
group one symbol range shared by its levels (``symbol_map="group"``) or one range per (group, level)
(``"group_level"``), groups in the tokenizer's group order. Groups with the same name share codebooks and symbols
across embodiments, so one token space serves them all.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import OmniSATConfig
from .layout import ActionLayout


def symbol_offsets(groups: Sequence[str], config: OmniSATConfig) -> tuple[dict[tuple[str, int], int], int]:
    """``({(group, level): first symbol of its range}, alphabet size)`` for ``groups`` in this order.

    Groups with the scalar (KLT) quantizer and the same number of symbols share one range: their symbols are
    integers (a multiple of the step), the same integer meaning the same thing in each, so position and rotation
    share BPE merges and the alphabet stays small enough to leave the vocabulary room for merges."""
    offsets: dict[tuple[str, int], int] = {}
    off = 0
    scalar: dict[int, int] = {}  # number of symbols -> first symbol of the shared range
    for g in groups:
        size = config.group(g).codebook_size
        if config.group(g).scalar_step is not None:
            if size not in scalar:
                scalar[size] = off
                off += size
            for lvl in range(config.group(g).num_levels):
                offsets[(g, lvl)] = scalar[size]
            continue
        for lvl in range(config.group(g).num_levels):
            offsets[(g, lvl)] = off
            if config.symbol_map == "group_level":
                off += size
        if config.symbol_map == "group":
            off += size
    return offsets, off


class CodeStream:
    """Where every base symbol of one embodiment's code stream comes from: (group, DoF, level) and its range."""

    def __init__(
        self, layout: ActionLayout, config: OmniSATConfig, offsets: dict[tuple[str, int], int]
    ) -> None:
        entries = []  # (group, position of the DoF within the group, level)
        for g, dims in layout.groups.items():
            for j in range(len(dims)):
                for lvl in range(config.group(g).num_levels):
                    entries.append((g, j, lvl))
        if config.order == "level_major":
            entries.sort(key=lambda e: e[2])  # stable: within a level, DoFs keep group order
        self.entries = entries
        self.length = len(entries)
        self.lo = np.array([offsets[(g, lvl)] for g, _, lvl in entries], dtype=np.int64)
        self.hi = self.lo + np.array([config.group(g).codebook_size for g, _, _ in entries], dtype=np.int64)
        # For each group, the stream positions of its codes as a [|g|, L] index matrix.
        self.index = {}
        for g, dims in layout.groups.items():
            m = np.zeros((len(dims), config.group(g).num_levels), dtype=np.int64)
            for pos, (gg, j, lvl) in enumerate(entries):
                if gg == g:
                    m[j, lvl] = pos
            self.index[g] = m

    def to_codes(
        self, flat: np.ndarray, lengths: np.ndarray, n_bad: np.ndarray
    ) -> tuple[np.ndarray, list[str]]:
        """Decoded base symbols -> stream-ordered codes ``[B, S]`` (-1 = missing) and what was repaired per chunk.

        ``flat``: every chunk's symbols back to back, ``lengths[i]`` of them for chunk ``i``, whose ``n_bad[i]`` ids
        outside the vocabulary were dropped before (what ``CodeBPE.decode_arrays`` returns). A symbol outside its
        position's range becomes -1, an extra one is dropped, a missing one stays -1; each is named in the chunk's
        repair note.
        """
        starts = np.cumsum(lengths) - lengths
        codes = np.full((len(lengths), self.length), -1, dtype=np.int64)
        repairs = [""] * len(lengths)
        ok_len = (lengths == self.length) & (n_bad == 0)
        if ok_len.any():  # fast path: well-formed lengths, check every symbol's range at once
            rows = np.flatnonzero(ok_len)
            sym = flat[starts[rows, None] + np.arange(self.length)[None]]
            in_range = (sym >= self.lo) & (sym < self.hi)
            codes[rows] = np.where(in_range, sym - self.lo, -1)
            n_wrong = (~in_range).sum(1)
            for i, n in zip(rows[n_wrong > 0], n_wrong[n_wrong > 0], strict=True):
                repairs[i] = f"{int(n)} codes of the wrong group/level dropped"
        for i in np.flatnonzero(~ok_len):
            notes = []
            if n_bad[i]:
                notes.append(f"{int(n_bad[i])} out-of-range ids dropped")
            sym = flat[starts[i] : starts[i] + min(lengths[i], self.length)]
            if lengths[i] > self.length:
                notes.append(f"{lengths[i] - self.length} extra codes dropped")
            elif lengths[i] < self.length:
                notes.append(f"{self.length - lengths[i]} of {self.length} codes missing, decoded coarse")
            lo, hi = self.lo[: len(sym)], self.hi[: len(sym)]
            in_range = (sym >= lo) & (sym < hi)
            if not in_range.all():
                notes.append(f"{int((~in_range).sum())} codes of the wrong group/level dropped")
            codes[i, : len(sym)] = np.where(in_range, sym - lo, -1)
            repairs[i] = "; ".join(notes) or "repaired"
        return codes, repairs
