"""Several single-embodiment baselines behind one multi-embodiment ``ActionTokenizer`` (what a mixture needs).

Each baseline (FAST, BEAST, binning) is fit for one embodiment; a training mixture of robot and human data needs one
tokenizer that knows both, like OmniSAT. :class:`PerEmbodimentTokenizer` routes ``encode`` / ``decode`` by
embodiment to its members and lays their ids out in one id space:

- ``shared_ids=True`` (binning, BEAST): every member's ids mean "bin k of a normalized value", so all members
  use ``[0, max vocab)`` — RT-2 / OpenVLA share 256 bins across every DoF the same way.
- ``shared_ids=False`` (FAST): each member's BPE merges mean different things, so member ``i`` gets its own range
  ``[offset_i, offset_i + vocab_i)``. A decoded id outside the embodiment's range is left out of range for the
  member's relaxed decode, which repairs it and flags the packet invalid.

``encode`` clips out-of-range values by default (a baseline fit on the training episodes meets held-back episodes
beyond its fitted range); :attr:`clipped_chunks` counts the chunks that needed it, per embodiment.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from omnisat_train.atomic import atomic_directory
from omnisat_train.tokenizer.artifacts import TokenizerFileError, malformed, read_json, require_keys
from omnisat_train.tokenizer.base import ChunkInput, DecodeResult, TokenizerInputError, as_id_batch, id_lists
from omnisat_train.tokenizer.baselines.beast import BEASTTokenizer
from omnisat_train.tokenizer.baselines.binning import BinningTokenizer
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer
from omnisat_train.tokenizer.baselines.fast import FASTTokenizer
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.normalize import NormStats

CONFIG_FILE = "tokenizer_config.json"
KIND = "per_embodiment"
#: The baselines a member can be, by their ``kind``.
MEMBER_CLASSES: dict[str, type[BaselineTokenizer]] = {
    c.kind: c for c in (FASTTokenizer, BEASTTokenizer, BinningTokenizer)
}


class PerEmbodimentTokenizer:
    """One baseline per embodiment, one id space (see the module docstring)."""

    kind = KIND

    def __init__(self, members: Mapping[str, BaselineTokenizer], *, shared_ids: bool) -> None:
        if not members:
            raise ValueError("PerEmbodimentTokenizer needs at least one member")
        for name, tok in members.items():
            if tok.embodiment != name:
                raise ValueError(f"member {name!r} was fit for embodiment {tok.embodiment!r}")
        kinds = {tok.kind for tok in members.values()}
        if len(kinds) > 1:
            raise ValueError(f"members mix tokenizer kinds {sorted(kinds)}")
        self.members = dict(members)
        self.shared_ids = shared_ids
        self.offsets: dict[str, int] = {}
        total = 0
        for name, tok in self.members.items():
            self.offsets[name] = 0 if shared_ids else total
            total = max(total, tok.vocab_size) if shared_ids else total + tok.vocab_size
        self._vocab_size = total
        self.clipped_chunks: dict[str, int] = dict.fromkeys(self.members, 0)
        self.encoded_chunks: dict[str, int] = dict.fromkeys(self.members, 0)

    # --- protocol -------------------------------------------------------------------------------------------------
    @property
    def member_kind(self) -> str:
        return next(iter(self.members.values())).kind

    @property
    def vocab_size(self) -> int:
        return self._vocab_size

    @property
    def embodiments(self) -> list[str]:
        return list(self.members)

    def _member(self, embodiment: str | None) -> tuple[str, BaselineTokenizer]:
        if embodiment is None:
            if len(self.members) > 1:
                raise TokenizerInputError(f"embodiment is required: this tokenizer knows {self.embodiments}")
            embodiment = self.embodiments[0]
        if embodiment not in self.members:
            raise TokenizerInputError(
                f"unknown embodiment {embodiment!r}; this tokenizer knows {self.embodiments}"
            )
        return embodiment, self.members[embodiment]

    def layout(self, embodiment: str) -> ActionLayout:
        return self._member(embodiment)[1].layout

    @property
    def stats(self) -> dict[str, NormStats]:
        """Per-embodiment normalization stats (what pretokenization checks the dataset against)."""
        return {name: tok.stats for name, tok in self.members.items()}

    def encode(
        self, chunks: ChunkInput, embodiment: str | None = None, *, clip: bool = True
    ) -> list[list[int]]:
        """Chunks of one embodiment in original units -> ids in this tokenizer's id space. Values beyond the member's
        fitted range are clipped (``clip=True``, counted in :attr:`clipped_chunks`) or raise."""
        name, tok = self._member(embodiment)
        rep = tok.encode_report(chunks)
        if not clip and rep.clipped.any():
            tok.encode(chunks, clip=False)  # raises, naming the chunk
        self.clipped_chunks[name] += int(rep.clipped.sum())
        self.encoded_chunks[name] += len(rep.ids)
        off = self.offsets[name]
        return [[i + off for i in ids] for ids in rep.ids]

    def decode(
        self, ids: Sequence[Sequence[int]], horizon: int, embodiment: str | None = None, strict: bool = True
    ) -> np.ndarray | DecodeResult:
        """Ids of one embodiment -> ``[B, horizon, D]`` actions (the member's decode; ids shifted to its range)."""
        name, tok = self._member(embodiment)
        flat, lengths = as_id_batch(ids)  # integers only: int() would truncate 3.7 and parse "3"
        return tok.decode(id_lists(flat - self.offsets[name], lengths), horizon, strict=strict)

    def packet_grammar(self, embodiment: str | None = None, horizon: int | None = None) -> PacketGrammar:
        """The member's packet grammar, in this tokenizer's id space (other members' ids never allowed)."""
        name, tok = self._member(embodiment)
        return tok.packet_grammar(name, horizon).shifted(self.offsets[name], self.vocab_size)

    # --- artifacts ------------------------------------------------------------------------------------------------
    def _config_json(self) -> dict:
        return {
            "kind": KIND,
            "member_kind": self.member_kind,
            "shared_ids": self.shared_ids,
            "embodiments": self.embodiments,
            "offsets": self.offsets,
            "member_hashes": {name: tok.content_hash for name, tok in self.members.items()},
        }

    @property
    def content_hash(self) -> str:
        """sha256 (16 hex) of the members' hashes and the id layout."""
        return hashlib.sha256(json.dumps(self._config_json(), sort_keys=True).encode()).hexdigest()[:16]

    def save_pretrained(self, path: str | os.PathLike) -> None:
        """``tokenizer_config.json`` + one member directory per embodiment, written atomically."""
        with atomic_directory(path) as tmp:
            for name, tok in self.members.items():
                tok.save_pretrained(tmp / name)
            (tmp / CONFIG_FILE).write_text(
                json.dumps({**self._config_json(), "content_hash": self.content_hash})
            )
            from omnisat_train.tokenizer.model_card import write_tokenizer_card

            write_tokenizer_card(self, tmp)  # README.md: the model card (descriptive, not hashed)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> PerEmbodimentTokenizer:
        path = Path(path)
        cfg_path = path / CONFIG_FILE
        if not cfg_path.is_file():
            raise FileNotFoundError(f"{path}: no {CONFIG_FILE} (not a saved {KIND} tokenizer)")
        cfg = read_json(cfg_path)
        if cfg.get("kind") != KIND:
            raise ValueError(f"{cfg_path}: a {cfg.get('kind')!r} tokenizer, not {KIND!r}")
        require_keys(cfg_path, cfg, ("member_kind", "embodiments", "shared_ids"))
        if cfg["member_kind"] not in MEMBER_CLASSES:
            raise TokenizerFileError(f"{cfg_path}: unknown member kind {cfg['member_kind']!r}")
        member_cls = MEMBER_CLASSES[cfg["member_kind"]]
        with malformed(cfg_path, f"{KIND} tokenizer config"):
            names = [str(n) for n in cfg["embodiments"]]
        members = {n: member_cls.from_pretrained(path / n) for n in names}  # their errors name their files
        with malformed(cfg_path, f"{KIND} tokenizer config"):
            tok = cls(members, shared_ids=bool(cfg["shared_ids"]))
        if tok.content_hash != cfg.get("content_hash"):
            raise ValueError(f"{path}: content hash mismatch (files modified or corrupt)")
        return tok

    def __repr__(self) -> str:
        return (
            f"PerEmbodimentTokenizer({self.member_kind}, embodiments={self.embodiments}, shared_ids={self.shared_ids}, "
            f"vocab_size={self.vocab_size})"
        )
