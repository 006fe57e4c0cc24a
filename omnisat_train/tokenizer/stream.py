"""The code stream of a chunk: where each base symbol comes from, and reading decoded symbols back into codes.

Per embodiment, a chunk's RVQ codes form one stream of ``S`` positions, one per (group, DoF, level): DoF-major
(``config.order="dof_major"``: each DoF's levels together, group by group) or level-major (every DoF's level 0, then
level 1, ...). Position ``s`` holds a group-local code ``c`` as the base symbol ``lo[s] + c``: the alphabet gives each
group one symbol range shared by its levels (``symbol_map="group"``) or one range per (group, level)
(``"group_level"``), groups in the tokenizer's group order. Groups with the same name share codebooks and symbols
across embodiments, so one token space serves them all.

With ``config.end_of_dof`` (DoF-major only) the symbols the BPE reads are shorter than the stream: a DoF whose codes
end in a run of its group's zero code (:func:`zero_code`) writes one end-of-DoF symbol (the last of the alphabet)
instead of the run. ``CodeStream.symbols`` makes that form, ``CodeStream.to_codes`` reads both back.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import OmniSATConfig
from .layout import ActionLayout


def zero_code(group: str, config: OmniSATConfig) -> int | None:
    """The code that adds nothing to a DoF: the KLT's zero component (``codebook_size // 2``), or the variable-rate
    RVQ's pinned zero codeword (code 0, with ``residual_tol``); None where a group has none."""
    g = config.group(group)
    if g.scalar_step is not None:
        return g.codebook_size // 2
    return 0 if config.residual_tol is not None else None


def ends_early(group: str, config: OmniSATConfig) -> bool:
    """Whether the group's DoFs may end with an end-of-DoF symbol: ``end_of_dof``, a zero code, more than one."""
    return config.end_of_dof and zero_code(group, config) is not None and config.group(group).num_levels > 1


def symbol_offsets(groups: Sequence[str], config: OmniSATConfig) -> tuple[dict[tuple[str, int], int], int]:
    """``({(group, level): first symbol of its range}, alphabet size)`` for ``groups`` in this order; with
    a group that :func:`ends_early` the alphabet ends with the end-of-DoF symbol (``alphabet size - 1``).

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
    return offsets, off + int(any(ends_early(g, config) for g in groups))


class CodeStream:
    """Where every base symbol of one embodiment's code stream comes from: (group, DoF, level) and its range."""

    def __init__(
        self, layout: ActionLayout, config: OmniSATConfig, offsets: dict[tuple[str, int], int], alphabet_size: int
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
        # A group whose codes are one run of stream positions (DoF-major, in order): that slice, else None.
        self.span: dict[str, slice | None] = {}
        for g, m in self.index.items():
            pos = m.ravel()
            self.span[g] = slice(int(pos[0]), int(pos[-1]) + 1) if (np.diff(pos) == 1).all() else None
        # DoFs that may end early (end_of_dof): (first position, codes, zero symbol), in stream order. A DoF of one
        # code cannot get shorter.
        self.eod = alphabet_size - 1 if any(ends_early(g, config) for g in layout.groups) else None
        self.runs: list[tuple[int, int, int | None]] = []
        for g, dims in layout.groups.items():
            z, n = zero_code(g, config), config.group(g).num_levels
            for j in range(len(dims)):
                start = int(self.index[g][j, 0])
                self.runs.append((start, n, int(self.lo[start] + z) if ends_early(g, config) else None))
        # DoF-major: the runs tile the stream in order, which the end-of-DoF reader relies on.
        assert self.eod is None or [s for s, _, _ in self.runs] == list(np.cumsum([0] + [n for _, n, _ in self.runs])[:-1])
        # Per stream position: its DoF (run), its place in the DoF, the DoF's zero symbol (-1: none).
        self._run_len = np.array([n for _, n, _ in self.runs])
        self._run_j = np.concatenate([np.arange(n) for _, n, _ in self.runs])[None].astype(np.int16)
        zero = np.concatenate([np.full(n, -1 if z is None else z) for _, n, z in self.runs])
        # -1 where the DoF cannot end early: no symbol equals it, so it is never a tail.
        self._zero_at = zero[None].astype(np.int32)
        self._run_stop = np.repeat([s + n for s, n, _ in self.runs], self._run_len)  # the DoF's end, per position
        self._run_starts = np.array([s for s, _, _ in self.runs], dtype=np.intp)
        self._lo32 = self.lo.astype(np.int32)[None]
        self._positions = np.arange(self.length, dtype=np.int32)[None]
        self._zero_symbols, self._zero_slot = np.unique(zero, return_inverse=True)
        # For the grammar: where an end-of-DoF jumps to (the DoF's end; -1 where the DoF cannot end early).
        self.run_end = np.where(zero >= 0, self._run_stop, -1).astype(np.int64)

    def next_place(self, alphabet_size: int) -> np.ndarray:
        """``[length, alphabet_size]``: the stream position after base symbol ``s`` read at position ``p`` (``p + 1``,
        or for the end-of-DoF symbol the DoF's end; ``length``: the stream is complete), -1 where ``s`` is not valid
        at ``p``: the automaton the place coder's words follow."""
        out = np.full((self.length, alphabet_size), -1, dtype=np.int64)
        for p in range(self.length):
            out[p, self.lo[p] : self.hi[p]] = p + 1
            if self.eod is not None and self.run_end[p] >= 0:
                out[p, self.eod] = self.run_end[p]
        return out

    def symbols(self, codes: np.ndarray) -> np.ndarray:
        """Stream-ordered codes ``[B, S]`` -> the base symbols the BPE reads, ``[B, S]``: the stream's symbols, or
        with ``end_of_dof`` each row's symbols first and -1 after its end."""
        return self._symbols(codes, places=False)[0]

    def symbols_and_places(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`symbols` and, per symbol, the stream position it stands for (an end-of-DoF symbol: the first
        position of the run it replaces; -1 after a row's end): where in the stream a coder is."""
        return self._symbols(codes, places=True)  # type: ignore[return-value]

    def _symbols(self, codes: np.ndarray, places: bool) -> tuple[np.ndarray, np.ndarray | None]:
        # int32 / int16 temporaries in C order: half the memory traffic of int64, and no op walks a transposed view
        # (11 -> 4 ms for the 4096 x 181 throughput batch; docs/tokenizer.md, session 16).
        sym = codes.astype(np.int32)
        sym += self._lo32
        where = np.broadcast_to(self._positions, sym.shape) if places else None
        if self.eod is None:
            return sym, where
        # Per DoF, the places it spells out: up to its last non-zero code (a max over the DoF's places, every row at
        # once), and where that leaves a zero tail, its first place, which becomes the end-of-DoF symbol; the rest
        # of the tail is dropped. A DoF that cannot end early has no zero symbol (-1): its last code is "non-zero".
        last = np.maximum.reduceat((sym != self._zero_at) * (self._run_j + 1), self._run_starts, axis=1)
        last = np.repeat(last, self._run_len, axis=1)  # per position (C order: a fancy-index gather is F order)
        sym[self._run_j == last] = self.eod  # never true without a tail (last = the DoF's length)
        keep = self._run_j <= last
        # Each row's kept symbols, in order, moved to its front (boolean indexing reads row-major): -1 after them.
        out = np.full_like(sym, -1)
        front = self._positions < keep.sum(1, keepdims=True)
        out[front] = sym[keep]
        if where is None:
            return out, None
        at = np.full_like(sym, -1)
        at[front] = where[keep]
        return out, at

    def _spelled_out(self, flat: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Read the BPE's symbols back to the stream: ``[B, S]`` symbols (-1 where a row ran out) and the symbols
        each row used (the rest are extra). An end-of-DoF symbol where no DoF may end early stays in place (a code
        of the wrong group); without ``end_of_dof`` every DoF is spelled out."""
        b = len(lengths)
        starts = np.cumsum(lengths) - lengths
        ends = starts + lengths
        if self.eod is not None:
            eods = np.append(np.flatnonzero(flat == self.eod), len(flat))  # a sentinel past every row
        # Where each DoF starts in `flat` and how many of its codes are spelled out: one DoF at a time (DoF-major:
        # the runs tile the stream in order), every row at once, O(rows) per DoF; then one gather for everything.
        run_at = np.empty((b, len(self.runs)), dtype=np.int64)
        run_spelled = np.empty_like(run_at)
        at = starts
        for r, (_, n, zero) in enumerate(self.runs):
            e = np.full(b, n, dtype=np.int64)
            if zero is not None:
                k = eods[np.searchsorted(eods, at).clip(max=len(eods) - 1)]  # the row's next end-of-DoF symbol
                e = np.where(k < ends, np.minimum(k - at, n), n)
            run_at[:, r], run_spelled[:, r] = at, e
            at = at + np.where(e < n, e + 1, n)
        src = np.repeat(run_at, self._run_len, axis=1) + self._run_j  # [B, S]: each code's symbol's place in `flat`
        spelled = self._run_j < np.repeat(run_spelled, self._run_len, axis=1)
        if (at > ends).any():  # a row ran out: what it lacks is missing (-1)
            src = np.where(spelled & (src < ends[:, None]), src, len(flat))
        # After an end-of-DoF symbol: the DoF's zero code, read from past the end of `flat` (-1 there: no zero).
        table = np.concatenate([flat, [-1], self._zero_symbols])
        out = table[np.where(spelled, src, len(flat) + 1 + self._zero_slot)]
        return out, np.minimum(at - starts, lengths)

    def to_codes(
        self, flat: np.ndarray, lengths: np.ndarray, n_bad: np.ndarray
    ) -> tuple[np.ndarray, list[str]]:
        """Decoded base symbols -> stream-ordered codes ``[B, S]`` (-1 = missing) and what was repaired per chunk.

        ``flat``: every chunk's symbols back to back, ``lengths[i]`` of them for chunk ``i``, whose ``n_bad[i]`` ids
        outside the vocabulary were dropped before (what ``CodeBPE.decode_arrays`` returns). A symbol outside its
        position's range becomes -1, an extra one is dropped, a missing one stays -1; each is named in the chunk's
        repair note.
        """
        if self.eod is None and (lengths == self.length).all():  # fixed-length stream, every row complete
            sym, used = flat.reshape(len(lengths), self.length), lengths
        else:
            sym, used = self._spelled_out(flat, lengths)
        in_range = (sym >= self.lo) & (sym < self.hi)
        codes = np.where(in_range, sym - self.lo, -1)
        missing = (sym < 0).sum(1)
        wrong = (~in_range).sum(1) - missing
        extra = lengths - used
        repairs = [""] * len(lengths)
        for i in np.flatnonzero((n_bad > 0) | (extra > 0) | (missing > 0) | (wrong > 0)):
            notes = []
            if n_bad[i]:
                notes.append(f"{int(n_bad[i])} out-of-range ids dropped")
            if extra[i]:
                notes.append(f"{int(extra[i])} extra codes dropped")
            if missing[i]:
                notes.append(f"{int(missing[i])} of {self.length} codes missing, decoded coarse")
            if wrong[i]:
                notes.append(f"{int(wrong[i])} codes of the wrong group/level dropped")
            repairs[i] = "; ".join(notes)
        return codes, repairs
