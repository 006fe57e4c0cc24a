"""Batches from a mixture for one rank: each consumer's batches and the DataLoader workers, with an exact state.

Each DataLoader worker of a rank plays one consumer of :mod:`omnisat_train.data.mixing` (its draw stream) and
turns its draws into batches: ``batch_size`` episodes at a time, or packed rows.

**Resume.** Packed batches are made per *round* (``episodes_per_round`` draws packed together); the position after
a batch is (stream state at the start of its round, rows of that round already emitted). Restoring regenerates that
round and skips the emitted rows, so the next batches are identical to an uninterrupted run. With ``W`` workers a
DataLoader returns batches round-robin; after ``B`` batches the next one comes from role ``B mod W``, so on restore
worker ``w`` plays role ``(w + B) mod W``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from omnisat_train.core.packing import SequencePacker, Strategy
from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.data.mixing import (
    STATE_VERSION,
    Mixture,
    MixtureStream,
    SourceIndex,
    load_mixture,
    require_state_fit,
)

log = logging.getLogger(__name__)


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
        require_state_fit(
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
