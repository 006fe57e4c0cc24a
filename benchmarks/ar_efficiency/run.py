"""The runs: every tokenizer trained through the loop's own :func:`~omnisat_train.training.trainer.train`, then the
round-robin timing through :meth:`~omnisat_train.training.trainer.Trainer.step`."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.ar_efficiency.config import SCHEMA_VERSION, BenchConfig, recipe, recipe_hash
from benchmarks.ar_efficiency.data import fit_tokenizer, load_data, tokenizer_stats
from benchmarks.ar_efficiency.report import write
from benchmarks.ar_efficiency.summary import add_interleaved, add_ratios, summarize
from benchmarks.common import RunInfo, load_average
from omnisat_train.training.config import RecipeConfig, config_to_dict


def run_benchmark(
    bench: BenchConfig, *, out_dir: Path, work_dir: Path, stem: str, smoke_dir: Path | None = None
) -> dict[str, Any]:
    """Fit, train and evaluate every tokenizer of ``bench``; write ``<stem>.json`` / ``.md`` / ``_mae_vs_*.png``."""
    import torch

    t_start = time.perf_counter()
    info = RunInfo.start()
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
    meta = info.metadata()
    device = "cuda:" + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    meta["machine"] = {"device": device, "torch_threads": torch.get_num_threads(), **meta["machine"]}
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
        **meta,
        "total_s": time.perf_counter() - t_start,
    }
    if bench.timing_rounds and len(fitted) > 1:
        add_interleaved(result, interleaved_timing(fitted, bench, work_dir, smoke_dir))
    result["total_s"] = time.perf_counter() - t_start
    return write(result, out_dir, stem)


def run_tokenizer(name: str, tok: Any, cfg: RecipeConfig, bench: BenchConfig) -> dict[str, Any]:
    """Train ``cfg`` with ``tok`` through the loop; per-step losses/times and the loop's evaluations."""
    from omnisat_train.smoke.prepare import with_smoke_data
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

    load_before = load_average()
    t0 = time.perf_counter()
    # The smoke episodes pretokenized with this tokenizer (the first run builds them): part of the run's wall time.
    result = train(with_smoke_data(cfg, action_tokenizer=tok), action_tokenizer=tok, on_step=on_step)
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
        "load_average_after": load_average(),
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

    from omnisat_train.smoke.prepare import with_smoke_data
    from omnisat_train.training.trainer import Trainer

    runs: dict[str, tuple[Any, Any]] = {}
    times: dict[str, list[float]] = {n: [] for n in tokenizers}
    try:
        for name, tok in tokenizers.items():
            cfg = recipe(bench, work_dir, run_name=f"{name}_timing", smoke_dir=smoke_dir)
            if cfg.run_dir.exists():
                shutil.rmtree(cfg.run_dir)
            run = Trainer(with_smoke_data(cfg, action_tokenizer=tok), action_tokenizer=tok)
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
        "load_average_end": load_average(),
        "step_s": times,
        "step_time_median_s": {n: float(np.median(ts[skip:])) for n, ts in times.items() if ts},
    }


def n_params(cfg: RecipeConfig, vocab_rows: int) -> dict[str, int]:
    """Parameters of the decoder with ``vocab_rows`` embedding/head rows: total and without embeddings/head."""
    m = cfg.model
    d, f, layers = m.hidden_size, m.intermediate_size, m.num_hidden_layers
    kv = d // m.num_attention_heads * m.num_key_value_heads
    per_layer = d * d * 2 + d * kv * 2 + 3 * d * f + 2 * d
    body = layers * per_layer + d
    return {"non_embedding": body, "total": body + 2 * vocab_rows * d}


def _vocab_rows(run: dict[str, Any]) -> int:
    """Embedding rows of the trained model, read from the checkpoint's action vocab."""
    ckpt = run.get("checkpoint")
    if ckpt:
        vocab = json.loads((Path(ckpt) / "pretrained_model" / "action_vocab.json").read_text())
        return int(vocab["vocab_size"])
    return 0
