"""FAST (Pertsch et al. 2025): orthonormal DCT over time, ``round(coef * scale)``, BPE over the integer stream.

As in the reference processor: per chunk the ``[T, D]`` coefficient matrix is flattened row-major (frequency-major:
all DoFs at frequency 0, then frequency 1, ...), shifted by ``min_token`` (the smallest training coefficient) and
BPE-coded with a vocabulary of ``vocab_size`` (1024 or 2048; the alphabet is the training integer range). Two
deliberate differences, both against failure modes measured on the reference (its byte-level BPE has no
``unk_token`` and silently drops byte symbols unseen in training, so a chunk beyond the fitted range encodes
without error and decodes to the all-zero chunk; its decode returns the all-zero chunk on a wrong length):

- BPE is a plain ``tokenizers`` ``models.BPE`` with one Unicode private-use character per integer symbol and no
  byte-level pre-tokenizer, so there are no UTF-8 byte splits, no regex word splits and nothing to drop silently;
- every coefficient is range-checked on encode (out of range: an error, or clipped and reported) and every decode
  checks ids and length (strict error, or a flagged pad/truncate repair): no silent all-zero or garbage chunk.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from tokenizers import Tokenizer, models, trainers

from omnisat_train.tokenizer.base import range_violations
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout

# Symbol s -> one code point: the BMP private-use area, then supplementary private-use area A (no surrogates).
_PUA_BMP, _PUA_BMP_SIZE, _PUA_A = 0xE000, 0xF8FF - 0xE000 + 1, 0xF0000
MAX_ALPHABET = _PUA_BMP_SIZE + 0xFFFD


@dataclass(frozen=True)
class FASTConfig:
    scale: float = 10.0
    """Coefficients are rounded after multiplying by this (the accuracy / length knob; reference default 10)."""
    vocab_size: int = 2048
    """BPE vocabulary including the integer alphabet (reference: 1024 default, 2048 for the released FAST+)."""
    min_frequency: int = 2
    """A pair must occur this often in the training streams to become a merge (reference: 2)."""
    order: str = "frequency"
    """Stream order: "frequency" (reference: all DoFs per frequency) or "dof" (all frequencies of one DoF first)."""
    word_split: str = "none"
    """"none": one chunk is one BPE word. "reference": cut the stream into words where the reference's byte-level
    GPT-2 regex cuts its ``chr(int - min_token)`` string (digits / letters / punctuation runs), so merges never cross
    those cuts. That reproduces the reference's token counts (~10% more tokens at scale 10); for comparisons only."""

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"FASTConfig.scale must be > 0, got {self.scale}")
        if self.order not in ("frequency", "dof"):
            raise ValueError(f"FASTConfig.order must be 'frequency' or 'dof', got {self.order!r}")
        if self.word_split not in ("none", "reference"):
            raise ValueError(f"FASTConfig.word_split must be 'none' or 'reference', got {self.word_split!r}")


@lru_cache(maxsize=64)
def dct_matrix(n: int) -> np.ndarray:
    """Orthonormal DCT-II ``[n, n]`` (row k = frequency k); its transpose is the inverse (DCT-III)."""
    k = np.arange(n)[:, None]
    t = np.arange(n)[None, :]
    c = np.sqrt(2.0 / n) * np.cos(np.pi * (2 * t + 1) * k / (2 * n))
    c[0] /= np.sqrt(2.0)
    return c


def _codepoints(symbols: np.ndarray) -> np.ndarray:
    return np.where(symbols < _PUA_BMP_SIZE, _PUA_BMP + symbols, _PUA_A + symbols - _PUA_BMP_SIZE).astype(
        np.uint32
    )


def _symbols(text: str) -> np.ndarray:
    cp = np.frombuffer(text.encode("utf-32-le"), dtype=np.uint32).astype(np.int64)
    return np.where(cp >= _PUA_A, cp - _PUA_A + _PUA_BMP_SIZE, cp - _PUA_BMP)


def _strings(symbols: np.ndarray) -> list[str]:
    """``[B, L]`` symbols -> B strings, via one utf-32 decode per row (no per-char Python loop)."""
    cps = _codepoints(symbols)
    return [row.tobytes().decode("utf-32-le") for row in cps]


def _reference_words(symbols: np.ndarray, strings: list[str]) -> list[list[str]]:
    """Split each stream where the reference's ``ByteLevel(use_regex=True)`` pre-tokenizer splits ``chr(symbol)``."""
    from tokenizers import pre_tokenizers

    splitter = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    out = []
    for row, text in zip(symbols, strings):
        ref = (
            row.astype(np.uint32).tobytes().decode("utf-32-le")
        )  # the reference's chr(int - min_token) string
        out.append([text[a:b] for _, (a, b) in splitter.pre_tokenize_str(ref)])
    return out


class FASTTokenizer(BaselineTokenizer):
    """The FAST baseline behind the shared tokenizer interface (see module docstring)."""

    kind = "fast"
    config_cls = FASTConfig

    # --- coefficients ---------------------------------------------------------------------------------------------
    def _ints(self, x: np.ndarray) -> np.ndarray:
        """``[B, T, Dc]`` normalized -> ``[B, T*Dc]`` rounded coefficients in stream order."""
        return self._coefficients(x, self.config)

    @staticmethod
    def _coefficients(x: np.ndarray, config: FASTConfig) -> np.ndarray:
        # One 2-D float64 GEMM over [B·D, T] rows: fast, and each coefficient is the same dot product whatever the
        # batch (so a chunk's ids do not depend on its neighbours).
        b, t, d = x.shape
        rows = np.ascontiguousarray(x.transpose(0, 2, 1), dtype=np.float64).reshape(b * d, t)
        q = np.rint((rows @ dct_matrix(t).T) * config.scale).astype(np.int64).reshape(b, d, t)  # [B, D, K]
        if config.order != "dof":
            q = q.transpose(0, 2, 1)  # frequency-major, as the reference
        return q.reshape(b, -1)

    # --- fit ------------------------------------------------------------------------------------------------------
    @classmethod
    def _fit_state(cls, x, config: FASTConfig, layout: ActionLayout) -> tuple[dict[str, np.ndarray], dict]:
        rows = (
            [cls._coefficients(x, config)]
            if isinstance(x, np.ndarray)
            else [cls._coefficients(c[None], config) for c in x]
        )
        lo = int(min(r.min() for r in rows))
        hi = int(max(r.max() for r in rows))
        alphabet = hi - lo + 1
        if alphabet > min(config.vocab_size, MAX_ALPHABET):
            raise ValueError(
                f"FAST: the training coefficients span {alphabet} integers at scale {config.scale}, more than "
                f"vocab_size={config.vocab_size}; raise vocab_size or lower scale"
            )
        strings = [s for r in rows for s in cls._words(r - lo, config)]
        bpe = Tokenizer(models.BPE())  # no normalizer, no pre-tokenizer: one chunk = one word of symbols
        trainer = trainers.BpeTrainer(
            vocab_size=config.vocab_size,
            min_frequency=config.min_frequency,
            special_tokens=[],
            initial_alphabet=list(_strings(np.arange(alphabet)[None])[0]),
            limit_alphabet=alphabet,
            show_progress=False,
        )
        bpe.train_from_iterator(strings, trainer=trainer)
        return {}, {"min_token": lo, "max_token": hi, "bpe": json.loads(bpe.to_str())}

    def _setup(self) -> None:
        self.min_token = int(self.extra["min_token"])
        self.max_token = int(self.extra["max_token"])
        try:
            self.bpe = Tokenizer.from_str(json.dumps(self.extra["bpe"]))
        except Exception as e:  # the Rust parser raises a bare Exception
            raise ValueError(f"FAST: the stored BPE model does not parse ({e})") from e
        vocab = self.bpe.get_vocab()
        self._id_symbols: list[np.ndarray] = [np.zeros(0, np.int64)] * len(vocab)
        for tok, i in vocab.items():
            self._id_symbols[i] = _symbols(tok)
        alphabet = self.max_token - self.min_token + 1
        missing = alphabet - sum(len(s) == 1 for s in self._id_symbols)
        if missing:
            raise ValueError(f"FAST: the BPE vocabulary lacks {missing} of the {alphabet} alphabet symbols")

    @property
    def vocab_size(self) -> int:
        return len(self._id_symbols)

    # --- encode / decode ------------------------------------------------------------------------------------------
    def _encode_norm(self, x: np.ndarray) -> tuple[list[list[int]], np.ndarray, list[str]]:
        q = self._ints(x)
        t, dc = x.shape[1], x.shape[2]

        def locate(b: int, i: tuple[int, ...]) -> str:
            k, d = divmod(i[0], dc) if self.config.order != "dof" else divmod(i[0], t)[::-1]
            return f"dof {self.coded[d]}, frequency {k} (stream position {i[0]})"

        bad, reasons = range_violations(
            q, self.min_token, self.max_token, what="rounded DCT coefficients", locate=locate
        )
        q = np.clip(q, self.min_token, self.max_token)
        sym = q - self.min_token
        if self.config.word_split == "reference":
            words = _reference_words(sym, _strings(sym))
            encs = self.bpe.encode_batch_fast(words, is_pretokenized=True, add_special_tokens=False)
        else:
            encs = self.bpe.encode_batch_fast(_strings(sym), add_special_tokens=False)
        return [e.ids for e in encs], bad, reasons

    @staticmethod
    def _words(symbols: np.ndarray, config: FASTConfig) -> list[str]:
        """BPE training words of ``[B, L]`` symbol streams (one per chunk, or the reference's regex pieces)."""
        strings = _strings(symbols)
        if config.word_split == "none":
            return strings
        return [w for ws in _reference_words(symbols, strings) for w in ws]

    def decode_coefficients(self, ids: list[list[int]], length: int, strict: bool):
        """Ids -> ``[B, length]`` integer stream (zero coefficients where repaired), valid mask, repair notes."""
        out = np.full((len(ids), length), 0, dtype=np.int64)
        valid = np.ones(len(ids), dtype=bool)
        repairs = [""] * len(ids)
        n_vocab = len(self._id_symbols)
        table = self._id_symbols
        for b, seq in enumerate(ids):
            notes = []
            if any(i < 0 or i >= n_vocab for i in seq):
                n_bad = sum(i < 0 or i >= n_vocab for i in seq)
                notes.append(f"{n_bad} ids outside [0, {n_vocab}) dropped")
                seq = [i for i in seq if 0 <= i < n_vocab]
            sym = np.concatenate([table[i] for i in seq]) if seq else np.zeros(0, np.int64)
            if len(sym) != length:
                notes.append(
                    f"{len(sym)} coefficients for {length} expected ("
                    + ("padded with zeros" if len(sym) < length else "truncated")
                    + ")"
                )
                sym = np.r_[sym, np.full(max(0, length - len(sym)), -self.min_token)][:length]
            if notes:
                valid[b] = False
                repairs[b] = "; ".join(notes)
            out[b] = sym + self.min_token
        return out, valid, repairs

    def _grammar(self, horizon: int) -> PacketGrammar:
        """Any coefficient fits any position; a packet is exactly ``horizon x D`` coefficients."""
        n = horizon * len(self.coded)
        alphabet = self.max_token - self.min_token + 1
        return PacketGrammar.from_tokens(self._id_symbols, np.zeros(n, np.int64), np.full(n, alphabet))

    def _decode_norm(self, ids, horizon: int, strict: bool):
        dc = len(self.coded)
        q, valid, repairs = self.decode_coefficients(ids, horizon * dc, strict)
        if self.config.order == "dof":
            coef = q.reshape(len(q), dc, horizon).transpose(0, 2, 1)
        else:
            coef = q.reshape(len(q), horizon, dc)
        x = np.einsum("kt,bkd->btd", dct_matrix(horizon), coef / self.config.scale)
        return x.astype(np.float32), valid, repairs

    def quantization_error(self, chunks) -> np.ndarray:
        """``[B, T, Dc]`` normalized error of DCT -> round -> inverse DCT alone (what a lossless BPE gives)."""
        x = self.normalize(chunks)
        q = self._ints(x)
        T, dc = x.shape[1], x.shape[2]
        coef = (
            q.reshape(len(q), dc, T).transpose(0, 2, 1)
            if self.config.order == "dof"
            else q.reshape(len(q), T, dc)
        )
        return np.einsum("kt,bkd->btd", dct_matrix(T), coef / self.config.scale) - x
