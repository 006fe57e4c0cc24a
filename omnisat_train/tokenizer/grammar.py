"""Which token ids may come next inside an action packet, so that every generated packet decodes strictly.

A tokenizer's packet is a stream of base symbols (OmniSAT: one code per DoF and level, each position drawing from
its group's alphabet; FAST: T·D coefficients; BEAST / binning: one bin per value) cut into tokens, each of which
expands to one or more symbols. The grammar is an automaton over the stream positions ``0 .. length``: token ``v``
read at position ``p`` leads to ``next_position[p, v]``, or -1 where it does not fit (a symbol outside its
position's range, or a run past the end). A plain symbol moves one position on. OmniSAT's end-of-DoF symbol
(``OmniSATConfig.end_of_dof``) stands for the rest of a DoF's codes, all zero: read inside such a DoF it jumps to
the DoF's end, anywhere else it does not fit. At every position before ``length`` at least one token fits (the base
symbols are all in the vocabulary), so a decoder that only picks allowed tokens always completes a well-formed
packet in at most ``length`` tokens, and the end of the packet is known exactly: position ``length``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PacketGrammar:
    """Allowed tokens and where they lead, per stream position of one embodiment's packet (local ids)."""

    length: int
    """Stream positions of a packet (base symbols when every code is spelled out)."""
    token_lengths: np.ndarray
    """``[V]`` symbols per token id."""
    next_position: np.ndarray
    """``[length + 1, V]`` int64: the position after token ``v`` read at position ``p``; -1 where ``v`` does not fit
    there. Row ``length`` (packet full) is all -1."""

    @property
    def allowed(self) -> np.ndarray:
        """``[length + 1, V]`` bool: token ``v`` may start at position ``p``."""
        return self.next_position >= 0

    @classmethod
    def from_tokens(
        cls,
        token_symbols: list[np.ndarray],
        lo: np.ndarray,
        hi: np.ndarray,
        end_of_run: int | None = None,
        run_end: np.ndarray | None = None,
    ) -> PacketGrammar:
        """``token_symbols[v]``: the symbols token ``v`` expands to; position ``p`` accepts ``lo[p] <= s < hi[p]``.

        ``end_of_run`` (a symbol) with ``run_end[p]`` (``[length]``: the end of the DoF that position ``p`` belongs to
        where that DoF may end early, else -1): the end-of-DoF symbol, read at ``p``, leads to ``run_end[p]``."""
        length = len(lo)
        lengths = np.array([len(s) for s in token_symbols], dtype=np.int64)
        width = int(lengths.max(initial=1))
        table = np.full((len(lengths), width), -1, dtype=np.int64)  # [V, max symbols], -1 past a token's end
        for i, s in enumerate(token_symbols):
            table[i, : len(s)] = s
        # Index `dead` (past the end, or after a misfit) accepts nothing: lo 1 > hi 0, no run end.
        dead = length + width
        lo_pad = np.concatenate([lo, np.ones(width + 1, dtype=np.int64)])
        hi_pad = np.concatenate([hi, np.zeros(width + 1, dtype=np.int64)])
        ends = np.full(length, -1, dtype=np.int64) if run_end is None else np.asarray(run_end, dtype=np.int64)
        end_pad = np.concatenate([ends, np.full(width + 1, -1, dtype=np.int64)])
        state = np.repeat(np.arange(length + 1)[:, None], len(lengths), axis=1)  # [length + 1, V]
        state[length] = dead  # a full packet takes no more tokens
        state[:, lengths == 0] = dead
        for j in range(width):
            sym = table[:, j][None]  # [1, V]
            active = j < lengths[None]
            plain = (lo_pad[state] <= sym) & (sym < hi_pad[state])
            step = np.where(plain, state + 1, dead)
            if end_of_run is not None:
                jump = end_pad[state]
                step = np.where(sym == end_of_run, np.where(jump >= 0, jump, dead), step)
            state = np.where(active, np.minimum(step, dead), state)
        next_position = np.where(state > length, -1, state)
        return cls(length=length, token_lengths=lengths, next_position=next_position)

    @classmethod
    def fixed_length(cls, length: int, vocab_size: int) -> PacketGrammar:
        """One symbol per token and any token anywhere (BEAST, binning): only the length is constrained."""
        nxt = np.full((length + 1, vocab_size), -1, dtype=np.int64)
        nxt[:length] = np.arange(1, length + 1)[:, None]
        return cls(length=length, token_lengths=np.ones(vocab_size, dtype=np.int64), next_position=nxt)

    def shifted(self, offset: int, vocab_size: int) -> PacketGrammar:
        """The same grammar for ids ``offset ..`` of a ``vocab_size`` id space (one member of a shared id space)."""
        lengths = np.zeros(vocab_size, dtype=np.int64)
        nxt = np.full((self.length + 1, vocab_size), -1, dtype=np.int64)
        n = len(self.token_lengths)
        lengths[offset : offset + n] = self.token_lengths
        nxt[:, offset : offset + n] = self.next_position
        return PacketGrammar(length=self.length, token_lengths=lengths, next_position=nxt)

    def check(self, ids: list[int]) -> bool:
        """Whether ``ids`` is a complete packet this grammar allows (what a constrained decoder produces)."""
        p = 0
        for i in ids:
            if not (0 <= i < len(self.token_lengths)) or p < 0 or p >= self.length:
                return False
            p = int(self.next_position[p, i])
        return p == self.length
