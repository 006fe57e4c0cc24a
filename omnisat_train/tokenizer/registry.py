"""One place to load a saved action tokenizer and to fit one by kind.

>>> tok = fit_action_tokenizer("fast", [EmbodimentData("panda", episodes, ActionLayout.single_arm(7))])
>>> tok.save_pretrained("fast-panda"); load_action_tokenizer("fast-panda").content_hash == tok.content_hash

Kinds:

- ``omnisat``: one :class:`OmniSATTokenizer` fit on every dataset jointly (shared group codebooks, one token space,
  a normalization per embodiment). Its saved config carries no ``kind`` (it predates kinds): that means omnisat.
- ``fast``, ``beast``, ``binning``: a baseline is fit for one embodiment, so a list of datasets gives one member per
  embodiment behind a :class:`PerEmbodimentTokenizer` (one id space, what a mixture needs). BEAST and binning ids
  mean "bin k of a normalized value" and are shared by every member; FAST's BPE merges differ per member, so each
  gets its own id range.
- ``per_embodiment``: what a baseline fit returns; loadable, not fittable (fit its member kind).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from omnisat_train.tokenizer.artifacts import TokenizerFileError, read_json
from omnisat_train.tokenizer.baselines.beast import BEASTConfig, BEASTTokenizer
from omnisat_train.tokenizer.baselines.binning import BinningConfig, BinningTokenizer
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer
from omnisat_train.tokenizer.baselines.fast import FASTConfig, FASTTokenizer
from omnisat_train.tokenizer.baselines.multi import PerEmbodimentTokenizer
from omnisat_train.tokenizer.config import OmniSATConfig
from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer

CONFIG_FILE = "tokenizer_config.json"

AnyActionTokenizer = OmniSATTokenizer | BaselineTokenizer | PerEmbodimentTokenizer
"""What :func:`load_action_tokenizer` returns (every kind implements the ``ActionTokenizer`` protocol)."""

_BASELINES: dict[str, tuple[type[BaselineTokenizer], bool]] = {
    "fast": (FASTTokenizer, False),
    "beast": (BEASTTokenizer, True),
    "binning": (BinningTokenizer, True),
}
"""Baseline kind -> (its class, whether its members share one id range)."""

_LOADERS: dict[str, Callable[[Path], AnyActionTokenizer]] = {
    "omnisat": OmniSATTokenizer.from_pretrained,
    **{kind: cls.from_pretrained for kind, (cls, _) in _BASELINES.items()},
    PerEmbodimentTokenizer.kind: PerEmbodimentTokenizer.from_pretrained,
}

FIT_KINDS: tuple[str, ...] = ("omnisat", *_BASELINES)
"""The kinds :func:`fit_action_tokenizer` fits."""
LOAD_KINDS: tuple[str, ...] = tuple(_LOADERS)
"""The kinds :func:`load_action_tokenizer` reads."""

CONFIG_CLASSES: dict[str, type] = {
    "omnisat": OmniSATConfig,
    "fast": FASTConfig,
    "beast": BEASTConfig,
    "binning": BinningConfig,
}
"""The ``config`` each fit kind takes (``None``: that class's defaults)."""

_OPTIONS = {
    "omnisat": {"progress"},
    **{kind: {"progress", "chunk_len", "stride"} for kind in _BASELINES},
}
"""The ``**options`` each fit kind takes."""


# --------------------------------------------------------------------------------------------- loading


def saved_kind(path: str | os.PathLike) -> str:
    """The kind of the tokenizer saved in directory ``path``, from its ``tokenizer_config.json``."""
    path = Path(path)
    config = path / CONFIG_FILE
    if not config.is_file():
        raise FileNotFoundError(f"{path}: no {CONFIG_FILE} (not a saved action tokenizer)")
    kind = read_json(config).get("kind")  # a corrupt file is a TokenizerFileError naming it
    if kind is None:
        return "omnisat"  # OmniSAT's config predates kinds (its loader checks its tokenizer_class)
    if not isinstance(kind, str) or kind not in _LOADERS:
        raise TokenizerFileError(
            f"{config}: unknown action tokenizer kind {kind!r} (known: {', '.join(LOAD_KINDS)})"
        )
    return kind


def load_action_tokenizer(path: str | os.PathLike) -> AnyActionTokenizer:
    """A saved action tokenizer of any kind (omnisat, fast, beast, binning, per_embodiment), by its ``kind``.

    A missing file is a ``FileNotFoundError``, a corrupt or malformed one (or an unknown kind) a
    :class:`~omnisat_train.tokenizer.artifacts.TokenizerFileError` naming the file; the tokenizer's own loader
    checks its content hash.
    """
    path = Path(path)
    return _LOADERS[saved_kind(path)](path)


# --------------------------------------------------------------------------------------------- fitting


def fit_action_tokenizer(
    kind: str,
    datasets: Sequence[EmbodimentData],
    config: Any = None,
    **options: Any,
) -> OmniSATTokenizer | PerEmbodimentTokenizer:
    """Fit a tokenizer of ``kind`` on ``datasets`` (one :class:`EmbodimentData` per embodiment, original units).

    ``config``: the kind's config (:data:`CONFIG_CLASSES`; ``None`` for its defaults), the same for every member
    of a baseline. ``options``:

    - every kind: ``progress`` (OmniSAT's tqdm bar; default True; a baseline fit is one pass and shows none);
    - baselines: ``chunk_len`` (default 30) and ``stride`` (default ``chunk_len // 3``), the windows the episodes
      are cut into, an int or a mapping embodiment -> int; ``chunk_len=None`` fits on the episodes as chunks.
      OmniSAT samples its own windows: its lengths are ``config.chunk_len`` / ``config.extra_chunk_lens``.
    """
    if kind not in FIT_KINDS:
        msg = f"unknown action tokenizer kind {kind!r} to fit (known: {', '.join(FIT_KINDS)})"
        if kind == PerEmbodimentTokenizer.kind:
            msg += f"; a {kind} tokenizer is what fitting a baseline kind returns"
        raise ValueError(msg)
    where = f"fit_action_tokenizer({kind!r})"
    unknown = sorted(set(options) - _OPTIONS[kind])
    if unknown:
        msg = f"{where}: unknown options {unknown}; {kind} takes {sorted(_OPTIONS[kind])}"
        if kind == "omnisat":
            msg += " (its window lengths are config.chunk_len / config.extra_chunk_lens)"
        raise TypeError(msg)
    config_cls = CONFIG_CLASSES[kind]
    config = config_cls() if config is None else config
    if not isinstance(config, config_cls):
        raise TypeError(f"{where}: config must be a {config_cls.__name__}, got {type(config).__name__}")
    datasets = list(datasets)
    if not datasets or not all(isinstance(d, EmbodimentData) for d in datasets):
        raise ValueError(f"{where}: datasets must be a non-empty list of EmbodimentData")
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: embodiment names must be unique, got {names}")

    if kind == "omnisat":
        return OmniSATTokenizer.fit(datasets, config=config, progress=options.get("progress", True))
    cls, shared_ids = _BASELINES[kind]
    chunk_len, stride = options.get("chunk_len", 30), options.get("stride")
    members = {
        d.name: cls.fit(
            list(d.episodes),
            d.layout,
            config,
            embodiment=d.name,
            chunk_len=_for(chunk_len, d.name, "chunk_len"),
            stride=_for(stride, d.name, "stride"),
        )
        for d in datasets
    }
    return PerEmbodimentTokenizer(members, shared_ids=shared_ids)


def _for(value: int | Mapping[str, int] | None, embodiment: str, option: str) -> int | None:
    """An option given once or per embodiment, for ``embodiment``."""
    if not isinstance(value, Mapping):
        return value
    if embodiment not in value:
        raise ValueError(f"fit_action_tokenizer: {option} has no entry for embodiment {embodiment!r}")
    return value[embodiment]
