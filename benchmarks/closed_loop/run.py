"""One benchmark cell: build the data for a tokenizer, train for a budget, evaluate checkpoints in closed loop."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class CellResult:
    tokenizer: str
    seed: int
    steps: list[int] = field(default_factory=list)
    """Checkpoint steps evaluated."""
    train_seconds: list[float] = field(default_factory=list)
    """Training wall-clock (step time only) at each evaluated checkpoint."""
    success: list[dict[str, float]] = field(default_factory=list)
    """Per checkpoint: task -> success rate."""
    details: list[dict[str, Any]] = field(default_factory=list)
    """Per checkpoint: the closed-loop report."""
    loss_start: float = float("nan")
    loss_end: float = float("nan")
    tokens_per_chunk: float = float("nan")
    wall_seconds: float = 0.0
    """Training + closed-loop evaluations."""
    run_name: str = ""
    """The training run's folder under the work folder's ``runs/`` (its checkpoints)."""

    def last_checkpoint(self, work: Path) -> Path:
        """The last evaluated checkpoint under the benchmark's work folder ``work``."""
        run = self.run_name or f"{self.tokenizer}_seed{self.seed}"  # cells cached before run_name was recorded
        return work / "runs" / run / "checkpoints" / f"{self.steps[-1]:06d}"


def recipe(artifacts: Any, *, tokenizer: str, seed: int, steps: int, every: int, run_root: Path, quick: bool,
           name: str = "metaworld_cpu", run_name: str | None = None, state_jitter: int | None = None):  # fmt: skip
    """Recipe ``name`` pointed at ``artifacts`` (a :class:`~omnisat_train.sim.pipeline.SimArtifacts`);
    ``state_jitter`` None keeps the recipe's."""
    from omnisat_train.training.registry import get_config

    base = get_config(name)
    model = base.model
    if quick:
        model = dataclasses.replace(model, hidden_size=64, intermediate_size=128, num_hidden_layers=1)
    return dataclasses.replace(
        base,
        model=dataclasses.replace(model, tokenizer_path=str(artifacts.text_tokenizer)),
        action_tokenizer=dataclasses.replace(base.action_tokenizer, path=str(artifacts.action_tokenizer)),
        data=dataclasses.replace(base.data, shard_dir=str(artifacts.shard_dir), mixture=str(artifacts.mixture),
                                 state_jitter=base.data.state_jitter if state_jitter is None else state_jitter),
        train=dataclasses.replace(base.train, max_steps=steps, seed=seed, warmup_steps=min(base.train.warmup_steps,
                                                                                           max(1, steps // 10))),
        checkpoint=dataclasses.replace(base.checkpoint, every_steps=every, keep_last=100),
        eval=dataclasses.replace(base.eval, holdout_episodes=1) if quick else base.eval,
        output_dir=str(run_root), run_name=run_name or f"{tokenizer}_seed{seed}",
    )  # fmt: skip


def run_cell(artifacts: Any, loop_cfg: Any, *, tokenizer: str, seed: int, steps: int, every: int, run_root: Path,
             quick: bool, video_dir: Path | None, recipe_name: str = "metaworld_cpu", device: str = "cpu",
             pool: Any = None, run_name: str | None = None, state_jitter: int | None = None) -> CellResult:  # fmt: skip
    """Train one run; every checkpoint is evaluated in closed loop by the trainer's ``on_checkpoint`` hook (the
    dashboard path), so ``eval/success/<task>`` is in the run's metrics too."""
    from omnisat_train.sim.closed_loop import checkpoint_hook
    from omnisat_train.sim.demos import EMBODIMENT
    from omnisat_train.training.trainer import train

    cfg = recipe(artifacts, tokenizer=tokenizer, seed=seed, steps=steps, every=every, run_root=run_root,
                 quick=quick, name=recipe_name, run_name=run_name, state_jitter=state_jitter)  # fmt: skip
    elapsed: dict[int, float] = {}
    clock = [0.0]

    def on_step(out: Any) -> None:
        clock[0] += out.seconds  # step time only: the closed-loop evaluations are not training time
        elapsed[out.step] = clock[0]

    reports: list[tuple[int, Any]] = []
    hook = checkpoint_hook(loop_cfg, embodiment=EMBODIMENT, video_dir=video_dir, reports=reports, device=device,
                           pool=pool)  # fmt: skip
    t0 = time.perf_counter()
    try:
        result = train(cfg, on_step=on_step, on_checkpoint=hook)
    finally:
        if pool is None:
            hook.pool.close()
    cell = CellResult(tokenizer=tokenizer, seed=seed, loss_start=result.summary.get("loss_start", float("nan")),
                      loss_end=result.summary.get("loss_end", float("nan")), run_name=cfg.run_name)  # fmt: skip
    for step, report in reports:
        cell.steps.append(step)
        cell.train_seconds.append(round(elapsed.get(step, float("nan")), 2))
        cell.success.append({t: r.success_rate for t, r in report.tasks.items()})
        cell.details.append(report.to_dict())
        cell.tokens_per_chunk = float(np.mean([r.tokens_per_chunk for r in report.tasks.values()]))
    cell.wall_seconds = round(time.perf_counter() - t0, 1)
    return cell
