"""Closed-loop Meta-World benchmark: the same demos, model, loop and budget for every action tokenizer.

    python -m benchmarks.closed_loop                       # full CPU run (see --help for the budget knobs)
    python -m benchmarks.closed_loop --quick               # plumbing only: a few steps, 2 episodes
    python -m benchmarks.closed_loop --recipe metaworld_gpu --device cuda --demos 200 --steps 3000 --every 1000

For each tokenizer (and seed): build the shards (cached under ``--work``), train the ``metaworld_cpu`` recipe for
``--steps`` with a checkpoint every ``--every`` steps, run every checkpoint in closed loop on ``--eval-episodes``
unseen seeded layouts per task; plus the calibration baseline (an MLP behaviour-cloning policy on the same
observations, ``bc.py``). Writes ``closed_loop.{json,md}`` and ``closed_loop_success.png`` (success vs training
wall-clock per task and tokenizer) to ``--out``, and each checkpoint's rollout GIFs to
``--out/<name>_videos/<tokenizer>`` (``.../<tokenizer>/seed<k>`` with several seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, RunInfo, pyplot, save_figure, write_results
from omnisat_train.sim.metaworld import EXPERT_AIMS
from omnisat_train.sim.pipeline import SimDataConfig


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.closed_loop", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="a few steps and 2 episodes: checks the plumbing only")
    p.add_argument("--tokenizers", default="omnisat,omnisat_paper,fast,beast,binning")
    p.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    p.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3")
    p.add_argument("--demos", type=int, default=SimDataConfig.episodes_per_task, help="expert episodes per task")
    p.add_argument("--steps", type=int, default=1500, help="optimizer steps per run")
    p.add_argument("--every", type=int, default=500, help="checkpoint (and closed-loop eval) every N steps")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--execute-steps", type=int, default=8)
    p.add_argument("--no-images", action="store_true", help="state-only observations (what vision adds)")
    p.add_argument("--state-bins", type=int, default=SimDataConfig.state_bins, help="bins per state dimension")
    p.add_argument("--state-digits", action="store_true",
                   help="the state as digits (~4 tokens per dimension, pi0-FAST's way) instead of one state token each")
    p.add_argument("--state-jitter", type=int, default=None,
                   help="move each training state token up to this many bins (data.state_jitter; 0: off; "
                        "default: the recipe's, 0 without state tokens)")
    p.add_argument("--tail-steps", type=int, default=None,
                   help="expert steps recorded past each demonstration's first success (default: the chunk length)")
    p.add_argument("--expert-aim", default=SimDataConfig.expert_aim, choices=EXPERT_AIMS,
                   help="where the experts steer on reach: the hand (Meta-World's experts) or the fingertips, "
                        "where success is measured")
    p.add_argument("--demo-workers", type=int, default=None,
                   help="processes recording the demonstrations (default: the CPUs, at most 8; 1 with --quick)")
    p.add_argument("--recipe", default="metaworld_cpu", help="training recipe (metaworld_gpu on one GPU)")
    p.add_argument("--device", default="cpu", help="where the closed-loop policy runs (cuda with metaworld_gpu)")
    p.add_argument("--no-bc", action="store_true", help="skip the MLP behaviour-cloning baseline")
    p.add_argument("--diagnose-episodes", type=int, default=5,
                   help="unseen expert episodes per task for the open-loop error of each final policy (0: off)")
    p.add_argument("--work", default=None, help="cache of demos / shards / runs (default runs/closed_loop)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--name", default=None, help="result file stem (default closed_loop, closed_loop_quick)")
    return p.parse_args(argv)


def _cell_key(tok: str, seed: int, a: argparse.Namespace, data_cfg: SimDataConfig, loop_cfg: Any) -> str:
    """``<tokenizer>_seed<seed>_<steps>_every<every>_<digest>``: the digest covers the recipe, the data config, the
    closed loop and the device, so a cell is never reused for a run that would train or evaluate differently."""
    from omnisat_train.training.registry import get_config

    parts = {"recipe": dataclasses.asdict(get_config(a.recipe)), "data": dataclasses.asdict(data_cfg),
             "loop": dataclasses.asdict(loop_cfg), "quick": a.quick, "device": a.device,
             "state_jitter": a.state_jitter}  # fmt: skip
    digest = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{tok}_seed{seed}_{a.steps}_every{a.every}_{digest}"


def _table(cells: list[Any], bc: dict[str, float] | None, tasks: list[str]) -> str:
    head = "| policy | seed | steps | train s | " + " | ".join(tasks) + " | mean | tokens/chunk | ms/chunk |"
    rows = [head, "|" + "---|" * (len(tasks) + 7)]
    for c in cells:
        for step, secs, succ, det in zip(c.steps, c.train_seconds, c.success, c.details):
            ms = np.mean([t["chunk_latency_ms_per_chunk"] for t in det["tasks"].values()])
            rows.append(f"| {c.tokenizer} | {c.seed} | {step} | {secs:.0f} | "
                        + " | ".join(f"{succ[t]:.2f}" for t in tasks)
                        + f" | {np.mean(list(succ.values())):.2f} | {c.tokens_per_chunk:.1f} | {ms:.1f} |")  # fmt: skip
    if bc is not None:
        rows.append("| MLP BC (calibration) | 0 | - | - | " + " | ".join(f"{bc[t]:.2f}" for t in tasks)
                    + f" | {np.mean([bc[t] for t in tasks]):.2f} | - | - |")  # fmt: skip
    return "\n".join(rows)


def seed_summary(cells: list[Any], tasks: list[str]) -> list[dict[str, Any]]:
    """Per tokenizer trained with more than one seed, per checkpoint step they share: each task's mean success over
    the seeds with its range, and the mean training seconds (``seed_summary`` in the JSON, a table in the md)."""
    by_tok: dict[str, list[Any]] = {}
    for c in cells:
        by_tok.setdefault(c.tokenizer, []).append(c)
    out = []
    for tok, cs in by_tok.items():
        if len(cs) < 2:
            continue
        for step in sorted(set.intersection(*(set(c.steps) for c in cs))):
            at = [c.steps.index(step) for c in cs]
            succ = {t: [c.success[i][t] for c, i in zip(cs, at)] for t in tasks}
            out.append({"tokenizer": tok, "step": step, "seeds": [c.seed for c in cs],
                        "train_seconds": float(np.mean([c.train_seconds[i] for c, i in zip(cs, at)])),
                        "mean": {t: float(np.mean(v)) for t, v in succ.items()},
                        "min": {t: float(min(v)) for t, v in succ.items()},
                        "max": {t: float(max(v)) for t, v in succ.items()}})  # fmt: skip
    return out


def _seed_table(summary: list[dict[str, Any]], tasks: list[str]) -> str:
    if not summary:
        return ""
    rows = ["", "", "Over training seeds: mean success per task (lowest - highest seed), mean training seconds:", "",
            "| policy | seeds | steps | train s | " + " | ".join(tasks) + " | mean |", "|" + "---|" * (len(tasks) + 5)]
    for r in summary:
        rows.append(f"| {r['tokenizer']} | {len(r['seeds'])} | {r['step']} | {r['train_seconds']:.0f} | "
                    + " | ".join(f"{r['mean'][t]:.2f} ({r['min'][t]:.2f}-{r['max'][t]:.2f})" for t in tasks)
                    + f" | {np.mean(list(r['mean'].values())):.2f} |")  # fmt: skip
    return "\n".join(rows)


def _diagnose(a: argparse.Namespace, cells: list[Any], work: Path, data_cfg: Any, bc: Any,
              tasks: list[str]) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, dict[str, float]]]]:  # fmt: skip
    """Open-loop chunk error on unseen expert episodes (each final token policy, the BC baseline, a constant),
    and the same on training demonstrations (``... (train)`` rows: a low train / high unseen error is
    memorization); and the tails of the unseen chunk errors per policy (``error_tails``)."""
    from benchmarks.closed_loop.diagnose import (
        constant_mae,
        error_tails,
        open_loop_errors,
        training_episodes,
        validation_episodes,
    )
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.policy import Policy
    from omnisat_train.sim.demos import CAMERA_KEY, EMBODIMENT
    from omnisat_train.sim.pipeline import embodiment_spec

    eps = validation_episodes(tasks, a.diagnose_episodes, image_size=data_cfg.image_size, camera=data_cfg.camera,
                              tail_steps=data_cfg.demo_tail_steps,  # the same windows as the training demos
                              expert_aim=data_cfg.expert_aim)  # fmt: skip
    train = [e for e in read_spec_episodes(embodiment_spec(work / "demos", data_cfg)) if isinstance(e, Episode)]
    seen = training_episodes(train, tasks, a.diagnose_episodes)
    kw = {"embodiment": EMBODIMENT, "view": CAMERA_KEY.format(data_cfg.camera), "horizon": data_cfg.chunk_steps,
          "stride": data_cfg.keyframe_stride_steps, "use_images": data_cfg.use_images}  # fmt: skip
    out, tails = {}, {}

    def measure(name: str, policy: Any) -> None:
        unseen = open_loop_errors(policy, eps, **kw)
        out[name] = {t: float(np.mean(e)) for t, e in unseen.items()}
        out[f"{name} (train)"] = {t: float(np.mean(e)) for t, e in open_loop_errors(policy, seen, **kw).items()}
        tails[name] = error_tails(unseen)

    for c in cells:
        if c.steps:
            measure(f"{c.tokenizer} s{c.seed}", Policy.from_pretrained(c.last_checkpoint(work), device=a.device))
    if bc is not None:
        measure("MLP BC", bc)
    out["constant (median action)"] = constant_mae(np.concatenate([e.actions for e in train]), eps,
                                                   horizon=kw["horizon"], stride=kw["stride"])  # fmt: skip
    return out, tails


def _mae_table(mae: dict[str, dict[str, float]], tasks: list[str]) -> str:
    rows = ["", "", "Open-loop chunk MAE on unseen expert episodes, and on training demonstrations (train); "
            "action units, lower is better:", "",
            "| policy | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]  # fmt: skip
    rows += [f"| {name} | " + " | ".join(f"{m[t]:.3f}" for t in tasks) + " |" for name, m in mae.items()]
    return "\n".join(rows)


def _tails_table(tails: dict[str, dict[str, dict[str, float]]], tasks: list[str]) -> str:
    from benchmarks.closed_loop.diagnose import GROSS_ERROR

    rows = ["", "", f"Tails of the unseen chunk errors: 90th / 99th percentile, share of chunks with error > {GROSS_ERROR}"
            " (one such chunk can end a rollout):", "",
            "| policy | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]  # fmt: skip
    rows += [f"| {name} | " + " | ".join(f"{m[t]['p90']:.3f} / {m[t]['p99']:.3f} / {m[t]['gross']:.3f}" for t in tasks)
             + " |" for name, m in tails.items()]  # fmt: skip
    return "\n".join(rows)


def _failures_table(cells: list[Any], tasks: list[str]) -> str:
    """For each policy's last checkpoint: its failed episodes per task, the median smallest success distance they
    reached and the median distance they ended at (metres; Meta-World's ``obj_to_target``)."""
    rows = ["", "", "Failed episodes of the last checkpoint: how many, the median closest approach of the success "
            "distance (metres; reach and push succeed within 0.05, pick-place within 0.07) and where they ended:", "",
            "| policy | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]  # fmt: skip
    for c in cells:
        if not c.details:
            continue
        cols = []
        for t in tasks:
            r = c.details[-1]["tasks"][t]
            failed = [(m, f) for m, f, ok in zip(r.get("closest", []), r.get("final", []), r["successes"]) if not ok]
            cols.append(f"{len(failed)}: {np.median([m for m, _ in failed]):.3f} / {np.median([f for _, f in failed]):.3f}"
                        if failed else f"{sum(not ok for ok in r['successes'])}")  # fmt: skip
        rows.append(f"| {c.tokenizer} s{c.seed} | " + " | ".join(cols) + " |")
    return "\n".join(rows)


def _plot(cells: list[Any], tasks: list[str], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for c in cells:
            ax.plot(c.train_seconds, [s[task] for s in c.success], marker="o", label=f"{c.tokenizer} s{c.seed}")
        ax.set_title(task)
        ax.set_xlabel("training wall-clock (s)")
        ax.set_ylim(-0.05, 1.05)
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    from benchmarks.closed_loop.bc import BCPolicy
    from benchmarks.closed_loop.run import CellResult, run_cell
    from omnisat_train.atomic import atomic_write_json
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.sim.closed_loop import ClosedLoopConfig, EnvPool, evaluate_closed_loop
    from omnisat_train.sim.demos import CAMERA_KEY, EMBODIMENT, default_workers
    from omnisat_train.sim.pipeline import build_sim_data, embodiment_spec
    from omnisat_train.training.registry import get_config

    a = _args(argv)
    info = RunInfo.start()
    tasks = a.tasks.split(",")
    if a.quick:
        a.demos, a.steps, a.every, a.eval_episodes = min(a.demos, 3), min(a.steps, 2), min(a.every, 2), 2
        a.diagnose_episodes = min(a.diagnose_episodes, 1)
    work = Path(a.work or (tempfile.mkdtemp(prefix="closed_loop_") if a.quick else "runs/closed_loop"))
    out = Path(a.out)
    data_cfg = SimDataConfig(tasks=tuple(tasks), episodes_per_task=a.demos, use_images=not a.no_images,
                             state_bins=a.state_bins, state_tokens=not a.state_digits, tail_steps=a.tail_steps,
                             expert_aim=a.expert_aim,
                             vq_epochs=1 if a.quick else SimDataConfig.vq_epochs)  # fmt: skip
    if a.state_jitter is None:  # state digits (or no state) have no bins to move
        a.state_jitter = get_config(a.recipe).data.state_jitter if data_cfg.state_token_bins else 0
    loop_cfg = ClosedLoopConfig(tasks=tuple(tasks), episodes=a.eval_episodes, execute_steps=a.execute_steps,
                                max_steps=40 if a.quick else ClosedLoopConfig.max_steps,
                                videos_per_task=1 if a.quick else 2)  # fmt: skip
    if a.demo_workers is None:  # a few quick demos are faster in-process than spawning workers
        a.demo_workers = 1 if a.quick else default_workers()
    name = a.name or ("closed_loop_quick" if a.quick else "closed_loop")
    videos = out / f"{name}_videos"
    cells, t0 = [], time.perf_counter()
    # One set of environments for every evaluation of the benchmark (each is ~115 MB; building one takes ~2-3 s).
    pool = EnvPool()
    with threadpool_limits(1, "blas"):  # numpy's BLAS threads fight torch's on small machines
        seeds = [int(s) for s in a.seeds.split(",")]
        for tok in a.tokenizers.split(","):
            artifacts = build_sim_data(work, data_cfg, tokenizer=tok, demo_workers=a.demo_workers, progress=not a.quick)
            for seed in seeds:
                # A finished cell is reused: the work folder fixes the data, the key everything else.
                key = _cell_key(tok, seed, a, data_cfg, loop_cfg)
                done = work / "cells" / f"{key}.json"
                if done.is_file():
                    cells.append(CellResult(**json.loads(done.read_text())))
                    continue
                cells.append(run_cell(artifacts, loop_cfg, tokenizer=tok, seed=seed, steps=a.steps, every=a.every,
                                      run_root=work / "runs", quick=a.quick,
                                      # a folder per seed when there are several (their GIFs share names)
                                      video_dir=videos / tok / f"seed{seed}" if len(seeds) > 1 else videos / tok,
                                      recipe_name=a.recipe, device=a.device, pool=pool, run_name=key,
                                      state_jitter=a.state_jitter))  # fmt: skip
                atomic_write_json(done, dataclasses.asdict(cells[-1]))
        bc = None
        if not a.no_bc:
            spec = embodiment_spec(work / "demos", data_cfg)
            eps = [e for e in read_spec_episodes(spec) if isinstance(e, Episode)]
            policy = BCPolicy(eps, horizon=data_cfg.chunk_steps, stride=data_cfg.keyframe_stride_steps,
                              view=CAMERA_KEY.format(data_cfg.camera), embodiment=EMBODIMENT,
                              use_images=data_cfg.use_images, epochs=2 if a.quick else 60)  # fmt: skip
            report = evaluate_closed_loop(policy, loop_cfg, embodiment=EMBODIMENT, progress=False, pool=pool)
            bc = {t: r.success_rate for t, r in report.tasks.items()}
        open_loop, tails = None, None
        if a.diagnose_episodes:
            open_loop, tails = _diagnose(a, cells, work, data_cfg, policy if bc is not None else None, tasks)
    pool.close()
    result = {
        **info.metadata(),
        "quick": a.quick,
        "data": dataclasses.asdict(data_cfg),
        "loop": dataclasses.asdict(loop_cfg),
        "steps": a.steps,
        "state_jitter": a.state_jitter,
        "cells": [dataclasses.asdict(c) for c in cells],
        "seed_summary": seed_summary(cells, tasks),
        "bc": bc,
        "open_loop_mae": open_loop,
        "open_loop_tails": tails,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    table = _table(cells, bc, tasks) + _seed_table(result["seed_summary"], tasks) + _failures_table(cells, tasks)
    table += _mae_table(open_loop, tasks) + _tails_table(tails, tasks) if open_loop else ""
    write_results(out, name, result, table)
    _plot(cells, tasks, out / f"{name}_success.png")
    print(table)
    print(json.dumps({"seconds": result["seconds"], "out": str(out)}))
    return result


if __name__ == "__main__":
    main()
