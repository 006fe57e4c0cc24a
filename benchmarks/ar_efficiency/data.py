"""Data and tokenizers: the smoke episodes split exactly like the loop splits them, and every action tokenizer fit
on the same training episodes."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.ar_efficiency.config import TOKENIZERS, BenchConfig
from omnisat_train.training.registry import get_config


@dataclass
class BenchData:
    specs: dict[str, Any]
    """EmbodimentSpec per embodiment."""
    episodes: dict[str, list[Any]]
    """Every raw episode (original units), per embodiment, in source order."""
    held: dict[str, list[str]]
    """Held-back episode ids per embodiment (the loop's split)."""

    def train_episodes(self, emb: str) -> list[Any]:
        return [e for e in self.episodes[emb] if e.episode_id not in self.held[emb]]

    def held_episodes(self, emb: str) -> list[Any]:
        return [e for e in self.episodes[emb] if e.episode_id in self.held[emb]]

    def chunks(self, emb: str, episodes: Sequence[Any]) -> np.ndarray:
        """``[N, T, D]``: the keyframe chunks the loop trains and evaluates on."""
        spec = self.specs[emb]
        h = spec.chunk_steps
        return np.stack(
            [e.actions[t : t + h] for e in episodes for t in spec.keyframe_starts(len(e.actions))]
        )


def load_data(smoke_dir: Path, holdout: int) -> BenchData:
    """Build (or reuse) the smoke shards and take the held-back split from them with the loop's function."""
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.mixing import SourceIndex, load_mixture
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.smoke.build import SMOKE_SPECS, build_smoke_shards
    from omnisat_train.training.data import split_holdout

    art = build_smoke_shards(smoke_dir)
    mixture = load_mixture(get_config("cpu_smoke").data.mixture)
    refs = split_holdout([SourceIndex(s, art.shards) for s in mixture.sources], holdout)
    specs = load_embodiment_specs(SMOKE_SPECS)
    episodes = {n: [e for e in read_spec_episodes(s) if isinstance(e, Episode)] for n, s in specs.items()}
    held = {n: sorted(r.episode_id for r in refs if r.embodiment == n) for n in specs}
    for n, ids in held.items():
        unknown = set(ids) - {e.episode_id for e in episodes[n]}
        if unknown:
            raise RuntimeError(f"held-back episodes {sorted(unknown)} of {n!r} are not in the raw episodes")
    return BenchData(specs, episodes, held)


def fit_tokenizer(name: str, data: BenchData, bench: BenchConfig) -> tuple[Any, dict[str, Any]]:
    """``(tokenizer, its config as json)`` fit on the training episodes of every embodiment, through the registry:
    OmniSAT jointly (its windows: every embodiment's chunk length), a baseline one member per embodiment on every
    window of its chunk length (stride 1)."""
    from omnisat_train.tokenizer.baselines import BEASTConfig, BinningConfig, FASTConfig
    from omnisat_train.tokenizer.config import preset
    from omnisat_train.tokenizer.fit import EmbodimentData
    from omnisat_train.tokenizer.registry import fit_action_tokenizer

    embs = list(data.specs)
    datasets = [
        EmbodimentData(e, [ep.actions for ep in data.train_episodes(e)], data.specs[e].layout) for e in embs
    ]
    if name == "omnisat":
        lens = sorted({data.specs[e].chunk_steps for e in embs})
        config = preset(bench.omnisat_preset, chunk_len=lens[0], extra_chunk_lens=tuple(lens[1:]),
                        **dict(bench.omnisat_overrides))  # fmt: skip
        tok = fit_action_tokenizer("omnisat", datasets, config, progress=False)
        return tok, {"preset": bench.omnisat_preset, **config.to_dict()}
    configs = {"fast": FASTConfig(scale=10.0), "beast": BEASTConfig(), "binning": BinningConfig(num_bins=256)}
    if name not in configs:
        raise ValueError(f"unknown tokenizer {name!r}; known: {TOKENIZERS}")
    config = configs[name]
    tok = fit_action_tokenizer(
        name, datasets, config, chunk_len={e: data.specs[e].chunk_steps for e in embs}, stride=1
    )
    return tok, {**dataclasses.asdict(config), "shared_ids": tok.shared_ids}


def tokenizer_stats(tok: Any, data: BenchData) -> dict[str, Any]:
    """Per embodiment: action tokens per chunk and per second of motion (the training episodes' keyframe chunks,
    the same the loop logs as ``tokenizer/act_tokens_per_chunk``), the tokenizer's own round-trip MAE on the
    held-back chunks (its floor), and the constant predictor's MAE there."""
    out: dict[str, Any] = {}
    for emb, spec in data.specs.items():
        chunks = data.chunks(emb, data.train_episodes(emb))
        lengths = np.array([len(i) for i in tok.encode(chunks, embodiment=emb)], dtype=np.float64)
        held = data.chunks(emb, data.held_episodes(emb))
        # Held-back chunks may lie outside the fitted range (clipped, as a deployed policy's targets would be).
        rec = tok.decode(
            tok.encode(held, embodiment=emb, clip=True), spec.chunk_steps, embodiment=emb, strict=False
        )
        median = np.median(np.concatenate([ep.actions for ep in data.train_episodes(emb)]), axis=0)
        out[emb] = {
            "chunk_steps": spec.chunk_steps,
            "chunk_s": spec.chunk_steps / spec.fps,
            "action_tokens_per_chunk": float(lengths.mean()),
            "action_tokens_per_chunk_max": float(lengths.max()),
            "action_tokens_per_s": float(lengths.mean() / (spec.chunk_steps / spec.fps)),
            "values_per_token": float(spec.chunk_steps * spec.layout.dim / lengths.mean()),
            "roundtrip_mae": float(np.abs(rec.actions - held).mean()),
            "constant_predictor_mae": float(np.abs(held - median).mean()),
            "held_chunks": len(held),
        }
    return out


def load_run_tokenizers(result: dict[str, Any]) -> dict[str, Any]:
    """Each record's action tokenizer, from its run's checkpoint (``pretrained_model/action_tokenizer``), checked
    against the content hash the record carries."""
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    out = {}
    for r in result["records"]:
        path = Path(r["checkpoint"]) / "pretrained_model" / "action_tokenizer"
        tok = load_action_tokenizer(path)
        if tok.content_hash != r["content_hash"]:
            raise ValueError(f"{path}: content hash {tok.content_hash}, the record says {r['content_hash']}")
        out[r["tokenizer"]] = tok
    return out
