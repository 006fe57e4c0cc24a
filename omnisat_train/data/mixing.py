"""Weighted embodiment mixing over pretokenized shards: the mixture table and each consumer's draw stream.

A mixture (``data_mixing/<name>.yaml``) lists sources ``(embodiment, shard pattern, weight)``. Every draw picks a
source with probability ``weight / sum(weights)`` (per sample, not per token), then the source's next sample.

**Who draws what.** Each training process (rank) runs ``W`` dataloader workers; every (rank, worker) pair is one
*consumer* ``c`` of ``C = world_size * W``. For a source with ``N`` samples, the stream of epochs is fixed by the
seed: epoch ``e`` is a permutation of ``0..N-1``. Consumer ``c`` takes the positions ``c, c + C, c + 2C, ...`` of
that concatenated stream. So within an epoch no sample reaches two consumers, all consumers together cover every
sample once per epoch, and nothing depends on timing. Source choices come from a counter-based generator keyed by
(seed, consumer, block of draws), so they are a pure function of the draw number too.

**State.** A consumer's whole position is two counters per source (draws made, samples taken):
:meth:`MixtureStream.state_dict`. How batches, rounds of packing and DataLoader workers build on it to resume
exactly is in :mod:`omnisat_train.data.loader`.

**Why not webdataset's RandomMix or ``datasets.interleave_datasets``.** Both were measured on the same shards
(``benchmarks/mixing_backends.py``, numbers in ``data_mixing/README.md``): RandomMix has no state to save (a resumed
run sees different samples) and splits work by whole shards; ``interleave_datasets`` resumes inside one process but
not across DataLoader workers without torchdata's StatefulDataLoader, and decodes ``.npy`` through Arrow. Both are
slower per sample than an index over the tar members. The shards stay plain webdataset tars either way.
"""

from __future__ import annotations

import glob
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.data.shard_format import ShardFormatError
from omnisat_train.data.shards import ShardSet

#: Mixture tables that ship with the package (``data_mixing/`` at the repo root links to them).
MIXTURE_DIR = Path(__file__).resolve().parent / "mixtures"
STATE_VERSION = 1
#: Source choices are generated this many at a time per consumer (one generator per block).
CHOICE_BLOCK = 4096


# --------------------------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class MixtureSource:
    """One row of a mixture table."""

    embodiment: str
    """Embodiment of the shard set(s); checked against their ``meta.json``."""
    shards: str
    """Glob pattern of tar shards, relative to the loader's ``data_root`` (e.g. ``robot/shard-*.tar``)."""
    weight: float
    """Relative sampling weight (per sample); the mixture normalizes them."""

    def __post_init__(self) -> None:
        if not (isinstance(self.weight, int | float) and math.isfinite(self.weight) and self.weight > 0):
            raise ValueError(
                f"mixture source {self.embodiment!r}: weight must be a positive number, got {self.weight!r}"
            )


@dataclass(frozen=True)
class Mixture:
    """A named mixture table."""

    name: str
    sources: tuple[MixtureSource, ...]
    description: str = ""

    def __post_init__(self) -> None:
        if not self.sources:
            raise ValueError(f"mixture {self.name!r} has no sources")

    @property
    def probabilities(self) -> np.ndarray:
        w = np.array([s.weight for s in self.sources], dtype=np.float64)
        return w / w.sum()

    def target_ratios(self) -> dict[str, float]:
        """Target share of samples per embodiment (sources of one embodiment summed)."""
        out: dict[str, float] = {}
        for s, p in zip(self.sources, self.probabilities):
            out[s.embodiment] = out.get(s.embodiment, 0.0) + float(p)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], name: str | None = None) -> Mixture:
        unknown = set(d) - {"name", "description", "sources"}
        if unknown:
            raise ValueError(f"mixture {name or d.get('name')!r}: unknown keys {sorted(unknown)}")
        rows = d.get("sources")
        if not isinstance(rows, list):
            raise ValueError(f"mixture {name or d.get('name')!r}: 'sources' must be a list of rows")
        sources = []
        for i, row in enumerate(rows):
            extra = set(row) - {"embodiment", "shards", "weight"}
            missing = {"embodiment", "shards", "weight"} - set(row)
            if extra or missing:
                raise ValueError(
                    f"mixture {name!r} row {i}: unknown keys {sorted(extra)}, missing {sorted(missing)}"
                )
            sources.append(MixtureSource(str(row["embodiment"]), str(row["shards"]), row["weight"]))
        return cls(
            name=str(d.get("name", name)), sources=tuple(sources), description=str(d.get("description", ""))
        )


def load_mixture(name_or_path: str | Path) -> Mixture:
    """A mixture by path to a YAML file, or by the name of a table that ships with the package
    (``omnisat_train/data/mixtures/<name>.yaml``, linked from ``data_mixing/``)."""
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml"):
        p = MIXTURE_DIR / f"{name_or_path}.yaml"
    if not p.is_file():
        known = sorted(q.stem for q in MIXTURE_DIR.glob("*.yaml")) if MIXTURE_DIR.is_dir() else []
        raise FileNotFoundError(
            f"mixture {name_or_path!r} not found ({p}); bundled mixtures: {known}, or pass the path of a .yaml table"
        )
    doc = yaml.safe_load(p.read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{p}: a mixture file must be a mapping with 'sources'")
    return Mixture.from_dict(doc, name=p.stem)


# --------------------------------------------------------------------------------------------- one source


def source_shards(source: MixtureSource, data_root: str | Path) -> tuple[list[Path], dict[Path, ShardSet]]:
    """The tar shards a source's pattern matches (sorted) and the opened shard sets (folders) holding them."""
    pattern = str(Path(data_root) / source.shards)
    paths = sorted(Path(p) for p in glob.glob(pattern))
    if not paths:
        raise FileNotFoundError(f"mixture source {source.embodiment!r}: no shard matches {pattern}")
    sets = {
        d: ShardSet.open(d, expect_embodiment=source.embodiment) for d in sorted({p.parent for p in paths})
    }
    return paths, sets


def vq_codebook_size(mixture: Mixture, data_root: str | Path) -> int | None:
    """The VQ codebook size recorded (at pretokenization) with the mixture's shard sets that hold images; None
    when none does. Sets made with VQ models of different sizes cannot be mixed."""
    sizes: dict[int, Path] = {}
    for src in mixture.sources:
        for root, shard_set in source_shards(src, data_root)[1].items():
            if shard_set.vq_codebook_size is not None:
                sizes.setdefault(shard_set.vq_codebook_size, root)
    if len(sizes) > 1:
        raise ShardFormatError(
            f"mixture {mixture.name!r}: shard sets made with VQ codebooks of different sizes "
            + ", ".join(f"{n} ({root})" for n, root in sorted(sizes.items()))
        )
    return next(iter(sizes), None)


class SourceIndex:
    """The samples of one mixture source as one flat index ``0..N-1`` over its shards (in path order).

    Its readers verify every member's checksum and range-check the ids against the sizes in ``meta.json``.
    """

    def __init__(self, source: MixtureSource, data_root: str | Path) -> None:
        paths, sets = source_shards(source, data_root)
        pattern = str(Path(data_root) / source.shards)
        listed = {d: {e.path.name: e.num_samples for e in ss.shards} for d, ss in sets.items()}
        counts = []
        for p in paths:
            if p.name not in listed[p.parent]:
                raise ShardFormatError(
                    f"{p}: not listed in {p.parent / 'meta.json'} (stray or unfinished shard)"
                )
            counts.append(listed[p.parent][p.name])
        hashes = {s.content_hash for s in sets.values()}
        if len(hashes) != 1:
            raise ShardFormatError(
                f"mixture source {source.embodiment!r}: shard sets from different action tokenizers {sorted(hashes)}"
            )
        self.source = source
        self.content_hash = hashes.pop()
        self.readers = [sets[p.parent].reader(p) for p in paths]
        self.counts = np.array(counts, dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self.size = int(self.offsets[-1])
        if self.size == 0:
            raise ShardFormatError(f"mixture source {source.embodiment!r}: {pattern} holds no samples")

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> TokenizedEpisode:
        s = int(np.searchsorted(self.offsets, i, side="right") - 1)
        reader = self.readers[s]
        if len(reader) != self.counts[s]:
            raise ShardFormatError(f"{reader.path}: {len(reader)} samples, meta.json says {self.counts[s]}")
        return reader[i - int(self.offsets[s])]


# --------------------------------------------------------------------------------------------- the stream


def require_state_fit(
    state: dict[str, Any], mine: dict[str, Any], keys: Sequence[str], what: str, hint: str = ""
) -> None:
    """Refuse a saved state whose ``keys`` differ from this object's own state: resuming it would not be exact."""
    for key in keys:
        if state.get(key) != mine[key]:
            raise ValueError(f"{what}: {key} was {state.get(key)!r}, is {mine[key]!r}{hint}")


class Drawn(NamedTuple):
    """One draw of a stream: the episode and where it came from."""

    episode: TokenizedEpisode
    source: int
    """Index of the mixture row."""
    index: int
    """Sample index within the source."""
    epoch: int
    """Pass over the source this draw belongs to."""


class MixtureStream:
    """The infinite, deterministic draw sequence of one consumer (see the module docstring)."""

    def __init__(
        self,
        mixture: Mixture,
        data_root: str | Path,
        *,
        consumer: int = 0,
        num_consumers: int = 1,
        seed: int = 0,
        expect_content_hash: str | None = None,
        sources: Sequence[SourceIndex] | None = None,
    ) -> None:
        if not 0 <= consumer < num_consumers:
            raise ValueError(f"consumer {consumer} is not in [0, {num_consumers})")
        self.mixture = mixture
        self.consumer, self.num_consumers, self.seed = consumer, num_consumers, int(seed)
        self.sources = (
            list(sources) if sources is not None else [SourceIndex(s, data_root) for s in mixture.sources]
        )
        hashes = {s.content_hash for s in self.sources}
        if len(hashes) != 1:
            raise ShardFormatError(
                f"mixture {mixture.name!r}: sources from different action tokenizers {sorted(hashes)}"
            )
        self.content_hash = hashes.pop()
        if expect_content_hash is not None and self.content_hash != expect_content_hash:
            raise ShardFormatError(
                f"mixture {mixture.name!r}: shards hold action ids of tokenizer {self.content_hash}, "
                f"the model uses {expect_content_hash}; re-run pretokenization"
            )
        self.probabilities = mixture.probabilities
        self.draws = 0
        self.taken = [0] * len(self.sources)
        self._block: tuple[int, np.ndarray] | None = None
        self._perms: dict[tuple[int, int], np.ndarray] = {}

    # -- determinism: everything is a function of (seed, consumer, counters) ---------------------------------
    def _choice(self, n: int) -> int:
        b = n // CHOICE_BLOCK
        if self._block is None or self._block[0] != b:
            rng = np.random.default_rng([self.seed, 0x6D6978, self.consumer, self.num_consumers, b])
            self._block = (b, rng.choice(len(self.sources), size=CHOICE_BLOCK, p=self.probabilities))
        return int(self._block[1][n % CHOICE_BLOCK])

    def _perm(self, source: int, epoch: int) -> np.ndarray:
        key = (source, epoch)
        if key not in self._perms:
            # Same for every consumer (no consumer in the key): that is what makes their positions disjoint.
            rng = np.random.default_rng([self.seed, 0x65706F, source, epoch])
            self._perms = {k: v for k, v in self._perms.items() if k[0] != source or k[1] >= epoch - 1}
            self._perms[key] = rng.permutation(len(self.sources[source]))
        return self._perms[key]

    def locate(self, source: int, k: int) -> tuple[int, int]:
        """(epoch, sample index) of this consumer's ``k``-th sample from ``source``."""
        g = self.consumer + k * self.num_consumers
        n = len(self.sources[source])
        return g // n, int(self._perm(source, g // n)[g % n])

    def __iter__(self) -> Iterator[Drawn]:
        return self

    def __next__(self) -> Drawn:
        s = self._choice(self.draws)
        epoch, index = self.locate(s, self.taken[s])
        episode = self.sources[s][index]
        self.draws += 1
        self.taken[s] += 1
        return Drawn(episode, s, index, epoch)

    # -- state -----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "mixture": self.mixture.name,
            "seed": self.seed,
            "consumer": self.consumer,
            "num_consumers": self.num_consumers,
            "source_sizes": [len(s) for s in self.sources],
            "draws": self.draws,
            "taken": list(self.taken),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        require_state_fit(
            state, self.state_dict(), ("version", "mixture", "seed", "consumer", "num_consumers", "source_sizes"),
            "mixture state does not fit this stream",
            " (same mixture, seed, shards, ranks and workers are needed for an exact resume)",
        )  # fmt: skip
        if sum(state["taken"]) != state["draws"]:
            raise ValueError("mixture state is inconsistent: per-source counts do not add up to the draws")
        self.draws, self.taken = int(state["draws"]), [int(t) for t in state["taken"]]

    def realized_ratios(self) -> dict[str, float]:
        """Share of this consumer's draws per embodiment so far."""
        out: dict[str, float] = {}
        for src, k in zip(self.mixture.sources, self.taken):
            out[src.embodiment] = out.get(src.embodiment, 0.0) + k / max(self.draws, 1)
        return out
