"""Weighted embodiment mixing over pretokenized shards: deterministic, sharded, exactly resumable.

A mixture (``data_mixing/<name>.yaml``) lists sources ``(embodiment, shard pattern, weight)``. Every draw picks a
source with probability ``weight / sum(weights)`` (per sample, not per token), then the source's next sample.

**Who draws what.** Each training process (rank) runs ``W`` dataloader workers; every (rank, worker) pair is one
*consumer* ``c`` of ``C = world_size * W``. For a source with ``N`` samples, the stream of epochs is fixed by the
seed: epoch ``e`` is a permutation of ``0..N-1``. Consumer ``c`` takes the positions ``c, c + C, c + 2C, ...`` of
that concatenated stream. So within an epoch no sample reaches two consumers, all consumers together cover every
sample once per epoch, and nothing depends on timing. Source choices come from a counter-based generator keyed by
(seed, consumer, block of draws), so they are a pure function of the draw number too.

**Resume.** A consumer's whole position is two counters per source (draws made, samples taken). Packed batches
are made per *round* (``episodes_per_round`` draws packed together); the position after a batch is (stream state
at the start of its round, rows of that round already emitted). Restoring regenerates that round and skips the
emitted rows, so the next batches are identical to an uninterrupted run. With ``W`` workers a DataLoader returns
batches round-robin; after ``B`` batches the next one comes from role ``B mod W``, so on restore worker ``w``
plays role ``(w + B) mod W``.

**Why not webdataset's RandomMix or ``datasets.interleave_datasets``.** Both were measured on the same shards
(``benchmarks/mixing_backends.py``, numbers in ``data_mixing/README.md``): RandomMix has no state to save (a resumed
run sees different samples) and splits work by whole shards; ``interleave_datasets`` resumes inside one process but
not across DataLoader workers without torchdata's StatefulDataLoader, and decodes ``.npy`` through Arrow. Both are
slower per sample than an index over the tar members. The shards stay plain webdataset tars either way.
"""

from __future__ import annotations

import glob
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import yaml

from omnisat_train.core.packing import SequencePacker, Strategy
from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.data.shards import ShardFormatError, ShardSet

log = logging.getLogger(__name__)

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


def _require_fit(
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
        _require_fit(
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


# --------------------------------------------------------------------------------------------- batches


@dataclass
class Packing:
    """How a consumer turns draws into packed batches: the sample builder, the packer's settings, the collator."""

    build: Callable[[TokenizedEpisode], list[Any]]
    """Episode -> samples (``SampleBuilder.build``); samples have ``len()`` in tokens."""
    collate: Callable[[list[list[Any]]], Any]
    """Rows of samples -> a batch (``PackingCollator``). Runs in the main process: workers send rows of numpy
    samples through the pipe, which on 2 cores measured 2x faster than sending collated tensors (each tensor
    crosses in its own shared-memory file)."""
    seq_len: int
    """Row capacity in tokens."""
    rows_per_batch: int = 1
    """Rows per micro-batch."""
    episodes_per_round: int = 256
    """Draws packed together: a larger round packs tighter; a resume re-reads at most one round."""
    strategy: Strategy = "auto"
    """:class:`~omnisat_train.core.packing.SequencePacker` strategy (bfd, subset_sum, auto)."""


@dataclass
class BatchInfo:
    """What one batch holds, for the realized-ratio log and the resume state."""

    consumer_state: dict[str, Any]
    """State of the producing consumer *after* this batch."""
    role: int
    samples: dict[str, int] = field(default_factory=dict)
    """Samples per embodiment (episodes in episode mode, packed windows in packed mode)."""
    tokens: dict[str, int] = field(default_factory=dict)
    """Non-pad tokens per embodiment (packed mode)."""


def _sample_length(drawn: tuple[Any, str]) -> int:
    return len(drawn[0])


class ConsumerBatches:
    """One consumer's batches: ``batch_size`` episodes at a time, or packed rows when ``packing`` is given."""

    def __init__(
        self, stream: MixtureStream, role: int, *, batch_size: int = 1, packing: Packing | None = None
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.stream, self.role, self.batch_size, self.packing = stream, role, batch_size, packing
        self.packer = (
            None
            if packing is None
            else SequencePacker(packing.seq_len, strategy=packing.strategy, length=_sample_length)
        )
        self.round_start: dict[str, Any] = stream.state_dict()
        self.rows_done = 0  # rows of the current round already emitted
        # Queued rows of the current round, each with the embodiments of its samples.
        self._rows: list[tuple[list[Any], list[str]]] = []

    def state_dict(self) -> dict[str, Any]:
        if self.packing is None:
            return {"stream": self.stream.state_dict()}
        return {"stream": self.round_start, "rows_done": self.rows_done}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.stream.load_state_dict(state["stream"])
        self.round_start = state["stream"]
        self.rows_done = int(state.get("rows_done", 0))
        self._rows = []
        if self.packing is not None and self.rows_done:
            self._next_round()
            del self._rows[: self.rows_done]

    def _next_round(self) -> None:
        """Draw one round, pack it, queue its rows (deterministic given the stream state)."""
        self.round_start = self.stream.state_dict()
        drawn = []  # (sample, embodiment): the embodiment travels with its sample through the packer
        for _ in range(self.packing.episodes_per_round):
            episode = next(self.stream).episode
            drawn.extend((s, episode.embodiment) for s in self.packing.build(episode))
        # Rows shuffled by a generator keyed by the round: a regenerated round gives the same rows in the same order.
        rng = np.random.default_rng(
            [self.stream.seed, 0x726F77, self.stream.consumer, self.round_start["draws"]]
        )
        self._rows = [([s for s, _ in row], [e for _, e in row]) for row in self.packer.pack(drawn, rng)]

    def __iter__(self) -> Iterator[tuple[Any, BatchInfo]]:
        return self

    def __next__(self) -> tuple[Any, BatchInfo]:
        if self.packing is None:
            draws = [next(self.stream) for _ in range(self.batch_size)]
            info = BatchInfo(self.state_dict(), self.role)
            for d in draws:
                info.samples[d.episode.embodiment] = info.samples.get(d.episode.embodiment, 0) + 1
            return [d.episode for d in draws], info
        rows, row_embs = [], []
        for _ in range(self.packing.rows_per_batch):
            if not self._rows:
                self._next_round()
                self.rows_done = 0
            row, embs = self._rows.pop(0)
            rows.append(row)
            row_embs.append(embs)
            self.rows_done += 1
        info = BatchInfo(self.state_dict(), self.role)
        for row, embs in zip(rows, row_embs):
            for s, e in zip(row, embs):
                info.samples[e] = info.samples.get(e, 0) + 1
                info.tokens[e] = info.tokens.get(e, 0) + len(s)
        return rows, info


# --------------------------------------------------------------------------------------------- the loader


class _WorkerDataset(torch.utils.data.IterableDataset):
    """What each DataLoader worker iterates: its consumer's batches, starting from the loader's saved state."""

    def __init__(self, loader: MixtureLoader) -> None:
        self.loader = loader

    def __iter__(self) -> Iterator[tuple[Any, BatchInfo]]:
        info = torch.utils.data.get_worker_info()
        w = 0 if info is None else info.id
        yield from self.loader._consumer(w)


def _passthrough(item: Any) -> Any:
    return item


class MixtureLoader:
    """Batches from a mixture for one rank, over ``num_workers`` DataLoader workers, with an exact state.

    Iterate it for ``batch`` objects (lists of :class:`TokenizedEpisode`, or collated packed batches when
    ``packing`` is given). ``state_dict()`` after any number of batches, then ``load_state_dict()`` on a fresh
    loader with the same arguments, gives the same next batches. ``metrics()`` has the realized ratios.
    """

    def __init__(
        self,
        mixture: Mixture | str,
        data_root: str | Path,
        *,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
        seed: int = 0,
        batch_size: int = 1,
        packing: Packing | None = None,
        expect_content_hash: str | None = None,
        log_every: int = 0,
        prefetch_factor: int = 4,
        sources: Sequence[SourceIndex] | None = None,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, world_size={world_size})")
        self.mixture = load_mixture(mixture) if isinstance(mixture, str | Path) else mixture
        self.data_root = Path(data_root)
        self.rank, self.world_size, self.num_workers, self.seed = rank, world_size, num_workers, seed
        self.batch_size, self.packing = batch_size, packing
        self.log_every, self.prefetch_factor = log_every, prefetch_factor
        self.roles = max(num_workers, 1)
        # Index the shards once here; workers get a pickled copy (readers reopen files per process). ``sources``
        # (one per mixture row, e.g. a training split without held-back episodes) replaces the full indexes.
        if sources is not None and len(sources) != len(self.mixture.sources):
            raise ValueError(
                f"{len(sources)} sources for the {len(self.mixture.sources)} rows of the mixture"
            )
        self.sources = (
            list(sources)
            if sources is not None
            else [SourceIndex(s, self.data_root) for s in self.mixture.sources]
        )
        self.content_hash = MixtureStream(self.mixture, self.data_root, sources=self.sources,
                                          expect_content_hash=expect_content_hash).content_hash  # fmt: skip
        self.batches_seen = 0
        self.consumer_states: dict[int, dict[str, Any]] = {}
        self.samples: dict[str, int] = {}
        self.tokens: dict[str, int] = {}

    def _consumer(self, worker: int) -> Iterator[tuple[Any, BatchInfo]]:
        role = (worker + self.batches_seen) % self.roles
        stream = MixtureStream(
            self.mixture, self.data_root, consumer=self.rank * self.roles + role,
            num_consumers=self.world_size * self.roles, seed=self.seed, sources=self.sources,
        )  # fmt: skip
        batches = ConsumerBatches(stream, role, batch_size=self.batch_size, packing=self.packing)
        if role in self.consumer_states:
            batches.load_state_dict(self.consumer_states[role])
        return batches

    def __iter__(self) -> Iterator[Any]:
        if self.num_workers == 0:
            items: Any = self._consumer(0)
        else:
            items = torch.utils.data.DataLoader(
                _WorkerDataset(self), batch_size=None, num_workers=self.num_workers, collate_fn=_passthrough,
                prefetch_factor=self.prefetch_factor, persistent_workers=False,
            )  # fmt: skip
        for batch, info in items:
            if self.packing is not None:
                batch = self.packing.collate(batch)
            self.batches_seen += 1
            self.consumer_states[info.role] = info.consumer_state
            for e, n in info.samples.items():
                self.samples[e] = self.samples.get(e, 0) + n
            for e, n in info.tokens.items():
                self.tokens[e] = self.tokens.get(e, 0) + n
            if self.log_every and self.batches_seen % self.log_every == 0:
                self.log_ratios()
            yield batch

    # -- state and metrics -------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Json-able position after the batches consumed so far (not the ones prefetched)."""
        return {
            "version": STATE_VERSION,
            "mixture": self.mixture.name,
            "rank": self.rank,
            "world_size": self.world_size,
            "roles": self.roles,
            "seed": self.seed,
            "batches_seen": self.batches_seen,
            "consumers": {str(k): v for k, v in sorted(self.consumer_states.items())},
            "samples": dict(self.samples),
            "tokens": dict(self.tokens),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _require_fit(
            state, self.state_dict(), ("version", "mixture", "rank", "world_size", "roles", "seed"),
            "loader state does not fit this loader",
        )  # fmt: skip
        self.batches_seen = int(state["batches_seen"])
        self.consumer_states = {int(k): v for k, v in state["consumers"].items()}
        self.samples, self.tokens = dict(state["samples"]), dict(state["tokens"])

    @property
    def epoch_draws(self) -> int:
        """Draws (episodes, over all ranks) in one "epoch" of the mixture: the sum of its sources' sizes.

        Sources are resampled at their weights, so an epoch is a unit of data volume, not one pass over each
        source: per rank it is ``epoch_draws / world_size`` draws.
        """
        return sum(len(s) for s in self.sources)

    def realized_ratios(self) -> dict[str, float]:
        """Share of samples per embodiment in the batches consumed so far (this rank)."""
        total = sum(self.samples.values())
        return {e: n / total for e, n in sorted(self.samples.items())} if total else {}

    def metrics(self) -> dict[str, float]:
        """Flat metrics for the logger: ``data/ratio/<emb>``, ``data/target/<emb>``, sample and token counts."""
        out: dict[str, float] = {}
        for e, r in self.realized_ratios().items():
            out[f"data/ratio/{e}"] = r
        for e, r in self.mixture.target_ratios().items():
            out[f"data/target/{e}"] = r
        for e, n in self.samples.items():
            out[f"data/samples/{e}"] = n
        for e, n in self.tokens.items():
            out[f"data/tokens/{e}"] = n
        return out

    def log_ratios(self) -> None:
        target = self.mixture.target_ratios()
        parts = [f"{e} {r:.3f} (target {target.get(e, 0):.3f})" for e, r in self.realized_ratios().items()]
        log.info(
            "mixture %s rank %d after %d batches: %s",
            self.mixture.name,
            self.rank,
            self.batches_seen,
            ", ".join(parts),
        )
