"""AR efficiency (issue 7): the real training loop with OmniSAT, FAST, BEAST and binning action tokens.

    .venv/bin/python -m benchmarks.ar_efficiency --quick        # < 5 min on 2 cores: *_quick.{json,md,png}
    .venv/bin/python -m benchmarks.ar_efficiency                # the full CPU run: ar_efficiency.{json,md,png}
    .venv/bin/python -m benchmarks.ar_efficiency --mode gpu     # the same run with a larger decoder, on a GPU
    .venv/bin/python -m benchmarks.ar_efficiency --smoke-test --out DIR   # 2 tokenizers x 2 steps (the test)
    .venv/bin/python -m benchmarks.ar_efficiency --render benchmarks/results/ar_efficiency.json  # table + plots again

(Run it as a module from the repo root: run as a script, this folder comes first on the import path and
``benchmarks/tokenizers.py`` would shadow the Hugging Face ``tokenizers`` package.)

What is compared. Every tokenizer goes through :func:`omnisat_train.training.trainer.train` (the loop of
``recipes/emu3_finetune.py``, not a copy) with one resolved recipe that differs only in ``run_name``: same model
sizes and seed, same data (the bundled real episodes of ``data/smoke``: Bridge WidowX with camera frames as
``robot``, MediaPipe hand keypoints as ``human``, mixed 4:1), same held-back episodes (the loop's own
:func:`~omnisat_train.training.data.split_holdout`), same loader seed and so the same episode draws in the same order,
same optimizer and schedule. The action tokenizer is the only variable: OmniSAT (``preset(...)`` as it stands,
chunk lengths set to the data's), FAST (scale 10), BEAST (defaults), binning (256 bins), each fit on the same
training episodes; the loop gives the model each one's vocabulary through ``add_action_tokens``. Baselines are
one-embodiment tokenizers, so each embodiment gets its own fit behind
:class:`~omnisat_train.baselines.multi.PerEmbodimentTokenizer` (bins shared across embodiments, FAST's BPE ranges
disjoint).

A step is what the loop calls a step: ``global_batch_size`` packed rows of ``seq_len`` tokens. With packing, a
step's compute is nearly fixed and the *number of samples* in it is what a shorter action code buys; the paper's
"seconds per batch of 256 samples" corresponds to ``s_per_chunk`` here (step time / action chunks trained in the
step), reported beside the step time, both as ratios to OmniSAT's in the same run.

Decoded-action MAE: the loop's evaluation on the held-back episodes (generation constrained to action ids, the
tokenizer's relaxed decode, original units, invalid packets counted and kept in the MAE). "Steps to a fixed MAE":
the first evaluation whose MAE is at most ``mae_target_fraction`` x the MAE of the constant predictor (the
training actions' per-DoF median) on the same held-back chunks, per embodiment.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __name__ == "__main__" and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.exit(
        "run this benchmark as `python -m benchmarks.ar_efficiency` from the repository root (see the docstring)"
    )

import numpy as np

from omnisat_train.training.config import (
    CheckpointConfig,
    DataConfig,
    EvalConfig,
    LoggingConfig,
    ModelConfig,
    RecipeConfig,
    TrainConfig,
    config_to_dict,
)
from omnisat_train.training.registry import get_config

RESULTS = Path(__file__).resolve().parent / "results"
TOKENIZERS = ("omnisat", "fast", "beast", "binning")
SCHEMA_VERSION = 1


# ---------------------------------------------------------------------------------------------------------------
# The benchmark's configurations


#: A random Emu3 of cpu_smoke's sizes: 0.30 M parameters without embeddings/head, trains at a few steps per
#: second on 2 idle cores. Positions beyond ``seq_len``: an untrained model generates up to 1.25x the longest packet
#: (2254 tokens for 1 s of binned hand keypoints) before the loop's evaluation cuts it off.
CPU_MODEL = ModelConfig(
    vocab_size=2048, hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
    num_key_value_heads=2, max_position_embeddings=4096, dtype="float32",
)  # fmt: skip
#: ~76 M non-embedding parameters: the same run where a GPU is available (bf16, sdpa).
GPU_MODEL = ModelConfig(
    vocab_size=2048, hidden_size=768, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=12,
    num_key_value_heads=4, max_position_embeddings=4096, dtype="float32", attn_implementation="sdpa",
)  # fmt: skip


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run: the recipe every tokenizer trains with, and what is measured."""

    name: str
    """Mode name (``full``, ``quick``, ``gpu``, ``smoke_test``); results are ``ar_efficiency[_<name>].*``."""
    tokenizers: tuple[str, ...] = TOKENIZERS
    """Which action tokenizers run, in this order; ratios are to ``omnisat`` (else to the first)."""
    omnisat_preset: str = "default"
    """OmniSAT preset (``omnisat_train.tokenizer.config.PRESETS``); only the chunk lengths are set to the data's."""
    omnisat_overrides: tuple[tuple[str, Any], ...] = ()
    """Extra OmniSAT config fields (fit budget only, e.g. ``steps``), recorded in the results."""
    model: ModelConfig = CPU_MODEL
    """The decoder (a random Emu3 of these sizes)."""
    seq_len: int = 2048
    """Packed row length. 1 s of hand keypoints is 1800 binning tokens, so rows must hold at least that."""
    micro_batch_size: int = 2
    """Packed rows per forward/backward."""
    global_batch_size: int = 4
    """Packed rows per optimizer step."""
    steps: int = 200
    """Optimizer steps per tokenizer."""
    warmup_steps: int = 10
    """Linear learning-rate warmup (optimizer steps)."""
    lr: float = 1e-3
    """AdamW peak learning rate (cosine to 0 over ``steps``)."""
    mixed_precision: str = "no"
    """accelerate mixed precision (fp32 on CPU: bf16 autocast is slower there)."""
    eval_every: int = 20
    """Evaluate on the held-back episodes every this many steps (and at the end)."""
    holdout_episodes: int = 3
    """Held-back episodes per embodiment."""
    timing_warmup: int = 5
    """Steps left out of the median step time (allocator, first-touch and cache effects)."""
    mae_target_fraction: float = 0.75
    """Fixed MAE target, per embodiment: this fraction of the constant predictor's MAE on the held-back chunks."""
    timing_rounds: int = 0
    """Extra round-robin timing: this many rounds of one optimizer step per tokenizer, rotating the order, so every
    tokenizer sees the same machine load (0: off). Its first ``timing_warmup`` rounds are left out."""
    structured: bool = False
    """Evaluate with packets generated under each tokenizer's packet grammar (``eval.structured``): every packet
    decodes strictly, so the MAE compares what each model learned even before it produces the structure itself."""


MODES: dict[str, BenchConfig] = {
    # OmniSAT's default fit budget (1000 steps of 8192 windows) is sized for DROID-scale data; on these few hundred
    # training windows 50 steps are already ~2000 passes (and the default budget alone would take ~1.5 h here).
    "full": BenchConfig(
        "full",
        model=CPU_MODEL,
        steps=240,
        eval_every=30,
        holdout_episodes=2,
        omnisat_overrides=(("steps", 50),),
    ),
    "quick": BenchConfig(
        "quick",
        omnisat_preset="tiny",
        model=CPU_MODEL,
        global_batch_size=2,
        steps=10,
        warmup_steps=2,
        eval_every=5,
        holdout_episodes=1,
        timing_warmup=2,
        timing_rounds=8,
    ),
    "gpu": BenchConfig(
        "gpu",
        model=GPU_MODEL,
        seq_len=4096,
        micro_batch_size=8,
        global_batch_size=32,
        steps=2000,
        warmup_steps=100,
        lr=3e-4,
        mixed_precision="bf16",
        eval_every=100,
        omnisat_overrides=(("device", "cuda"),),
        holdout_episodes=2,
        timing_warmup=20,
    ),
    # The test's mode: two tokenizers, two steps, one evaluation; OmniSAT tiny at a few fitting steps.
    "smoke_test": BenchConfig(
        "smoke_test",
        tokenizers=("omnisat", "fast"),
        omnisat_preset="tiny",
        model=CPU_MODEL,
        global_batch_size=2,
        steps=2,
        warmup_steps=1,
        eval_every=2,
        holdout_episodes=1,
        timing_warmup=0,
        omnisat_overrides=(("steps", 4), ("kmeans_init_chunks", 512), ("kmeans_iters", 5)),
    ),
}


def recipe(bench: BenchConfig, work_dir: Path, run_name: str, smoke_dir: Path | None = None) -> RecipeConfig:
    """The one recipe every tokenizer trains with (only ``run_name`` differs): cpu_smoke's data and layout,
    the benchmark's model, batch, schedule and evaluation."""
    base = get_config("cpu_smoke")
    return dataclasses.replace(
        base,
        name=f"ar_efficiency_{bench.name}",
        model=bench.model,
        data=DataConfig(mixture=base.data.mixture, shard_dir=str(smoke_dir or work_dir / "smoke"), seq_len=bench.seq_len,
                        build_smoke_data=True, num_workers=0),
        train=TrainConfig(lr=bench.lr, global_batch_size=bench.global_batch_size,
                          micro_batch_size=bench.micro_batch_size, mixed_precision=bench.mixed_precision,
                          max_steps=bench.steps, warmup_steps=bench.warmup_steps, seed=0),
        eval=EvalConfig(every_steps=bench.eval_every, holdout_episodes=bench.holdout_episodes, plot_episodes=0,
                        structured=bench.structured),
        # One checkpoint, at the end (the loop always writes one); keep_last=1 keeps the work dir small.
        checkpoint=CheckpointConfig(every_steps=bench.steps, keep_last=1),
        logging=LoggingConfig(wandb_mode="disabled", every_steps=1),
        output_dir=str(work_dir / "runs"),
        run_name=run_name,
    )  # fmt: skip


def recipe_hash(cfg: RecipeConfig) -> str:
    """Hash of the resolved recipe without ``run_name``: equal for every tokenizer of one benchmark run."""
    d = config_to_dict(cfg)
    d.pop("run_name")
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------------------
# Data: the smoke episodes, split exactly like the loop splits them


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
    from omnisat_train.embodiment import load_embodiment_specs
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.mixing import SourceIndex, load_mixture
    from omnisat_train.pretokenize import read_spec_episodes
    from omnisat_train.smoke import SMOKE_SPECS, build_smoke_shards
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


# ---------------------------------------------------------------------------------------------------------------
# Tokenizers, each fit on the same training episodes


def fit_tokenizer(name: str, data: BenchData, bench: BenchConfig) -> tuple[Any, dict[str, Any]]:
    """``(tokenizer, its config as json)`` fit on the training episodes of every embodiment."""
    from omnisat_train.baselines import (
        BEASTConfig,
        BEASTTokenizer,
        BinningConfig,
        BinningTokenizer,
        FASTConfig,
        FASTTokenizer,
    )
    from omnisat_train.baselines.multi import PerEmbodimentTokenizer
    from omnisat_train.tokenizer.config import preset
    from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer

    embs = list(data.specs)
    if name == "omnisat":
        lens = sorted({data.specs[e].chunk_steps for e in embs})
        config = preset(bench.omnisat_preset, chunk_len=lens[0], extra_chunk_lens=tuple(lens[1:]),
                        **dict(bench.omnisat_overrides))  # fmt: skip
        fit_data = [
            EmbodimentData(e, [ep.actions for ep in data.train_episodes(e)], data.specs[e].layout)
            for e in embs
        ]
        tok = OmniSATTokenizer.fit(fit_data, config=config, progress=False)
        return tok, {"preset": bench.omnisat_preset, **config.to_dict()}
    kinds = {
        "fast": (FASTTokenizer, FASTConfig(scale=10.0), False),
        "beast": (BEASTTokenizer, BEASTConfig(), True),
        "binning": (BinningTokenizer, BinningConfig(num_bins=256), True),
    }
    if name not in kinds:
        raise ValueError(f"unknown tokenizer {name!r}; known: {TOKENIZERS}")
    cls, config, shared = kinds[name]
    members = {
        e: cls.fit([ep.actions for ep in data.train_episodes(e)], data.specs[e].layout, config, embodiment=e,
                   chunk_len=data.specs[e].chunk_steps, stride=1)
        for e in embs
    }  # fmt: skip
    return PerEmbodimentTokenizer(members, shared_ids=shared), {
        **dataclasses.asdict(config),
        "shared_ids": shared,
    }


def tokenizer_stats(tok: Any, data: BenchData) -> dict[str, Any]:
    """Per embodiment: action tokens per chunk and per second of motion (the training episodes' keyframe chunks,
    the same the loop logs as ``tokenizer/act_tokens_per_chunk``), the tokenizer's own round-trip MAE on the
    held-back chunks (its floor), and the constant predictor's MAE there."""
    out: dict[str, Any] = {}
    for emb, spec in data.specs.items():
        chunks = data.chunks(emb, data.train_episodes(emb))
        lengths = np.array([len(i) for i in tok.encode(chunks, embodiment=emb)], dtype=np.float64)
        held = data.chunks(emb, data.held_episodes(emb))
        rec = tok.decode(tok.encode(held, embodiment=emb), spec.chunk_steps, embodiment=emb, strict=False)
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


# ---------------------------------------------------------------------------------------------------------------
# One training run per tokenizer


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run_tokenizer(name: str, tok: Any, cfg: RecipeConfig, bench: BenchConfig) -> dict[str, Any]:
    """Train ``cfg`` with ``tok`` through the loop; per-step losses/times and the loop's evaluations."""
    from omnisat_train.training.metrics import read_metrics_jsonl
    from omnisat_train.training.trainer import StepResult, train

    if cfg.run_dir.exists():
        shutil.rmtree(cfg.run_dir)  # the benchmark owns its work dir; a rerun starts fresh
    steps: list[dict[str, float]] = []
    clock = {"train_s": 0.0}

    def on_step(r: StepResult) -> None:
        clock["train_s"] += r.seconds  # training time only: evaluations run after this callback
        if r.applied:
            steps.append({"step": r.step, "loss": r.loss, "seconds": r.seconds, "tokens": r.tokens,
                          "train_s": clock["train_s"]})  # fmt: skip

    load_before = _load_average()
    t0 = time.perf_counter()
    result = train(cfg, action_tokenizer=tok, on_step=on_step)
    wall = time.perf_counter() - t0
    if result.status != "completed":
        raise RuntimeError(f"{name}: the run ended {result.status}: {result.message}")

    rows = read_metrics_jsonl(result.run_dir / "metrics.jsonl")
    by_step = {s["step"]: s for s in steps}
    embs = list(tok.embodiments)
    for r in rows:
        s = by_step.get(r["step"])
        if s is not None and "perf/samples_per_s" in r:
            s["samples"] = r["perf/samples_per_s"] * r["perf/step_s"]
            s["packing_efficiency"] = r["perf/packing_efficiency"]
            for e in embs:
                s[f"act_targets/{e}"] = r.get(f"data/targets/act/{e}", 0.0)
    evals = []
    for r in rows:
        if not any(k.startswith("eval/mae/") for k in r):
            continue
        s = by_step[r["step"]]
        ev = {"step": r["step"], "train_s": s["train_s"], "eval_s": r.get("perf/eval_s")}
        for e in embs:
            for key in ("mae", "invalid_frac", "acc", "loss/act"):
                if f"eval/{key}/{e}" in r:
                    ev[f"{key}/{e}"] = r[f"eval/{key}/{e}"]
        ev["loss"] = r.get("eval/loss/total")
        evals.append(ev)
    start = next((r for r in rows if r["step"] == 0), {})
    return {
        "status": result.status,
        "steps": steps,
        "evals": evals,
        "summary": result.summary,
        "wall_s": wall,
        "load_average_before": load_before,
        "load_average_after": _load_average(),
        "run_dir": str(result.run_dir),
        "checkpoint": str(result.checkpoint) if result.checkpoint else None,
        "loop": f"{train.__module__}.{train.__qualname__}",
        "recipe_hash": recipe_hash(cfg),
        "loop_tokenizer_stats": {k: v for k, v in start.items() if k.startswith("tokenizer/")},
    }


def interleaved_timing(
    tokenizers: dict[str, Any], bench: BenchConfig, work_dir: Path, smoke_dir: Path | None
) -> dict[str, Any]:
    """Step times measured round-robin: every tokenizer's run is set up with the loop's own
    :class:`~omnisat_train.training.trainer.Trainer` (same recipe, its own shards), then each round drives one
    :meth:`~omnisat_train.training.trainer.Trainer.step` per tokenizer, in a rotating order. On a shared machine whose
    load drifts over a sequential benchmark, this is the like-for-like step-time comparison."""
    from accelerate.state import AcceleratorState, GradientState

    from omnisat_train.training.trainer import Trainer

    runs: dict[str, tuple[Any, Any]] = {}
    times: dict[str, list[float]] = {n: [] for n in tokenizers}
    try:
        for name, tok in tokenizers.items():
            cfg = recipe(bench, work_dir, run_name=f"{name}_timing", smoke_dir=smoke_dir)
            if cfg.run_dir.exists():
                shutil.rmtree(cfg.run_dir)
            run = Trainer(cfg, action_tokenizer=tok)
            run.model.train()
            runs[name] = (run, iter(run.loader))
        names = list(runs)
        for r in range(bench.timing_rounds):
            k = r % len(names)
            for name in names[k:] + names[:k]:
                run, batches = runs[name]
                t0 = time.perf_counter()
                micro = [
                    next(batches) for _ in range(run.ga)
                ]  # data loading counts, as in the loop's step time
                run.step(micro)
                times[name].append(time.perf_counter() - t0)
    finally:
        for run, _ in runs.values():
            run.lock.release()
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
    skip = min(bench.timing_warmup, max(0, bench.timing_rounds - 1))
    return {
        "rounds": bench.timing_rounds,
        "warmup_rounds": skip,
        "load_average_end": _load_average(),
        "step_s": times,
        "step_time_median_s": {n: float(np.median(ts[skip:])) for n, ts in times.items() if ts},
    }


def add_interleaved(result: dict[str, Any], timing: dict[str, Any]) -> None:
    """Interleaved medians into the records (``summary["interleaved_*"]``), as ratios to the reference too."""
    result["interleaved_timing"] = timing
    med = timing["step_time_median_s"]
    ref = result["reference"]
    for r in result["records"]:
        s, n = r["summary"], r["tokenizer"]
        if n in med and ref in med:
            s["interleaved_step_s"] = med[n]
            s["interleaved_step_ratio"] = med[n] / med[ref]
            ref_chunks = next(
                x["summary"]["chunks_per_step"] for x in result["records"] if x["tokenizer"] == ref
            )
            if s["chunks_per_step"] and ref_chunks:
                s["interleaved_s_per_chunk"] = med[n] / s["chunks_per_step"]
                s["interleaved_s_per_chunk_ratio"] = s["interleaved_s_per_chunk"] / (med[ref] / ref_chunks)


def load_run_tokenizers(result: dict[str, Any]) -> dict[str, Any]:
    """Each record's action tokenizer, from its run's checkpoint (``pretrained_model/action_tokenizer``)."""
    from omnisat_train.baselines.multi import PerEmbodimentTokenizer
    from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

    out = {}
    for r in result["records"]:
        path = Path(r["checkpoint"]) / "pretrained_model" / "action_tokenizer"
        cls = OmniSATTokenizer if r["tokenizer"] == "omnisat" else PerEmbodimentTokenizer
        tok = cls.from_pretrained(path)
        if tok.content_hash != r["content_hash"]:
            raise ValueError(f"{path}: content hash {tok.content_hash}, the record says {r['content_hash']}")
        out[r["tokenizer"]] = tok
    return out


def n_params(cfg: RecipeConfig, vocab_rows: int) -> dict[str, int]:
    """Parameters of the decoder with ``vocab_rows`` embedding/head rows: total and without embeddings/head."""
    m = cfg.model
    d, f, layers = m.hidden_size, m.intermediate_size, m.num_hidden_layers
    kv = d // m.num_attention_heads * m.num_key_value_heads
    per_layer = d * d * 2 + d * kv * 2 + 3 * d * f + 2 * d
    body = layers * per_layer + d
    return {"non_embedding": body, "total": body + 2 * vocab_rows * d}


# ---------------------------------------------------------------------------------------------------------------
# Summary: medians, ratios, steps to the MAE target


def summarize(name: str, run: dict[str, Any], stats: dict[str, Any], bench: BenchConfig) -> dict[str, Any]:
    steps = run["steps"]
    timed = [s for s in steps if s["step"] > bench.timing_warmup] or steps
    step_s = float(np.median([s["seconds"] for s in timed]))
    embs = list(stats)
    # Action chunks trained per step: action targets are each packet's ids plus its <|action end|>.
    chunks = [
        sum(s.get(f"act_targets/{e}", 0.0) / (stats[e]["action_tokens_per_chunk"] + 1) for e in embs)
        for s in timed
    ]
    s_per_chunk = (
        float(np.median([s["seconds"] / c for s, c in zip(timed, chunks) if c > 0])) if any(chunks) else None
    )
    tokens = float(np.mean([s["tokens"] for s in timed]))
    out: dict[str, Any] = {
        "step_time_median_s": step_s,
        "s_per_chunk_median": s_per_chunk,
        "tokens_per_step": tokens,
        "samples_per_step": float(np.mean([s.get("samples", 0.0) for s in timed])),
        "chunks_per_step": float(np.mean(chunks)),
        "tokens_per_s": float(np.sum([s["tokens"] for s in timed]) / np.sum([s["seconds"] for s in timed])),
        "sample_len_mean": float(np.mean([s["tokens"] / s["samples"] for s in timed if s.get("samples")])),
        "packing_efficiency": float(np.mean([s.get("packing_efficiency", 0.0) for s in timed])),
        "loss_start": steps[0]["loss"],
        "loss_end": steps[-1]["loss"],
        "train_s": steps[-1]["train_s"],
        # Generation dominates an evaluation: a longer action code costs proportionally more decode steps.
        "eval_s_mean": float(np.mean([ev["eval_s"] for ev in run["evals"] if ev.get("eval_s")]))
        if run["evals"]
        else None,
    }
    final = run["evals"][-1] if run["evals"] else {}
    for e in embs:
        target = bench.mae_target_fraction * stats[e]["constant_predictor_mae"]
        hit = next((ev for ev in run["evals"] if ev.get(f"mae/{e}", math.inf) <= target), None)
        out[e] = {
            "mae_target": target,
            "steps_to_target": hit["step"] if hit else None,
            "train_s_to_target": hit["train_s"] if hit else None,
            "final_mae": final.get(f"mae/{e}"),
            "best_mae": min((ev[f"mae/{e}"] for ev in run["evals"] if f"mae/{e}" in ev), default=None),
            "final_invalid_frac": final.get(f"invalid_frac/{e}"),
            "mean_invalid_frac": float(np.mean([ev[f"invalid_frac/{e}"] for ev in run["evals"]
                                                if f"invalid_frac/{e}" in ev])) if run["evals"] else None,
            "final_acc": final.get(f"acc/{e}"),
        }  # fmt: skip
    return out


def add_ratios(records: list[dict[str, Any]]) -> str:
    """Step time and time per chunk as ratios to OmniSAT's (else the first tokenizer's); returns the reference."""
    ref = next((r for r in records if r["tokenizer"] == "omnisat"), records[0])
    for r in records:
        s, q = r["summary"], ref["summary"]
        s["step_time_ratio"] = s["step_time_median_s"] / q["step_time_median_s"]
        s["s_per_chunk_ratio"] = (
            s["s_per_chunk_median"] / q["s_per_chunk_median"]
            if s["s_per_chunk_median"] and q["s_per_chunk_median"]
            else None
        )
    return ref["tokenizer"]


def paper_targets(records: list[dict[str, Any]], embodiments: Sequence[str]) -> list[dict[str, Any]]:
    """Issue 7's targets, checked on this run: OmniSAT's step time (and time per chunk) <= 0.92x FAST's and
    <= 0.87x BEAST's, its invalid-packet fraction the lowest, and the fewest steps to the MAE target."""
    by = {r["tokenizer"]: r["summary"] for r in records}
    if "omnisat" not in by:
        return []
    o = by["omnisat"]
    out = []
    for other, limit in (("fast", 0.92), ("beast", 0.87)):
        if other in by:
            keys = [
                "step_time_median_s",
                "s_per_chunk_median",
                "interleaved_step_s",
                "interleaved_s_per_chunk",
            ]
            for key in [k for k in keys if k in o]:
                if o[key] and by[other][key]:
                    ratio = o[key] / by[other][key]
                    out.append(
                        {
                            "target": f"omnisat {key} <= {limit} x {other}",
                            "value": ratio,
                            "met": ratio <= limit,
                        }
                    )
    for e in embodiments:
        inv = {n: s[e]["mean_invalid_frac"] for n, s in by.items() if s[e]["mean_invalid_frac"] is not None}
        if inv:
            best = min(inv.values())
            tie = sum(v == best for v in inv.values()) > 1
            out.append({"target": f"omnisat lowest invalid-packet fraction ({e})", "value": inv.get("omnisat"),
                        "met": "tie" if tie and inv.get("omnisat") == best else inv.get("omnisat") == best,
                        "all": inv})  # fmt: skip
        hit = {n: s[e]["steps_to_target"] for n, s in by.items()}
        reached = [v for v in hit.values() if v is not None]
        met = (
            (hit.get("omnisat") is not None and hit["omnisat"] == min(reached))
            if reached
            else "none reached it"
        )
        out.append({"target": f"omnisat fewest steps to the MAE target ({e})", "value": hit.get("omnisat"),
                    "met": met, "all": hit})  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------------------------
# Outputs


def _fmt(x: Any, spec: str = ".3g") -> str:
    if x is None:
        return "–"
    return format(x, spec) if isinstance(x, float) else str(x)


def markdown(result: dict[str, Any]) -> str:
    recs, embs = result["records"], result["embodiments"]
    ref = result["reference"]
    m = result["model"]
    totals = ", ".join(f"{r['tokenizer']} {r['params']['total'] / 1e6:.2f} M" for r in recs)
    lines = [
        f"# AR efficiency ({result['mode']}): the training loop with each action tokenizer",
        "",
        f"`python -m benchmarks.ar_efficiency{'' if result['mode'] == 'full' else ' --mode ' + result['mode']}"
        f"{' --structured' if result['bench'].get('structured') else ''}` "
        f"on {result['machine']['device']} ({result['machine']['cpus']} CPUs, load average "
        f"{result['machine']['load_average_start']} at start); total {result['total_s']:.0f} s.",
        "",
        f"Model: random Emu3 decoder, hidden {m['hidden_size']}, {m['num_hidden_layers']} layers, "
        f"{m['num_attention_heads']} heads ({m['num_key_value_heads']} KV), MLP {m['intermediate_size']}: "
        f"{result['params_non_embedding'] / 1e6:.2f} M parameters without embeddings/head "
        f"({totals} in total). "
        f"Rows of {result['recipe']['data']['seq_len']} tokens, {result['recipe']['train']['global_batch_size']} "
        f"rows per step, {result['recipe']['train']['max_steps']} steps, evaluation every "
        f"{result['recipe']['eval']['every_steps']} steps on {result['recipe']['eval']['holdout_episodes']} "
        "held-back episodes per embodiment. Data: bundled real episodes (data/smoke): robot = Bridge WidowX, 1 s "
        "chunks of 5 steps + one 64x64 camera view (256 VQ tokens); human = MediaPipe hand, 1 s chunks of 30 steps "
        "x 60 values, no frames.",
        "",
        f"Ratios are to {ref} in the same run. `s/chunk` = step time / action chunks trained per step (the paper's "
        "time per batch of samples). `step s` is the median of each tokenizer's own run (the runs are sequential, so "
        "a shared machine's drifting load leaks into it); `interleaved` = medians of "
        f"{result.get('interleaved_timing', {}).get('rounds', 0)} round-robin rounds of one loop step per "
        "tokenizer (same load for all: the like-for-like ratio). MAE in original units (m / rad / gripper for robot, ≈ m for human) on the "
        "held-back episodes via generation + relaxed decode"
        + (
            " (structured: packets generated under each tokenizer's packet grammar, so every packet decodes strictly "
            "and `invalid` is 0 by construction)"
            if result["bench"].get("structured")
            else ""
        )
        + f"; `target` = {result['bench']['mae_target_fraction']} x the constant predictor's MAE.",
        "",
        "## Tokens and time",
        "",
        "| tokenizer | vocab | "
        + " | ".join(f"act tok/chunk {e} | act tok/s {e}" for e in embs)
        + " | sample len | tokens/step | chunks/step | step s | step ×ref | s/chunk ×ref | interleaved step ×ref"
        " | interleaved s/chunk ×ref | tokens/s | eval s | loss start → end |",
        "|---" * (2 + 2 * len(embs) + 11) + "|",
    ]
    for r in recs:
        s, t = r["summary"], r["tokenizer_stats"]
        cells = [r["tokenizer"], str(r["vocab_size"])]
        cells += [x for e in embs for x in (_fmt(t[e]["action_tokens_per_chunk"], ".1f"),
                                             _fmt(t[e]["action_tokens_per_s"], ".1f"))]  # fmt: skip
        cells += [_fmt(s["sample_len_mean"], ".0f"), _fmt(s["tokens_per_step"], ".0f"), _fmt(s["chunks_per_step"], ".1f"),
                  _fmt(s["step_time_median_s"], ".3f"), _fmt(s["step_time_ratio"], ".2f"), _fmt(s["s_per_chunk_ratio"], ".2f"),
                  _fmt(s.get("interleaved_step_ratio"), ".2f"), _fmt(s.get("interleaved_s_per_chunk_ratio"), ".2f"),
                  _fmt(s["tokens_per_s"], ",.0f"), _fmt(s["eval_s_mean"], ".0f"),
                  f"{s['loss_start']:.2f} → {s['loss_end']:.2f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Decoded actions on held-back episodes", ""]
    head = ["tokenizer"]
    for e in embs:
        head += [f"{e} MAE final", f"{e} best", f"{e} floor", f"{e} invalid", f"{e} steps to target"]
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in recs:
        cells = [r["tokenizer"]]
        for e in embs:
            s, t = r["summary"][e], r["tokenizer_stats"][e]
            cells += [_fmt(s["final_mae"], ".4f"), _fmt(s["best_mae"], ".4f"), _fmt(t["roundtrip_mae"], ".4f"),
                      _fmt(s["mean_invalid_frac"], ".2f"),
                      _fmt(s["steps_to_target"]) + ("" if s["steps_to_target"] else f" (> {r['summary_steps']})")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Targets: " + ", ".join(f"{e} {recs[0]['summary'][e]['mae_target']:.4g}" for e in embs)
              + "; constant predictor: "
              + ", ".join(f"{e} {recs[0]['tokenizer_stats'][e]['constant_predictor_mae']:.4g}" for e in embs)
              + ". `floor` = the tokenizer's own encode→decode MAE on the same chunks; `invalid` = mean fraction of "
              "generated packets the relaxed decode had to repair, over all evaluations. `eval s` = seconds per "
              "evaluation (teacher forcing + generating every held-back chunk's packet)."]  # fmt: skip
    if result.get("paper_targets"):
        lines += ["", "## The paper's targets on this run", "", "| target | ours | met |", "|---|---|---|"]
        for t in result["paper_targets"]:
            shown = t.get("all", t["value"])
            if isinstance(shown, dict):
                shown = ", ".join(f"{k} {_fmt(v, '.3g')}" for k, v in shown.items())
            lines.append(
                f"| {t['target']} | {_fmt(shown, '.3f')} | {t['met'] if isinstance(t['met'], str) else 'yes' if t['met'] else 'no'} |"
            )
    if result.get("plots"):
        lines += ["", "Curves: " + ", ".join(f"`{p}`" for p in result["plots"])]
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], out_dir: Path, stem: str) -> list[str]:
    """``<stem>_mae_vs_{step,wall}.png`` (a panel per embodiment, a line per tokenizer) and ``<stem>_loss.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    embs = result["embodiments"]
    paths = []

    def save(fig: Any, title: str, name: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)
        paths.append(name)

    for xkey, xlabel, suffix in (
        ("step", "optimizer step", "step"),
        ("train_s", "training wall time (s)", "wall"),
    ):
        fig, axes = plt.subplots(1, len(embs), figsize=(5.2 * len(embs), 4), squeeze=False)
        for ax, e in zip(axes[0], embs):
            for r in result["records"]:
                pts = [(ev[xkey], ev[f"mae/{e}"]) for ev in r["evals"] if f"mae/{e}" in ev]
                if pts:
                    xs, ys = zip(*pts)
                    ax.plot(xs, ys, marker="o", ms=3, label=r["tokenizer"])
            ax.axhline(
                result["records"][0]["summary"][e]["mae_target"], color="gray", ls="--", lw=1, label="target"
            )
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(f"decoded-action MAE ({e}, original units)")
            ax.set_title(f"{e}: held-back episodes")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        save(fig, f"AR efficiency ({result['mode']}): MAE vs {xlabel}", f"{stem}_mae_vs_{suffix}.png")

    # Training loss (the loop's step-global L) against steps and training wall time.
    fig, axes = plt.subplots(1, 2, figsize=(10.4, 4))
    for ax, (xkey, xlabel) in zip(axes, (("step", "optimizer step"), ("train_s", "training wall time (s)"))):
        for r in result["records"]:
            ax.plot(
                [s[xkey] for s in r["steps"]], [s["loss"] for s in r["steps"]], lw=1, label=r["tokenizer"]
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("training loss")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, f"AR efficiency ({result['mode']}): training loss", f"{stem}_loss.png")
    return paths


def render(json_path: Path) -> dict[str, Any]:
    """Rewrite the table, the target checks and the plots of a results JSON (no training)."""
    result = json.loads(json_path.read_text())
    stem, out_dir = json_path.stem, json_path.parent
    result["paper_targets"] = paper_targets(result["records"], result["embodiments"])
    result["plots"] = plot(result, out_dir, stem)
    _atomic_write(json_path, json.dumps(result, indent=1) + "\n")
    _atomic_write(out_dir / f"{stem}.md", markdown(result))
    return result


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------------------
# The run


def run_benchmark(
    bench: BenchConfig, *, out_dir: Path, work_dir: Path, stem: str, smoke_dir: Path | None = None
) -> dict[str, Any]:
    """Fit, train and evaluate every tokenizer of ``bench``; write ``<stem>.json`` / ``.md`` / ``_mae_vs_*.png``."""
    import torch

    t_start = time.perf_counter()
    load_start = _load_average()
    code = _git_state()  # at the start: what this process imported (others may commit while it runs)
    smoke_dir = smoke_dir or work_dir / "smoke"
    data = load_data(smoke_dir, bench.holdout_episodes)
    records = []
    fitted: dict[str, Any] = {}
    for name in bench.tokenizers:
        t0 = time.perf_counter()
        tok, tok_config = fit_tokenizer(name, data, bench)
        fitted[name] = tok
        fit_s = time.perf_counter() - t0
        stats = tokenizer_stats(tok, data)
        cfg = recipe(bench, work_dir, run_name=name, smoke_dir=smoke_dir)
        print(f"[ar_efficiency] {name}: fit in {fit_s:.1f} s, vocab {tok.vocab_size}, "
              + ", ".join(f"{e} {s['action_tokens_per_chunk']:.1f} tokens/chunk" for e, s in stats.items()), flush=True)  # fmt: skip
        run = run_tokenizer(name, tok, cfg, bench)
        rec = {
            "tokenizer": name,
            "tokenizer_config": tok_config,
            "content_hash": tok.content_hash,
            "vocab_size": int(tok.vocab_size),
            "fit_s": fit_s,
            "clipped_chunks": dict(getattr(tok, "clipped_chunks", {})),
            "tokenizer_stats": stats,
            "params": n_params(cfg, _vocab_rows(run)),
            **run,
        }
        rec["summary"] = summarize(name, run, stats, bench)
        rec["summary_steps"] = bench.steps
        records.append(rec)
        s = rec["summary"]
        print(f"[ar_efficiency] {name}: step {s['step_time_median_s']:.3f} s (median), {s['tokens_per_s']:,.0f} tokens/s, "
              + ", ".join(f"{e} MAE {s[e]['final_mae']}" for e in stats) + f", run {run['wall_s']:.0f} s", flush=True)  # fmt: skip
    reference = add_ratios(records)
    cfg0 = recipe(bench, work_dir, run_name=records[0]["tokenizer"], smoke_dir=smoke_dir)
    result = {
        "benchmark": "ar_efficiency",
        "schema_version": SCHEMA_VERSION,
        "mode": bench.name,
        "bench": {k: v for k, v in dataclasses.asdict(bench).items() if k != "model"},
        "model": dataclasses.asdict(bench.model),
        "params_non_embedding": n_params(cfg0, 0)["non_embedding"],
        "recipe": config_to_dict(cfg0),
        "embodiments": list(data.specs),
        "held_episodes": data.held,
        "train_episodes": {e: [ep.episode_id for ep in data.train_episodes(e)] for e in data.specs},
        "reference": reference,
        "records": records,
        "code": code,
        "machine": {
            "device": "cuda:" + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu",
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "load_average_start": load_start,
            "load_average_end": _load_average(),
        },
        "total_s": time.perf_counter() - t_start,
    }
    if bench.timing_rounds and len(fitted) > 1:
        add_interleaved(result, interleaved_timing(fitted, bench, work_dir, smoke_dir))
    result["total_s"] = time.perf_counter() - t_start
    result["paper_targets"] = paper_targets(records, result["embodiments"])
    out_dir.mkdir(parents=True, exist_ok=True)
    result["plots"] = plot(result, out_dir, stem)
    _atomic_write(out_dir / f"{stem}.json", json.dumps(result, indent=1) + "\n")
    _atomic_write(out_dir / f"{stem}.md", markdown(result))
    return result


def _git_state() -> dict[str, Any]:
    """The commit measured, and which tracked files differed from it (other engineers' work in progress)."""
    import subprocess

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout.rstrip(
                "\n"
            )
        except (OSError, subprocess.CalledProcessError):
            return ""

    dirty = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    return {"commit": git("rev-parse", "HEAD").strip(), "modified": dirty}


def _vocab_rows(run: dict[str, Any]) -> int:
    """Embedding rows of the trained model, read from the checkpoint's action vocab."""
    ckpt = run.get("checkpoint")
    if ckpt:
        vocab = json.loads((Path(ckpt) / "pretrained_model" / "action_vocab.json").read_text())
        return int(vocab["vocab_size"])
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=sorted(MODES), default="full")
    p.add_argument("--quick", action="store_true", help="same as --mode quick (< 5 min on 2 cores)")
    p.add_argument(
        "--smoke-test", action="store_true", help="same as --mode smoke_test (2 tokenizers x 2 steps)"
    )
    p.add_argument("--tokenizers", help=f"comma-separated subset of {','.join(TOKENIZERS)}")
    p.add_argument("--steps", type=int, help="optimizer steps per tokenizer (overrides the mode's)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where the json / md / png go")
    p.add_argument(
        "--work-dir", type=Path, default=Path("runs/ar_efficiency"), help="smoke shards and run dirs"
    )
    p.add_argument("--render", type=Path, help="rewrite the .md and .png of this results JSON, then exit")
    p.add_argument(
        "--add-timing",
        type=Path,
        help="run the round-robin timing for this results JSON's runs, then render it",
    )
    p.add_argument("--timing-rounds", type=int, help="round-robin timing rounds (overrides the mode's)")
    p.add_argument("--structured", action="store_true",
                   help="evaluate under each tokenizer's packet grammar; results are ar_efficiency[_<mode>]_structured.*")  # fmt: skip
    p.add_argument("--smoke-dir", type=Path, help="smoke build to (re)use (default: <work-dir>/<mode>/smoke)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads, 0 = torch's default (default: 1; gpu mode: 0). The tiny decoder's generation is "
        "per-op overhead: on the shared 2-core machine at load 12, 2 OpenMP threads made it 44x slower (333 vs 7.6 ms "
        "per token)",
    )
    args = p.parse_args(argv)
    import torch

    threads = torch.get_num_threads()
    wanted = args.threads if args.threads is not None else (0 if args.mode == "gpu" else 1)
    if wanted:
        torch.set_num_threads(wanted)
    try:
        return _run(args, p)
    finally:
        torch.set_num_threads(threads)  # a caller's process (a test) keeps its own setting


def _run(args: argparse.Namespace, p: argparse.ArgumentParser) -> int:
    if args.render:
        result = render(args.render)
        print(markdown(result))
        return 0
    if args.add_timing:
        result = json.loads(args.add_timing.read_text())
        b = {
            k: v for k, v in result["bench"].items() if k in {f.name for f in dataclasses.fields(BenchConfig)}
        }
        b["tokenizers"] = tuple(b["tokenizers"])
        b["omnisat_overrides"] = tuple(tuple(x) for x in b["omnisat_overrides"])
        if args.timing_rounds is not None:
            b["timing_rounds"] = args.timing_rounds
        bench = BenchConfig(model=ModelConfig(**result["model"]), **b)
        work_dir = Path(result["recipe"]["output_dir"]).parent
        timing = interleaved_timing(
            load_run_tokenizers(result), bench, work_dir, Path(result["recipe"]["data"]["shard_dir"])
        )
        add_interleaved(result, timing)
        _atomic_write(args.add_timing, json.dumps(result, indent=1) + "\n")
        print(markdown(render(args.add_timing)))
        return 0
    mode = "quick" if args.quick else "smoke_test" if args.smoke_test else args.mode
    bench = MODES[mode]
    if args.tokenizers:
        names = tuple(t.strip() for t in args.tokenizers.split(",") if t.strip())
        unknown = set(names) - set(TOKENIZERS)
        if unknown:
            p.error(f"unknown tokenizers {sorted(unknown)}; known: {','.join(TOKENIZERS)}")
        bench = dataclasses.replace(bench, tokenizers=names)
    if args.steps:
        bench = dataclasses.replace(bench, steps=args.steps, eval_every=min(bench.eval_every, args.steps))
    if args.timing_rounds is not None:
        bench = dataclasses.replace(bench, timing_rounds=args.timing_rounds)
    if args.structured:
        bench = dataclasses.replace(bench, structured=True)
    stem = ("ar_efficiency" if mode == "full" else f"ar_efficiency_{mode}") + (
        "_structured" if args.structured else ""
    )
    work_dir = args.work_dir / (mode + ("_structured" if args.structured else ""))
    result = run_benchmark(bench, out_dir=args.out, work_dir=work_dir, stem=stem, smoke_dir=args.smoke_dir)
    print(markdown(result))
    print(
        f"[ar_efficiency] wrote {args.out / stem}.json/.md and {', '.join(result['plots'])} in {result['total_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
