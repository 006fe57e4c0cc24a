"""Offline pretokenization: episodes -> (VQ grids, action ids, instruction ids) -> webdataset shards, resumably.

At Emu3 scale the VQ image tokenizer never runs in the training loop; this runs once per dataset, on as many
processes as there are GPUs (``accelerate launch``), and training streams the shards. This module is the run: the
shard plan, the journal, resuming and finalizing. The episodes come from :mod:`omnisat_train.data.spec_episodes`,
are encoded by :mod:`omnisat_train.data.tokenization` and written by :mod:`omnisat_train.data.shards`.

How the work is cut, and why that makes it resumable:

- The episodes of an embodiment, in the source's order, are cut into shards of ``episodes_per_shard`` consecutive
  episodes. The plan depends only on the data and that number, never on the number of processes.
- Process ``rank`` of ``world_size`` takes shards ``rank, rank + world_size, ...``.
- A shard is done when its journal entry ``shard-XXXXXX.json`` exists. The tar is written to a temp file and renamed
  first, the journal entry after it (atomically too), so a process killed at any point leaves either a finished
  shard or nothing under the final names. A restarted run (any world size) skips finished shards and redoes the
  rest: no episode is duplicated or lost, and the shards come out byte-identical to an uninterrupted run.
- Each journal entry carries a fingerprint (action tokenizer hash, spec, VQ and text tokenizer identity, the shard's
  episode ids); resuming with anything different is refused instead of mixing two tokenizations in one set. The
  VQ identity is its weights and code-changing config values, not the folder it was loaded from.
- Each journal entry is also the shard's index: per sample its key, episode id, token counts and a CRC-32
  of every member, which the readers verify (see :mod:`omnisat_train.data.shard_format`).
- Once every shard is done, :func:`finalize_shard_set` writes ``meta.json`` (counts, content hash, spec, shard
  list) and ``report.json`` (every skipped episode with its reason).

A bad episode (non-finite values, too short for one chunk, missing or all-black camera frames, wrong rate) is
skipped and reported by id and reason, never dropped silently.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from omnisat_train.atomic import atomic_write_json, stale_temp_files
from omnisat_train.core.state import STATE_STATS_FILE, StateQuantizer
from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.data.shard_format import (
    CHECKSUM,
    SHARD_FORMAT,
    ShardFormatError,
    episode_token_counts,
    read_journal,
)
from omnisat_train.data.shards import write_shard
from omnisat_train.data.spec_episodes import (
    SkippedEpisode,
    check_episode,
    check_stats_agree,
    dataset_norm_stats,
    read_spec_episodes,
)
from omnisat_train.data.tokenization import (
    Tokenizers,
    frames_codebook_size,
    load_tokenizers,
    tokenize_episodes,
)
from omnisat_train.episodes.episode import Episode
from omnisat_train.tokenizer.normalize import NormStats

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- the run


def shard_name(index: int) -> str:
    return f"shard-{index:06d}"


def _num_shards(num_episodes: int, episodes_per_shard: int) -> int:
    """Shards in the plan: ``episodes_per_shard`` consecutive episodes each, the last one possibly shorter."""
    return -(-num_episodes // episodes_per_shard)


def _finished_journal(journal: Path, root: Path) -> dict[str, Any]:
    """The journal entry of a finished shard; one from an older pretokenize (format 1: no checksums) is refused."""
    done = read_journal(journal)
    if any("checksums" not in e for e in done["episodes"]):
        raise ShardFormatError(
            f"{journal}: finished by an older pretokenize (shard format 1, no sample checksums); "
            f"use a fresh output folder or delete {root}"
        )
    return done


@dataclass
class PretokenizeResult:
    """What one process did for one embodiment."""

    embodiment: str
    out_dir: Path
    shards_done: list[int] = field(default_factory=list)
    shards_skipped_as_finished: list[int] = field(default_factory=list)
    episodes_written: int = 0
    episodes_skipped: int = 0
    seconds: float = 0.0


def _norm_stats(spec: EmbodimentSpec, episodes: Sequence[Episode | SkippedEpisode], tok: Tokenizers, root: Path,
                rank: int) -> NormStats:  # fmt: skip
    """The dataset's own stats (computed once, kept at ``spec.norm_stats`` and with the shards), checked against
    the tokenizer's. Every rank computes them when missing (deterministic, actions only: cheap); rank 0 writes."""
    path = Path(spec.norm_stats) if spec.norm_stats else None
    if path is not None and path.is_file():
        stats = NormStats.load(path)
        if stats.dim != spec.layout.dim:
            raise ValueError(
                f"{path}: stats for D={stats.dim}, embodiment {spec.name!r} has D={spec.layout.dim}"
            )
    else:
        stats = dataset_norm_stats(episodes, spec)
        if path is not None and rank == 0:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(path, stats.to_dict())
    if hasattr(tok.action, "stats"):
        # OmniSAT keeps stats per embodiment; a baseline tokenizer (one embodiment) has a single NormStats.
        tok_stats = tok.action.stats
        check_stats_agree(
            stats, tok_stats[spec.name] if isinstance(tok_stats, Mapping) else tok_stats, spec.name
        )
    if rank == 0:
        atomic_write_json(root / "norm_stats.json", stats.to_dict())
    return stats


def _state_stats(spec: EmbodimentSpec, episodes: Sequence[Episode | SkippedEpisode], root: Path,
                 rank: int) -> StateQuantizer | None:  # fmt: skip
    """The state bins' range, fitted on every good episode's state (deterministic: every rank gets the same);
    written next to the shards as ``state_stats.json`` for training and serving."""
    if not spec.state_bins:
        return None
    states = [ep.state for ep in episodes if isinstance(ep, Episode) and check_episode(ep, spec) is None]
    if not states:
        raise ValueError(f"embodiment {spec.name!r}: state_bins is set but no episode has a state")
    quantizer = StateQuantizer.fit(np.concatenate(states), bins=spec.state_bins)
    if rank == 0:
        atomic_write_json(root / STATE_STATS_FILE, quantizer.to_dict())
    return quantizer


def _write_shard(
    spec: EmbodimentSpec, tok: Tokenizers, root: Path, s: int, part: Sequence[Episode | SkippedEpisode],
    episodes_per_shard: int, fingerprint: dict[str, str], *, vq_batch_size: int, store_actions: bool,
    state: StateQuantizer | None = None,
) -> tuple[int, list[dict[str, str]]]:  # fmt: skip
    """Tokenize and write shard ``s`` (tar, then its journal entry); returns (episodes written, skipped)."""
    good, skipped = [], []
    for ep in part:
        reason = ep.reason if isinstance(ep, SkippedEpisode) else check_episode(ep, spec)
        if reason is None:
            good.append(ep)
        else:
            skipped.append({"episode_id": ep.episode_id, "reason": reason})
            log.warning("skipping episode %s of %s: %s", ep.episode_id, spec.name, reason)
    # A killed earlier run may have left this shard's temp files; only this process owns shard s now.
    for target in (f"{shard_name(s)}.tar", f"{shard_name(s)}.json"):
        for stale in stale_temp_files(root / target):
            stale.unlink(missing_ok=True)
    records = tokenize_episodes(good, spec, tok, vq_batch_size=vq_batch_size, store_actions=store_actions,
                                state=state)  # fmt: skip
    index_of = {e.episode_id: s * episodes_per_shard + i for i, e in enumerate(part)}
    entries = []
    if records:
        # Keys are the episode's global index: unique in the set, free of '.' and '/', stable across resumes.
        index = write_shard(
            root / f"{shard_name(s)}.tar", [(f"e{index_of[r.episode_id]:09d}", r) for r in records]
        )
        entries = [
            {"episode_id": r.episode_id, **e, **episode_token_counts(r)} for r, e in zip(records, index)
        ]
    atomic_write_json(root / f"{shard_name(s)}.json", {
        "shard": f"{shard_name(s)}.tar" if records else None,
        "index": s,
        "fingerprint": fingerprint,
        "episodes": entries,
        "skipped": skipped,
    })  # fmt: skip
    return len(records), skipped


def pretokenize_embodiment(
    spec: EmbodimentSpec,
    tok: Tokenizers,
    out_dir: str | Path,
    *,
    episodes: Sequence[Episode | SkippedEpisode] | None = None,
    rank: int = 0,
    world_size: int = 1,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    store_actions: bool = True,
    progress: bool = True,
) -> PretokenizeResult:
    """Write this process's share of ``spec``'s shards into ``out_dir/<spec.name>/`` (resuming finished ones).

    ``episodes`` defaults to :func:`read_spec_episodes`; pass them to reuse an already loaded dataset.
    """
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in [0, world_size={world_size})")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    if spec.name not in tok.action.embodiments:
        raise ValueError(
            f"the action tokenizer does not know embodiment {spec.name!r} (knows {tok.action.embodiments})"
        )
    layout = getattr(tok.action, "layout", None)  # OmniSAT: layout(embodiment); baselines: an attribute
    layout = layout(spec.name) if callable(layout) else layout
    if layout is not None and layout != spec.layout:
        raise ValueError(f"embodiment {spec.name!r}: the action tokenizer's layout differs from the spec's")
    t0 = time.perf_counter()
    root = Path(out_dir) / spec.name
    root.mkdir(parents=True, exist_ok=True)
    episodes = read_spec_episodes(spec) if episodes is None else list(episodes)
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"embodiment {spec.name!r}: episode ids are not unique")

    _norm_stats(spec, episodes, tok, root, rank)
    state = _state_stats(spec, episodes, root, rank)
    fingerprint = tok.fingerprint(spec)
    if state is not None:
        fingerprint["state_stats"] = hashlib.sha256(json.dumps(state.to_dict()).encode()).hexdigest()[:16]
    result = PretokenizeResult(spec.name, root)
    mine = list(range(rank, _num_shards(len(episodes), episodes_per_shard), world_size))
    bar = tqdm(
        total=sum(len(ids[i * episodes_per_shard : (i + 1) * episodes_per_shard]) for i in mine),
        desc=f"pretokenize {spec.name} [rank {rank}]",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )
    for s in mine:
        part = episodes[s * episodes_per_shard : (s + 1) * episodes_per_shard]
        shard_fp = dict(
            fingerprint,
            episodes=hashlib.sha256("\n".join(e.episode_id for e in part).encode()).hexdigest()[:16],
        )
        journal = root / f"{shard_name(s)}.json"
        if journal.is_file():
            done = _finished_journal(journal, root)
            if done.get("fingerprint") != shard_fp:
                raise ShardFormatError(
                    f"{journal}: finished with a different setup ({done.get('fingerprint')} vs {shard_fp}); "
                    f"use a fresh output folder or delete {root}"
                )
            result.shards_skipped_as_finished.append(s)
            bar.update(len(part))
            continue
        records, skipped = _write_shard(spec, tok, root, s, part, episodes_per_shard, shard_fp,
                                        vq_batch_size=vq_batch_size, store_actions=store_actions, state=state)  # fmt: skip
        result.shards_done.append(s)
        result.episodes_written += records
        result.episodes_skipped += len(skipped)
        bar.update(len(part))
        bar.set_postfix(written=result.episodes_written, skipped=result.episodes_skipped)
    bar.close()
    result.seconds = time.perf_counter() - t0
    return result


def finalize_shard_set(
    spec: EmbodimentSpec, tok: Tokenizers, out_dir: str | Path, *, num_episodes: int, episodes_per_shard: int
) -> dict[str, Any]:
    """Check every shard is done, then write ``meta.json`` and ``report.json`` (call once, after all ranks)."""
    root = Path(out_dir) / spec.name
    n_shards = _num_shards(num_episodes, episodes_per_shard)
    missing = [shard_name(i) for i in range(n_shards) if not (root / f"{shard_name(i)}.json").is_file()]
    if missing:
        raise ShardFormatError(
            f"{root}: {len(missing)} shard(s) not finished yet: {missing[:5]}... (re-run to resume)"
        )
    shards, skipped, totals = (
        [],
        [],
        {"instruction_tokens": 0, "vq_tokens": 0, "action_tokens": 0, "frames": 0},
    )
    for i in range(n_shards):
        j = _finished_journal(root / f"{shard_name(i)}.json", root)
        skipped.extend(j["skipped"])
        if j["shard"]:
            shards.append({"file": j["shard"], "num_samples": len(j["episodes"])})
        for e in j["episodes"]:
            for k in totals:
                totals[k] += e[k]
    written = sum(s["num_samples"] for s in shards)
    fp = tok.fingerprint(spec)
    meta = {
        "format": SHARD_FORMAT,
        "embodiment": spec.name,
        "action_tokenizer_hash": fp["action_tokenizer_hash"],
        "action_vocab_size": int(tok.action.vocab_size),
        # Id ranges the readers check every sample against; the training run takes its visual codebook from here.
        "vq_codebook_size": frames_codebook_size(tok.frames) if spec.camera_views else None,
        "text_vocab_size": len(tok.text),
        "checksum": CHECKSUM,
        "fingerprint": fp,
        "spec": spec.to_dict(),
        "episodes_per_shard": episodes_per_shard,
        "counts": {
            "episodes_in_source": num_episodes,
            "episodes": written,
            "skipped": len(skipped),
            **totals,
        },
        "shards": shards,
    }
    atomic_write_json(root / "meta.json", meta)
    atomic_write_json(root / "report.json", {"embodiment": spec.name, "skipped": skipped})
    return meta


def pretokenize(
    specs: Sequence[EmbodimentSpec],
    tok: Tokenizers,
    out_dir: str | Path,
    *,
    rank: int = 0,
    world_size: int = 1,
    barrier: Callable[[], None] | None = None,
    episodes: Mapping[str, Sequence[Episode | SkippedEpisode]] | None = None,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    store_actions: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Pretokenize every embodiment; returns ``{name: meta}`` on rank 0 after finalizing (``{}`` elsewhere).

    ``barrier`` (e.g. ``accelerator.wait_for_everyone``) must be given when ``world_size > 1``: rank 0 finalizes only
    once every rank has finished its shards. ``episodes`` (by embodiment name) reuses already loaded datasets.
    """
    if world_size > 1 and barrier is None:
        raise ValueError(
            "pretokenize with world_size > 1 needs a barrier (e.g. accelerator.wait_for_everyone)"
        )
    loaded = {}
    for spec in specs:
        eps = episodes[spec.name] if episodes is not None else read_spec_episodes(spec)
        loaded[spec.name] = len(eps)
        r = pretokenize_embodiment(
            spec, tok, out_dir, episodes=eps, rank=rank, world_size=world_size,
            episodes_per_shard=episodes_per_shard, vq_batch_size=vq_batch_size,
            store_actions=store_actions, progress=progress,
        )  # fmt: skip
        rate = (r.episodes_written + r.episodes_skipped) / max(r.seconds, 1e-9)
        log.info("%s rank %d: %d shards done, %d resumed, %d episodes (%.1f ep/s), %d skipped",
                 spec.name, rank, len(r.shards_done), len(r.shards_skipped_as_finished),
                 r.episodes_written, rate, r.episodes_skipped)  # fmt: skip
    if barrier is not None:
        barrier()
    if rank != 0:
        return {}
    return {
        spec.name: finalize_shard_set(
            spec, tok, out_dir, num_episodes=loaded[spec.name], episodes_per_shard=episodes_per_shard
        )
        for spec in specs
    }


# --------------------------------------------------------------------------------------------- entry point


def process_context() -> tuple[int, int, Callable[[], None] | None]:
    """``(rank, world_size, barrier)`` of this process: accelerate's state under ``accelerate launch``/torchrun.

    The world size accelerate reports is checked against ``WORLD_SIZE``: a launcher that silently starts one
    process per "rank" without connecting them (``accelerate launch --cpu``) fails here instead of making every
    process pretokenize the same shards.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, None
    from accelerate import PartialState

    state = PartialState(**({} if torch.cuda.is_available() else {"cpu": True, "backend": "gloo"}))
    if state.num_processes != world:
        raise RuntimeError(f"WORLD_SIZE={world} but accelerate sees {state.num_processes} process(es)")
    return state.process_index, state.num_processes, state.wait_for_everyone


def run_pretokenize(
    specs_file: str | Path,
    out_dir: str | Path,
    *,
    action_tokenizer: str | Path,
    text_tokenizer: str | Path,
    vqvae: str | Path | None,
    embodiments: Sequence[str] | None = None,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    device: str | None = None,
    store_actions: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """What ``recipes/pretokenize.py`` runs: every (or the named) embodiment of a spec file, on this process's share."""
    from omnisat_train.data.embodiment import load_embodiment_specs

    specs = load_embodiment_specs(specs_file)
    if embodiments:
        unknown = set(embodiments) - set(specs)
        if unknown:
            raise ValueError(f"{specs_file}: no embodiment {sorted(unknown)} (has {sorted(specs)})")
        specs = {k: specs[k] for k in embodiments}
    rank, world, barrier = process_context()
    tok = load_tokenizers(action_tokenizer, text_tokenizer, vqvae, device=device, vq_batch_size=vq_batch_size)
    return pretokenize(
        list(specs.values()), tok, out_dir, rank=rank, world_size=world, barrier=barrier,
        episodes_per_shard=episodes_per_shard, vq_batch_size=vq_batch_size, store_actions=store_actions,
        progress=progress and rank == 0,
    )  # fmt: skip
