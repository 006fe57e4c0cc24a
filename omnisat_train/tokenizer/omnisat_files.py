"""The saved form of an OmniSAT tokenizer: its directory, its content hash and its json-able summary.

A saved tokenizer is a directory of json + safetensors (no pickle), written atomically:

- ``tokenizer_config.json``: format version, class, the full :class:`OmniSATConfig`, the layouts, the content hash;
- ``norm_stats.json``: the normalization of every embodiment;
- ``codebooks.safetensors``: every tensor (RVQ codebooks, encoder / decoder weights);
- ``bpe.json``: the BPE model over base symbols, or with ``coder="place"`` ``place_coder.safetensors``: each
  embodiment's place dictionary (:mod:`~omnisat_train.tokenizer.place_coder`);
- ``fit_report.json``: the fit report (optional; not part of the id mapping nor of the hash).

The methods live on :class:`~omnisat_train.tokenizer.omnisat.OmniSATTokenizer` through :class:`OmniSATFilesMixin`;
this module does not import ``omnisat.py`` (which imports it): ``from_pretrained`` builds the class it is called on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import save_file

from ..atomic import atomic_directory
from .artifacts import malformed, read_json, read_optional_json, read_safetensors, read_text
from .bpe import CodeBPE
from .config import LEGACY_FIELDS, OmniSATConfig
from .layout import ActionLayout
from .normalize import NormStats
from .place_coder import PlaceDictionary

FORMAT_VERSION = 1
#: The files a saved tokenizer must have (``fit_report.json`` is optional).
REQUIRED_FILES = ("tokenizer_config.json", "norm_stats.json", "codebooks.safetensors")
#: The coder's file, by ``OmniSATConfig.coder``.
CODER_FILES = {"bpe": "bpe.json", "place": "place_coder.safetensors"}

T = TypeVar("T", bound="OmniSATFilesMixin")


class OmniSATFilesMixin:
    """``content_hash``, ``save_pretrained``, ``from_pretrained`` and ``inspect`` of an OmniSAT tokenizer (it has
    ``config``, ``layouts``, ``stats``, ``modules``, ``bpe`` and ``fit_report``)."""

    def _tensors(self) -> dict[str, torch.Tensor]:
        sd = self.modules.state_dict()
        return {k: v.detach().cpu().contiguous() for k, v in sorted(sd.items())}

    def _place_tensors(self) -> dict[str, torch.Tensor]:
        if self.place is None:
            return {}
        return {k: torch.from_numpy(v) for n in sorted(self.place) for k, v in sorted(self.place[n].tensors(n).items())}

    def _config_dict(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "tokenizer_class": "OmniSATTokenizer",
            "config": self.config.to_dict(),
            "layouts": {n: self.layouts[n].to_dict() for n in self.embodiments},
        }

    @property
    def content_hash(self) -> str:
        """sha256 over config, layouts, norm stats, every tensor and the BPE model (not the fit report)."""
        if self._hash is None:
            self._require_bpe()
            h = hashlib.sha256()
            h.update(json.dumps(self._config_dict(), sort_keys=True).encode())
            h.update(
                json.dumps({n: self.stats[n].to_dict() for n in self.embodiments}, sort_keys=True).encode()
            )
            for k, v in self._tensors().items():
                h.update(k.encode())
                h.update(v.numpy().tobytes())
            if self.place is None:
                h.update(self.bpe.to_str().encode())
            for k, v in self._place_tensors().items():
                h.update(k.encode())
                h.update(v.numpy().tobytes())
            self._hash = h.hexdigest()
        return self._hash

    def inspect(self) -> dict[str, Any]:
        """A json-able summary: config, embodiments, norm stats, stream lengths, vocab, the fit report."""
        return {
            "format_version": FORMAT_VERSION,
            "content_hash": self.content_hash if (self.bpe or self.place) else None,
            "vocab_size": self.vocab_size if (self.bpe or self.place) else None,
            "alphabet_size": self.alphabet_size,
            "groups": self.group_names,
            "embodiments": {
                n: {
                    "layout": self.layouts[n].to_dict(),
                    "codes_per_chunk": self.codes_per_chunk(n),
                    "norm_stats": self.stats[n].to_dict(),
                }
                for n in self.embodiments
            },
            "config": self.config.to_dict(),
            "fit_report": self.fit_report,
        }

    def save_pretrained(self, path: str | os.PathLike) -> None:
        """Write the tokenizer directory atomically (temp dir + rename): json + safetensors, no pickle."""
        self._require_bpe()
        path = Path(path)
        with atomic_directory(path) as tmp:
            cfg = {**self._config_dict(), "content_hash": self.content_hash}
            (tmp / "tokenizer_config.json").write_text(json.dumps(cfg, indent=1))
            (tmp / "norm_stats.json").write_text(
                json.dumps({n: self.stats[n].to_dict() for n in self.embodiments}, indent=1)
            )
            save_file(self._tensors(), str(tmp / "codebooks.safetensors"))
            if self.place is None:
                (tmp / "bpe.json").write_text(self.bpe.to_str())
            else:
                save_file(self._place_tensors(), str(tmp / CODER_FILES["place"]))
            (tmp / "fit_report.json").write_text(json.dumps(self.fit_report, indent=1))
            from omnisat_train.tokenizer.model_card import write_tokenizer_card

            write_tokenizer_card(self, tmp)  # README.md: the model card (descriptive, not hashed)

    @classmethod
    def from_pretrained(cls: type[T], path: str | os.PathLike, device: str = "cpu") -> T:
        """Load a directory written by :meth:`save_pretrained`. A missing file is a ``FileNotFoundError``, a corrupt
        or malformed one a :class:`~omnisat_train.tokenizer.artifacts.TokenizerFileError` naming it; a corrupt
        ``fit_report.json`` (optional, not part of the id mapping) warns and loads without it."""
        path = Path(path)
        missing = [f for f in REQUIRED_FILES if not (path / f).is_file()]
        if missing:
            raise FileNotFoundError(f"{path}: not an OmniSAT tokenizer directory (missing {missing})")
        cfg_file, stats_file = path / "tokenizer_config.json", path / "norm_stats.json"
        codebooks_file = path / "codebooks.safetensors"
        cfg = read_json(cfg_file)
        if cfg.get("tokenizer_class") != "OmniSATTokenizer" or cfg.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{cfg_file}: unsupported tokenizer class/version {cfg.get('tokenizer_class')}/{cfg.get('format_version')}"
            )
        with malformed(cfg_file, "tokenizer config"):
            # Every field is stored: one missing means another version wrote the file, and today's default for it
            # could change the ids (and the content hash would not match). Say so instead of a hash mismatch.
            known = set(cfg["config"]) | set(LEGACY_FIELDS)  # a later field absent: its earlier behaviour
            missing_fields = sorted({f.name for f in dataclasses.fields(OmniSATConfig)} - known)
        if missing_fields:
            raise ValueError(
                f"{path}: tokenizer_config.json lacks config fields {missing_fields} (written by another version "
                "of omnisat-train); refit the tokenizer (the content hash covers every field: adding them by hand "
                "gives a hash mismatch)"
            )
        with malformed(cfg_file, "tokenizer config"):
            config = OmniSATConfig.from_dict(cfg["config"])
            layouts = {n: ActionLayout.from_dict(d) for n, d in cfg["layouts"].items()}
        with malformed(stats_file, "norm stats"):
            stats = {n: NormStats.from_dict(d) for n, d in read_json(stats_file).items()}
        report = read_optional_json(path / "fit_report.json") or {}
        with malformed(stats_file, "norm stats, or they disagree with tokenizer_config.json"):
            tok = cls(config, layouts, stats, fit_report=report)
        tensors = read_safetensors(codebooks_file, "pt")
        with malformed(codebooks_file, "codebooks"):
            tok.modules.load_state_dict(tensors, strict=True)
        coder_file = path / CODER_FILES[config.coder]
        if not coder_file.is_file():
            raise FileNotFoundError(f"{path}: not an OmniSAT tokenizer directory (missing {[coder_file.name]})")
        if config.coder == "place":
            arrays = {k: v.numpy() for k, v in read_safetensors(coder_file, "pt").items()}
            with malformed(coder_file, "place coder"):
                tok.place = {n: PlaceDictionary.from_tensors(arrays, n, tok._streams[n].next_place(tok.alphabet_size),
                                                             int(config.bpe_vocab_size)) for n in tok.embodiments}  # fmt: skip
        else:
            bpe_text = read_text(coder_file)
            # A truncated or overwritten file is named as JSON first, then as a BPE model.
            read_json(coder_file, text=bpe_text)
            with malformed(coder_file, "BPE model"):
                tok.bpe = CodeBPE.from_str(bpe_text, tok.alphabet_size)
        if tok.content_hash != cfg.get("content_hash"):
            raise ValueError(f"{path}: content hash mismatch (files changed or corrupted since save)")
        return tok.to(device)
