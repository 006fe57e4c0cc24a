"""Lossless BPE over integer symbol streams, with Hugging Face ``tokenizers``.

Each base symbol (a code of some group, see :mod:`omnisat_train.tokenizer.stream`) becomes one private-use Unicode
character; a plain ``models.BPE`` is trained with no normalizer and no pre-tokenizer, every base character in the
initial alphabet. That avoids what FAST's byte-level setup does: UTF-8 splitting of multi-byte symbols, regex word
splits, and silent drops of symbols unseen in training. Decoding is a table lookup (vectorized in numpy).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from itertools import chain

import numpy as np
from tokenizers import Tokenizer, models, trainers

_PUA_BMP, _PUA_BMP_SIZE, _PUA_SUPP = 0xE000, 6400, 0xF0000


def _char_base(alphabet_size: int) -> int:
    return _PUA_BMP if alphabet_size <= _PUA_BMP_SIZE else _PUA_SUPP


def symbols_to_strings(symbols: np.ndarray, alphabet_size: int) -> list[str]:
    """``[B, S]`` int symbols -> B strings of S characters (no Python loop over characters). A row may end early:
    -1 after its last symbol (numpy drops the trailing NULs they become)."""
    arr = np.ascontiguousarray(np.where(symbols >= 0, symbols + _char_base(alphabet_size), 0).astype(np.uint32))
    return arr.view(f"<U{arr.shape[1]}").ravel().tolist() if arr.shape[1] else [""] * len(arr)


class CodeBPE:
    """BPE tokenizer over symbols ``0 .. alphabet_size-1``; ids are ``0 .. vocab_size-1``."""

    def __init__(self, tokenizer: Tokenizer, alphabet_size: int) -> None:
        self.tokenizer = tokenizer
        self.alphabet_size = alphabet_size
        base = _char_base(alphabet_size)
        vocab = tokenizer.get_vocab()
        self.vocab_size = len(vocab)
        table: list[list[int]] = [[] for _ in range(self.vocab_size)]
        for tok, i in vocab.items():
            table[i] = [ord(ch) - base for ch in tok]
        if any(not t for t in table) or any(not 0 <= s < alphabet_size for t in table for s in t):
            raise ValueError(
                "CodeBPE: vocabulary holds tokens outside the symbol alphabet (corrupt tokenizer file?)"
            )
        present = {t[0] for t in table if len(t) == 1}
        if len(present) != alphabet_size:
            raise ValueError(
                f"CodeBPE: {alphabet_size - len(present)} base symbols missing from the vocabulary; encoding would be lossy"
            )
        # Ragged token table: token i is token_symbols[token_starts[i] : token_starts[i] + token_lengths[i]].
        self.token_lengths = np.array([len(t) for t in table], dtype=np.int64)
        self.token_starts = np.cumsum(self.token_lengths) - self.token_lengths
        self.token_symbols = np.fromiter(chain.from_iterable(table), dtype=np.int64)

    # -- construction ---------------------------------------------------------------------------------------
    @classmethod
    def train(
        cls,
        streams: Iterable[np.ndarray],
        alphabet_size: int,
        vocab_size: int | None,
        min_frequency: int = 2,
    ) -> CodeBPE:
        """Learn merges on symbol streams. ``vocab_size=None`` means no merges (ids == symbols)."""
        if vocab_size is not None and vocab_size < alphabet_size:
            raise ValueError(
                f"BPE vocab_size={vocab_size} is smaller than the base alphabet ({alphabet_size} symbols); "
                "raise the vocab or use fewer base symbols (e.g. symbol_map='group')"
            )
        base = _char_base(alphabet_size)
        alphabet = [chr(base + i) for i in range(alphabet_size)]
        if vocab_size is None or vocab_size == alphabet_size:
            return cls(
                Tokenizer(models.BPE(vocab={c: i for i, c in enumerate(alphabet)}, merges=[])), alphabet_size
            )
        tok = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            show_progress=False,
            special_tokens=[],
            initial_alphabet=alphabet,
            limit_alphabet=alphabet_size,
        )
        strings = (s for block in streams for s in symbols_to_strings(np.atleast_2d(block), alphabet_size))
        tok.train_from_iterator(strings, trainer=trainer)
        return cls(tok, alphabet_size)

    def to_str(self) -> str:
        return self.tokenizer.to_str()

    @classmethod
    def from_str(cls, s: str, alphabet_size: int) -> CodeBPE:
        try:
            tokenizer = Tokenizer.from_str(s)
        except Exception as e:  # the Rust parser raises a bare Exception
            raise ValueError(f"CodeBPE: not a serialized tokenizers BPE model ({e})") from e
        return cls(tokenizer, alphabet_size)

    # -- encode / decode ------------------------------------------------------------------------------------
    def encode(self, symbols: np.ndarray) -> list[list[int]]:
        """``[B, S]`` symbols (a row may end early, -1 after its end) -> ids per row. Checks losslessness (total
        symbol count per row)."""
        strings = symbols_to_strings(symbols, self.alphabet_size)
        encodings = self.tokenizer.encode_batch_fast(strings, add_special_tokens=False)
        ids = [e.ids for e in encodings]
        # Symbols spelled by all the ids against those given: cannot differ with a full base alphabet, and a loss
        # would never be silent anyway. BPE never adds a symbol, so equal totals mean every row is whole; the row
        # is only looked for when they differ.
        counts = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
        flat = np.fromiter(chain.from_iterable(ids), dtype=np.int64, count=int(counts.sum()))
        spelled = self.token_lengths[flat]
        if int(spelled.sum()) != int(np.count_nonzero(symbols >= 0)):
            row_of = np.repeat(np.arange(len(ids)), counts)
            lengths = np.bincount(row_of, weights=spelled, minlength=len(ids))
            expected = (symbols >= 0).sum(1)
            bad = int(np.argmax(lengths != expected))
            raise RuntimeError(f"BPE encode lost symbols in row {bad}: {lengths[bad]:.0f} != {expected[bad]}")
        return ids

    def decode(self, ids: Sequence[Sequence[int]]) -> tuple[list[np.ndarray], np.ndarray]:
        """Ids per row -> (symbol arrays per row, per-row count of out-of-range ids that were dropped)."""
        symbols, per_row, n_bad = self.decode_flat(ids)
        return np.split(symbols, np.cumsum(per_row)[:-1]), n_bad

    def decode_flat(self, ids: Sequence[Sequence[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids per row -> (all rows' symbols concatenated, symbols per row, out-of-range ids dropped per row)."""
        counts = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
        flat = np.fromiter(chain.from_iterable(ids), dtype=np.int64, count=int(counts.sum()))
        return self.decode_arrays(flat, counts)

    def decode_arrays(
        self, flat: np.ndarray, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`decode_flat` of ids already flattened (``[N]`` int64) with ``counts[i]`` ids in row i."""
        bad = (flat < 0) | (flat >= self.vocab_size)
        n_bad = np.zeros(len(counts), dtype=np.int64)
        if bad.any():
            row_of = np.repeat(np.arange(len(counts)), counts)
            n_bad = np.bincount(row_of[bad], minlength=len(counts))
            flat = flat[~bad]
            counts = counts - n_bad
        sym_len = self.token_lengths[flat]
        # Ragged gather: output position j of token n reads token_symbols[token_starts[flat[n]] + j].
        ends = np.cumsum(sym_len)
        out_start = ends - sym_len
        gather = np.arange(int(ends[-1]) if len(ends) else 0) + np.repeat(self.token_starts[flat] - out_start, sym_len)
        symbols = self.token_symbols[gather]
        row_ends = np.concatenate([[0], ends])[np.cumsum(counts)]  # symbols up to each row's last token
        per_row = np.diff(row_ends, prepend=0)
        return symbols, per_row, n_bad
