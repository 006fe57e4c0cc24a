"""Which token ids may come next inside an action packet, so that every generated packet decodes strictly.

A tokenizer's packet is a fixed-length stream of base symbols (OmniSAT: one code per DoF and level, each position
drawing from its group's alphabet; FAST: T·D coefficients; BEAST / binning: one bin per value) cut into tokens, each
of which expands to one or more symbols. A token may start at stream position ``p`` when all of its symbols fit the
positions ``p, p + 1, ...`` and it does not run past the end. At every position at least one token fits (the base
symbols are all in the vocabulary), so a decoder that only picks allowed tokens always completes a well-formed
packet in at most ``length`` tokens, and the end of the packet is known exactly: position ``length``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PacketGrammar:
    """Allowed tokens per stream position of one embodiment's packet (ids are the tokenizer's local ids)."""

    length: int
    """Base symbols in a packet."""
    token_lengths: np.ndarray
    """``[V]`` symbols per token id."""
    allowed: np.ndarray
    """``[length + 1, V]`` bool: token ``v`` may start at position ``p``; row ``length`` (packet full) is all False."""

    @classmethod
    def from_tokens(cls, token_symbols: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> PacketGrammar:
        """``token_symbols[v]``: the symbols token ``v`` expands to; position ``p`` accepts ``lo[p] <= s < hi[p]``."""
        length = len(lo)
        lengths = np.array([len(s) for s in token_symbols], dtype=np.int64)
        width = int(lengths.max(initial=1))
        table = np.full((len(lengths), width), -1, dtype=np.int64)  # [V, max symbols], -1 past a token's end
        for i, s in enumerate(token_symbols):
            table[i, : len(s)] = s
        # Positions padded past the end accept nothing, so a token running over the end never fits.
        lo_pad = np.concatenate([lo, np.full(width, 1)])
        hi_pad = np.concatenate([hi, np.zeros(width, dtype=np.int64)])
        p = np.arange(length + 1)[:, None]
        allowed = (lengths[None] > 0) & (p + lengths[None] <= length)
        for j in range(width):
            sym = table[:, j][None]  # [1, V]
            fits = (lo_pad[p + j] <= sym) & (sym < hi_pad[p + j])
            allowed &= fits | (j >= lengths[None])
        return cls(length=length, token_lengths=lengths, allowed=allowed)

    @classmethod
    def fixed_length(cls, length: int, vocab_size: int) -> PacketGrammar:
        """One symbol per token and any token anywhere (BEAST, binning): only the length is constrained."""
        allowed = np.zeros((length + 1, vocab_size), dtype=bool)
        allowed[:length] = True
        return cls(length=length, token_lengths=np.ones(vocab_size, dtype=np.int64), allowed=allowed)

    def shifted(self, offset: int, vocab_size: int) -> PacketGrammar:
        """The same grammar for ids ``offset ..`` of a ``vocab_size`` id space (one member of a shared id space)."""
        lengths = np.zeros(vocab_size, dtype=np.int64)
        allowed = np.zeros((self.length + 1, vocab_size), dtype=bool)
        n = len(self.token_lengths)
        lengths[offset : offset + n] = self.token_lengths
        allowed[:, offset : offset + n] = self.allowed
        return PacketGrammar(length=self.length, token_lengths=lengths, allowed=allowed)

    def check(self, ids: list[int]) -> bool:
        """Whether ``ids`` is a complete packet this grammar allows (what a constrained decoder produces)."""
        p = 0
        for i in ids:
            if not (0 <= i < len(self.token_lengths)) or not self.allowed[p, i]:
                return False
            p += int(self.token_lengths[i])
        return p == self.length
