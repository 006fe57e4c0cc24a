"""Append the action vocabulary to a Hugging Face causal LM: new embedding rows, never reused text ids.

Emu3's vocabulary (184,622 ids) is already full: text BPE, 205 reserved ``<|extra_i|>`` slots, the image specials and
32,768 visual tokens. UniVLA and openpi put action tokens on top of the last text ids, which makes an action id
indistinguishable from a text id by range. Here the action tokenizer's ids get fresh rows after the existing ones:

    [0, first_id)                         the model's original vocabulary (text, image specials, visual tokens)
    [first_id, first_id + size)           action-tokenizer ids 0 .. size-1
    action_start_id, action_end_id        the packet delimiters
    embodiment tag ids (optional)         one ``<|embodiment NAME|>`` per embodiment, in the tokenizer's order
    [num_used, vocab_size)                padding rows (pad_to_multiple_of); never targets, never generated

The result is an :class:`ActionVocab`, saved as ``action_vocab.json`` next to ``save_pretrained`` output and checked
at load time against the action tokenizer's ``content_hash``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from omnisat_train.atomic import atomic_write_json
from omnisat_train.tokenizer.base import ActionTokenizer

ACTION_VOCAB_FILE = "action_vocab.json"
FORMAT_VERSION = 1

ACTION_TOKEN = "<|action {:06d}|>"
ACTION_START = "<|action start|>"
ACTION_END = "<|action end|>"
EMBODIMENT_TAG = "<|embodiment {}|>"
# Fillers align a text tokenizer that is shorter than the model's embedding matrix (e.g. Qwen2: 151,665 tokens,
# 151,936 rows) so that tokenizer ids and model ids stay the same numbers.
RESERVED_TOKEN = "<|omnisat reserved {}|>"

InitMode = Literal["mean", "normal"]


class ActionVocabMismatchError(ValueError):
    """A model's action vocabulary does not match the action tokenizer (or the model) it is used with."""


@dataclass(frozen=True)
class ActionVocab:
    """Where the action tokens live in a model's vocabulary. Immutable; saved with every checkpoint."""

    first_id: int
    """Model id of action-tokenizer id 0 (= number of rows the model had before :func:`add_action_tokens`)."""
    size: int
    """Number of action-tokenizer ids (the tokenizer's ``vocab_size``)."""
    action_start_id: int
    """Model id of ``<|action start|>``, which opens every action packet."""
    action_end_id: int
    """Model id of ``<|action end|>``, which closes every action packet (and is a training target)."""
    embodiments: tuple[str, ...]
    """Embodiment names in the action tokenizer's order; ``embodiment_id`` in samples indexes this tuple."""
    embodiment_tag_ids: tuple[int, ...]
    """Model ids of the ``<|embodiment NAME|>`` tags, parallel to :attr:`embodiments`; empty when tags are off."""
    content_hash: str
    """The action tokenizer's ``content_hash``: a model is only valid with the tokenizer it was trained with."""
    vocab_size: int
    """Rows of the resized embedding matrix and output head (padding included)."""
    init: str = "mean"
    """How the new rows were initialized (see :func:`add_action_tokens`)."""

    def __post_init__(self) -> None:
        if self.size < 1 or self.first_id < 0:
            raise ValueError(f"ActionVocab: bad first_id={self.first_id} / size={self.size}")
        expected = list(range(self.first_id + self.size, self.num_used))
        got = [self.action_start_id, self.action_end_id, *self.embodiment_tag_ids]
        if got != expected:
            raise ValueError(
                f"ActionVocab: special ids {got} must directly follow the action ids ({expected})"
            )
        if self.embodiment_tag_ids and len(self.embodiment_tag_ids) != len(self.embodiments):
            raise ValueError("ActionVocab: one embodiment tag per embodiment (or none)")
        if len(set(self.embodiments)) != len(self.embodiments):
            raise ValueError(f"ActionVocab: duplicate embodiment names in {self.embodiments}")
        if self.vocab_size < self.num_used:
            raise ValueError(f"ActionVocab: vocab_size {self.vocab_size} < {self.num_used} ids in use")

    # ----------------------------------------------------------------------------------------------- id mapping
    @property
    def num_new(self) -> int:
        """Ids added by :func:`add_action_tokens` (action ids + specials + tags), padding excluded."""
        return 2 + self.size + len(self.embodiment_tag_ids)

    @property
    def num_used(self) -> int:
        """One past the last id in use; rows ``[num_used, vocab_size)`` are padding."""
        return self.first_id + self.num_new

    @property
    def action_ids(self) -> range:
        return range(self.first_id, self.first_id + self.size)

    def embodiment_index(self, embodiment: str) -> int:
        """Index of ``embodiment`` in :attr:`embodiments` (the per-token ``embodiment_id``)."""
        try:
            return self.embodiments.index(embodiment)
        except ValueError:
            raise KeyError(
                f"embodiment {embodiment!r} is not known to this action vocab (known: {list(self.embodiments)})"
            ) from None

    def embodiment_tag_id(self, embodiment: str) -> int | None:
        """Model id of the embodiment's tag token, or None when the vocab was built without tags."""
        idx = self.embodiment_index(embodiment)
        return self.embodiment_tag_ids[idx] if self.embodiment_tag_ids else None

    def to_model_ids(self, local_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        """Action-tokenizer ids -> model ids (int64), rejecting ids outside ``[0, size)``."""
        ids = np.asarray(local_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.size):
            bad = ids[(ids < 0) | (ids >= self.size)][0]
            raise ValueError(f"action id {bad} is outside the action tokenizer's vocab [0, {self.size})")
        return ids + self.first_id

    def to_local_ids(self, model_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        """Model ids -> action-tokenizer ids (int64), rejecting anything that is not an action id."""
        ids = np.asarray(model_ids, dtype=np.int64).reshape(-1) - self.first_id
        if ids.size and (ids.min() < 0 or ids.max() >= self.size):
            bad = ids[(ids < 0) | (ids >= self.size)][0] + self.first_id
            raise ValueError(
                f"model id {bad} is not an action id (range [{self.first_id}, {self.first_id + self.size}))"
            )
        return ids

    def token_strings(self) -> list[str]:
        """The added tokens' names in id order (what the text tokenizer registers)."""
        tags = [EMBODIMENT_TAG.format(e) for e in self.embodiments] if self.embodiment_tag_ids else []
        return [*(ACTION_TOKEN.format(i) for i in range(self.size)), ACTION_START, ACTION_END, *tags]

    # ----------------------------------------------------------------------------------------------- checks
    def check_tokenizer(self, action_tokenizer: ActionTokenizer) -> None:
        """Raise :class:`ActionVocabMismatchError` unless ``action_tokenizer`` is the one this vocab was built for."""
        problems = []
        if action_tokenizer.content_hash != self.content_hash:
            problems.append(
                f"content_hash {action_tokenizer.content_hash!r} != {self.content_hash!r} stored with the model"
            )
        if action_tokenizer.vocab_size != self.size:
            problems.append(f"vocab_size {action_tokenizer.vocab_size} != {self.size}")
        if tuple(action_tokenizer.embodiments) != self.embodiments:
            problems.append(f"embodiments {list(action_tokenizer.embodiments)} != {list(self.embodiments)}")
        if problems:
            raise ActionVocabMismatchError(
                "this model was trained with a different action tokenizer: "
                + "; ".join(problems)
                + ". Load the action tokenizer saved with the checkpoint."
            )

    def check_model(self, model: nn.Module) -> None:
        """Raise :class:`ActionVocabMismatchError` unless the model's embedding and head have :attr:`vocab_size` rows."""
        for what, rows in _vocab_rows(model).items():
            if rows != self.vocab_size:
                raise ActionVocabMismatchError(
                    f"model {what} has {rows} rows but the action vocab expects {self.vocab_size}"
                )

    # ----------------------------------------------------------------------------------------------- persistence
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["embodiments"] = list(self.embodiments)
        d["embodiment_tag_ids"] = list(self.embodiment_tag_ids)
        return {"format_version": FORMAT_VERSION, **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionVocab:
        d = dict(d)
        version = d.pop("format_version", None)
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{ACTION_VOCAB_FILE}: format_version {version!r} is not supported ({FORMAT_VERSION})"
            )
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"{ACTION_VOCAB_FILE}: unknown keys {sorted(unknown)}")
        d["embodiments"] = tuple(d["embodiments"])
        d["embodiment_tag_ids"] = tuple(d["embodiment_tag_ids"])
        return cls(**d)

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``action_vocab.json`` into ``directory`` (created if needed), atomically (temp file + rename)."""
        return atomic_write_json(
            Path(directory) / ACTION_VOCAB_FILE, self.to_dict(), indent=2, sort_keys=False
        )

    @classmethod
    def from_pretrained(
        cls,
        directory: str | os.PathLike,
        action_tokenizer: ActionTokenizer | None = None,
        model: nn.Module | None = None,
    ) -> ActionVocab:
        """Read ``action_vocab.json``; with ``action_tokenizer`` / ``model`` given, check that they match it."""
        path = Path(directory) / ACTION_VOCAB_FILE
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} not found: this checkpoint has no action vocab (was it saved with ActionVocab.save_pretrained?)"
            )
        vocab = cls.from_dict(json.loads(path.read_text()))
        if action_tokenizer is not None:
            vocab.check_tokenizer(action_tokenizer)
        if model is not None:
            vocab.check_model(model)
        return vocab


# ------------------------------------------------------------------------------------------------------ helpers
def _rows(weight: torch.Tensor) -> int:
    # Under DeepSpeed ZeRO-3 a partitioned parameter is empty locally; ds_shape is its full shape.
    return int(getattr(weight, "ds_shape", weight.shape)[0])


def _vocab_rows(model: nn.Module) -> dict[str, int]:
    rows = {"input embeddings": _rows(model.get_input_embeddings().weight)}
    head = model.get_output_embeddings()
    if head is not None:
        rows["output head"] = _rows(head.weight)
    return rows


@contextlib.contextmanager
def _gathered(params: list[nn.Parameter]) -> Iterator[None]:
    """Make ZeRO-3-partitioned parameters whole (and write them back) for the duration of the block."""
    if any(hasattr(p, "ds_id") for p in params):
        import deepspeed

        with deepspeed.zero.GatheredParameters(params, modifier_rank=0):
            yield
    else:
        yield


@torch.no_grad()
def _init_rows(weight: torch.Tensor, first_new: int, init: InitMode, std: float) -> None:
    new = weight[first_new:]
    if init == "mean":
        # The mean of the existing rows: a new token's logit starts at the average logit, so the model's
        # distribution over its old vocabulary barely moves (Hewitt 2021, "Initializing new word embeddings").
        new.copy_(weight[:first_new].float().mean(0, keepdim=True).to(weight.dtype).expand_as(new))
    elif init == "normal":
        # What a freshly initialized model would have (N(0, initializer_range²)): far from the trained rows.
        new.normal_(0.0, std)
    else:
        raise ValueError(f"add_action_tokens: init must be 'mean' or 'normal', got {init!r}")


def _register_tokens(tokenizer: Any, vocab: ActionVocab) -> None:
    """Add the new tokens to an HF text tokenizer so that its ids equal the model ids."""
    from tokenizers import AddedToken

    existing = tokenizer.get_vocab()
    if ACTION_START in existing:
        raise ValueError(
            f"the text tokenizer already has {ACTION_START!r}: add_action_tokens was applied twice"
        )
    n = len(tokenizer)
    if n > vocab.first_id:
        raise ValueError(
            f"the text tokenizer has {n} tokens but the model only {vocab.first_id} embedding rows; "
            "they do not belong together"
        )
    names = [RESERVED_TOKEN.format(i) for i in range(vocab.first_id - n)] + vocab.token_strings()
    tokenizer.add_tokens([AddedToken(t, special=True, normalized=False) for t in names], special_tokens=True)
    # The contract the rest of the plugin relies on: tokenizer id == model id for every new token.
    got = tokenizer.convert_tokens_to_ids([ACTION_TOKEN.format(0), ACTION_START, ACTION_END])
    want = [vocab.first_id, vocab.action_start_id, vocab.action_end_id]
    if got != want or len(tokenizer) != vocab.num_used:
        raise RuntimeError(
            f"tokenizer registration gave ids {got} (expected {want}), length {len(tokenizer)}"
        )


# ------------------------------------------------------------------------------------------------------ entry point
def add_action_tokens(
    model: nn.Module,
    action_tokenizer: ActionTokenizer,
    tokenizer: Any | None = None,
    *,
    pad_to_multiple_of: int | None = 128,
    init: InitMode = "mean",
    embodiment_tags: bool = True,
) -> ActionVocab:
    """Give ``model`` embedding and output rows for the action vocab and its specials; return the :class:`ActionVocab`.

    Call it on the full (unwrapped) model before ``accelerator.prepare`` / ``deepspeed.initialize``; a model
    built under ``zero.Init`` (ZeRO-3) works too, its partitioned rows are gathered for the initialization.

    Args:
        model: a transformers ``PreTrainedModel`` with input embeddings (and usually an untied output head,
            as Emu3 has).
        action_tokenizer: the fitted action tokenizer (:class:`~omnisat_train.tokenizer.base.ActionTokenizer`).
        tokenizer: optional HF text tokenizer; the new tokens are registered with it (as special tokens named
            ``<|action 000123|>``, ``<|action start|>``...) so that its ids equal the model ids.
        pad_to_multiple_of: round the new row count up (tensor-core friendly); ``None`` for no padding.
        init: ``"mean"`` (default): every new row (embedding and head separately) is the mean of the existing
            rows, so the model's predictions over its old vocabulary start almost unchanged. ``"normal"``: rows drawn
            from ``N(0, config.initializer_range²)``, like a freshly initialized model.
        embodiment_tags: also add one ``<|embodiment NAME|>`` token per embodiment (used by the sample builder
            after the instruction: the same OmniSAT ids decode differently per embodiment).
    """
    embeddings = model.get_input_embeddings()
    if embeddings is None:
        raise TypeError(f"{type(model).__name__} has no input embeddings to extend")
    first_id = _rows(embeddings.weight)
    embodiments = tuple(action_tokenizer.embodiments)
    if not embodiments:
        raise ValueError("the action tokenizer knows no embodiment")
    n_tags = len(embodiments) if embodiment_tags else 0
    size = int(action_tokenizer.vocab_size)
    num_used = first_id + size + 2 + n_tags
    multiple = pad_to_multiple_of or 1
    vocab_size = -(-num_used // multiple) * multiple
    start = first_id + size
    vocab = ActionVocab(
        first_id=first_id,
        size=size,
        action_start_id=start,
        action_end_id=start + 1,
        embodiments=embodiments,
        embodiment_tag_ids=tuple(range(start + 2, start + 2 + n_tags)),
        content_hash=action_tokenizer.content_hash,
        vocab_size=vocab_size,
        init=init,
    )
    if tokenizer is not None:
        _register_tokens(tokenizer, vocab)

    # mean_resizing=False: we initialize the rows ourselves (HF's version samples from N(mean, 1e-5·cov), which
    # needs the d×d covariance of 184k rows; the plain mean is the deterministic limit of it).
    model.resize_token_embeddings(vocab_size, pad_to_multiple_of=None, mean_resizing=False)
    text_config = model.config.get_text_config() if hasattr(model.config, "get_text_config") else model.config
    std = float(getattr(text_config, "initializer_range", 0.02))

    embeddings = model.get_input_embeddings()
    head = model.get_output_embeddings()
    weights = [embeddings.weight]
    if head is not None and head.weight is not embeddings.weight:
        weights.append(head.weight)
    with _gathered(weights):
        for w in weights:
            _init_rows(w, first_id, init, std)

    rows = _vocab_rows(model)
    if any(r != vocab_size for r in rows.values()) or text_config.vocab_size != vocab_size:
        raise RuntimeError(
            f"resize failed: rows {rows}, config.vocab_size {text_config.vocab_size}, expected {vocab_size}"
        )
    return vocab
