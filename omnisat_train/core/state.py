"""Proprioceptive state as tokens: per-dimension bins, one token per bin or written as numbers (pi0-FAST).

A frame's state (joint / end-effector / gripper readings, ``[S]`` floats) is clipped to a robust per-dimension
range fitted on the dataset (1st..99th percentile, widened by 5% of the range so a rare extreme still lands in an
end bin, not outside) and cut into ``bins`` equal bins. The ids sit between a frame's views and its action packet
and are context only (never a loss target). Two ways to write a bin, chosen by the text tokenizer:

- **State tokens** (when the tokenizer holds ``<|state 0000|>`` .. ``<|state {bins-1}|>``, see
  :func:`add_state_tokens`): one id per dimension, ``S`` ids per frame. Their embedding rows start on a line from
  the lowest bin to the highest (:func:`init_state_embeddings`), so neighbouring bins start as neighbours.
- **Digits** (any other tokenizer): ``"12 200 7 ..."`` through the model's own text tokenizer, as pi0-FAST does;
  no new rows, but ~3–4 ids per dimension, and a small model must learn place value before it can use them.

Measured in Meta-World (``docs/closed_loop.md``, 1.5 M-parameter policy, 800 steps): state tokens reach a
training loss of 0.81 where digits reach 2.57, with a quarter of the prompt, so :mod:`omnisat_train.sim` uses them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

STATE_STATS_VERSION = 1
#: Name of the quantizer's json next to an embodiment's shards and in a checkpoint (``state_stats/<emb>.json``).
STATE_STATS_FILE = "state_stats.json"
#: One token per state bin (plain added tokens, like Emu3's visual tokens).
STATE_TOKEN = "<|state {:04d}|>"


@dataclass(frozen=True)
class StateQuantizer:
    """Per-dimension bins over ``[low, high]`` (fitted by :meth:`fit`, saved as json with the shards)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    bins: int = 256

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high) or not self.low:
            raise ValueError(f"StateQuantizer: low/high must be non-empty and of one length, got "
                             f"{len(self.low)} / {len(self.high)}")  # fmt: skip
        if not 2 <= self.bins <= 10_000:
            raise ValueError(f"StateQuantizer: bins must be in [2, 10000], got {self.bins}")
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
            raise ValueError("StateQuantizer: every dimension needs finite low < high")

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def fit(cls, states: np.ndarray, bins: int = 256) -> StateQuantizer:
        """Robust range per dimension from ``[N, S]`` states (a constant dimension gets a unit-wide range)."""
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 2 or len(s) == 0:
            raise ValueError(f"StateQuantizer.fit: states must be [N, S] with N > 0, got shape {s.shape}")
        lo, hi = np.percentile(s, 1, axis=0), np.percentile(s, 99, axis=0)
        pad = 0.05 * (hi - lo)
        lo, hi = lo - pad, hi + pad
        flat = hi - lo < 1e-6
        lo, hi = np.where(flat, lo - 0.5, lo), np.where(flat, hi + 0.5, hi)
        return cls(tuple(float(x) for x in lo), tuple(float(x) for x in hi), bins)

    def quantize(self, state: np.ndarray) -> np.ndarray:
        """``[..., S]`` floats -> ``[..., S]`` int bins in ``[0, bins)`` (values outside the range clip)."""
        s = np.asarray(state, dtype=np.float64)
        if s.shape[-1:] != (self.dim,):
            raise ValueError(f"state has {s.shape[-1:] or 'no'} dims, expected {self.dim}")
        if not np.isfinite(s).all():
            raise ValueError("state holds a non-finite value")
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        b = np.floor((s - lo) / (hi - lo) * self.bins)
        return np.clip(b, 0, self.bins - 1).astype(np.int64)

    def dequantize(self, bins: np.ndarray) -> np.ndarray:
        """Bin centres in the state's units (for inspection and tests)."""
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return (lo + (np.asarray(bins) + 0.5) / self.bins * (hi - lo)).astype(np.float32)

    def text(self, state: np.ndarray) -> str:
        """One ``[S]`` state -> ``"12 200 7"``, what a tokenizer without state tokens encodes."""
        return " ".join(str(int(b)) for b in self.quantize(np.asarray(state).reshape(-1)))

    def token_ids(self, text_tokenizer: Any, states: Sequence[np.ndarray]) -> list[list[int]]:
        """Text-tokenizer ids of each ``[S]`` state: one state token per dimension when the tokenizer holds
        them (:func:`state_token_lookup`), else the digits of :meth:`text`. Pretokenization and serving both
        call this, so a policy always sees its state the way it was trained."""
        if not len(states):
            return []
        lookup = state_token_lookup(text_tokenizer, self.bins)
        if lookup is not None:
            return [lookup[self.quantize(np.asarray(s).reshape(-1))].tolist() for s in states]
        texts = [self.text(s) for s in states]
        return [list(x) for x in text_tokenizer(texts, add_special_tokens=False)["input_ids"]]

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": STATE_STATS_VERSION, "low": list(self.low), "high": list(self.high),
                "bins": self.bins}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StateQuantizer:
        if d.get("format_version") != STATE_STATS_VERSION:
            raise ValueError(f"state stats format_version {d.get('format_version')!r}, expected {STATE_STATS_VERSION}")
        try:
            return cls(tuple(float(x) for x in d["low"]), tuple(float(x) for x in d["high"]), int(d["bins"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"state stats lack or mistype a field ({e})") from None


# ------------------------------------------------------------------------------------------------ state tokens
def add_state_tokens(text_tokenizer: Any, bins: int) -> None:
    """Register ``<|state 0000|>`` .. for ``bins`` bins with an HF text tokenizer (appended after its vocabulary).

    The model needs embedding rows for them: a random model built from a config sized to ``len(tokenizer)``
    has them; for a pretrained decoder resize its embeddings to ``len(tokenizer)`` before ``add_action_tokens``
    (which refuses a tokenizer longer than the model). Already present: nothing changes."""
    if state_token_lookup(text_tokenizer, bins) is not None:
        return
    from tokenizers import AddedToken

    text_tokenizer.add_tokens([AddedToken(STATE_TOKEN.format(i), special=False, normalized=False)
                               for i in range(bins)])  # fmt: skip


def state_token_lookup(text_tokenizer: Any, bins: int) -> np.ndarray | None:
    """``[bins]`` ids of the state tokens, or ``None`` when the tokenizer has none; a tokenizer holding some but
    not all of them (another bin count) is an error, not a silent fallback to digits."""
    names = [STATE_TOKEN.format(i) for i in range(bins + 1)]
    ids = text_tokenizer.convert_tokens_to_ids(names)
    unk = getattr(text_tokenizer, "unk_token_id", None)
    known = [i is not None and i != unk for i in ids]
    if not known[0]:
        return None
    if not all(known[:bins]) or known[bins]:
        have = sum(1 for name in text_tokenizer.get_vocab() if name.startswith("<|state "))
        raise ValueError(f"the text tokenizer holds {have} state tokens, the state quantizer has {bins} bins")
    return np.asarray(ids[:bins], dtype=np.int64)


def _held_state_tokens(text_tokenizer: Any) -> np.ndarray | None:
    """The ids of every state token the tokenizer holds, bin order (None: none; a gap in their numbering is an
    error)."""
    bins = sum(1 for name in text_tokenizer.get_vocab() if name.startswith("<|state "))
    return state_token_lookup(text_tokenizer, bins) if bins else None  # numbered 0 .. bins-1, nothing else


def state_token_count(text_tokenizer: Any) -> int:
    """How many state tokens the tokenizer holds (0: none; a gap in their numbering is an error)."""
    held = _held_state_tokens(text_tokenizer)
    return 0 if held is None else len(held)


def init_state_embeddings(model: Any, text_tokenizer: Any, *, seed: int = 0) -> bool:
    """Put the state tokens' input-embedding rows on a line from the lowest bin to the highest.

    Bin ``k`` starts at ``(1 - u)·a + u·b`` (``u = k / (bins - 1)``; ``a``, ``b`` random, at the scale of the
    existing rows): neighbouring bins start as neighbours, so a value the training data holds rarely is read
    like its neighbours from the first step (training then moves each row freely). Returns False when the
    tokenizer has no state tokens. Call it on the unwrapped model before ``accelerator.prepare`` (under ZeRO-3 the
    rows are gathered)."""
    import torch

    from omnisat_train.core.vocab import _gathered

    lookup = _held_state_tokens(text_tokenizer)
    if lookup is None or len(lookup) < 2:
        return False
    bins = len(lookup)
    weight = model.get_input_embeddings().weight
    with _gathered([weight]), torch.no_grad():
        if int(lookup.max()) >= weight.shape[0]:
            raise ValueError(f"state token id {int(lookup.max())} is beyond the model's {weight.shape[0]} rows")
        g = torch.Generator().manual_seed(seed)
        scale = float(weight.float().std())
        ends = torch.randn(2, weight.shape[1], generator=g) * scale
        u = torch.linspace(0.0, 1.0, bins).unsqueeze(1)
        rows = (1 - u) * ends[0] + u * ends[1]
        weight[torch.as_tensor(lookup)] = rows.to(weight.dtype)
    return True



# ------------------------------------------------------------------------------------------------ augmentation
class StateJitter:
    """Training-time augmentation: every state token in a batch moves to a bin up to ``max_shift`` away (uniform
    integer in ``[-max_shift, max_shift]``, clipped to the end bins).

    Why: with a few hundred demonstrations a small decoder keys each one by its exact state tokens and memorizes
    its actions (``docs/closed_loop.md``: open-loop error 0.007 on its training demos, 0.05-0.17 on unseen
    layouts). Jittered bins carry the same targets, so neighbouring bins must read alike. Only inputs move: state
    tokens are context, never loss targets. Draws come from torch's global generator, which checkpoints save and
    resume restores, so a resumed run jitters as the uninterrupted one would."""

    def __init__(self, lookup: np.ndarray, max_shift: int) -> None:
        import torch

        if max_shift < 1:
            raise ValueError(f"StateJitter: max_shift must be >= 1, got {max_shift}")
        ids = torch.as_tensor(np.asarray(lookup, dtype=np.int64))
        if ids.ndim != 1 or len(ids) < 2:
            raise ValueError(f"StateJitter: lookup must hold >= 2 state token ids, got shape {tuple(ids.shape)}")
        self.ids, self.max_shift = ids, int(max_shift)
        self.bin_of = torch.full((int(ids.max()) + 1,), -1, dtype=torch.long)
        self.bin_of[ids] = torch.arange(len(ids))

    @classmethod
    def for_tokenizer(cls, text_tokenizer: Any, max_shift: int) -> StateJitter:
        """The jitter over the state tokens ``text_tokenizer`` holds (none held is an error: a state written as
        digits has no bins to move)."""
        lookup = _held_state_tokens(text_tokenizer)
        if lookup is None:
            raise ValueError("state jitter needs state tokens (<|state 0000|> ..) in the text tokenizer; it holds "
                             "none (a state written as digits cannot be jittered: set data.state_jitter 0)")  # fmt: skip
        return cls(lookup, max_shift)

    def __call__(self, input_ids: Any) -> Any:
        """``input_ids`` (a long tensor, any shape) with every state token moved; other ids unchanged (a new
        tensor; the input is not modified)."""
        import torch

        top = len(self.bin_of) - 1
        bins = self.bin_of[input_ids.clamp(0, top)]
        bins = torch.where((input_ids >= 0) & (input_ids <= top), bins, -1)
        hit = bins >= 0
        if not bool(hit.any()):
            return input_ids
        shift = torch.randint(-self.max_shift, self.max_shift + 1, (int(hit.sum()),))
        out = input_ids.clone()
        out[hit] = self.ids[(bins[hit] + shift).clamp(0, len(self.ids) - 1)].to(out.dtype)
        return out
