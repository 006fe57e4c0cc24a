"""Part 4: DeepSpeed ZeRO-2 (then ZeRO-3, when time is left) on one device through the project's trainer: an
uninterrupted run of N steps, and a run that stops at N/2 with a checkpoint and is resumed with ``--resume``; the
resumed loss trace must equal the uninterrupted one exactly.

The recipe is ``cpu_smoke`` on the smoke shards (built from the bundled real episodes), bf16 through DeepSpeed,
gradient accumulation 2, with ``launch/ds_zero{2,3}.json`` handed to the recipe as ``distributed.deepspeed_config``
(the torchrun/Slurm path; one process gets torchrun's variables from ``build_accelerator``). The first half ends by
``train.max_steps`` (a safe change on resume), so no signal is involved; the learning rate is constant after a
one-step warm-up so that the shorter first run's schedule is the same function of the step. On CUDA the part runs
with ``torch.use_deterministic_algorithms(True, warn_only=True)``: an exact comparison must not depend on atomics.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import time
from pathlib import Path
from typing import Any

from benchmarks.gpu_check.outcome import CheckFailed, Deadline, guarded, overall
from benchmarks.gpu_check.plan import Plan

ROOT = Path(__file__).resolve().parents[2]


def smoke_recipe(plan: Plan, work: Path, stage: int) -> Any:
    from omnisat_train.smoke.prepare import with_smoke_data
    from omnisat_train.training.registry import get_config

    p, base = plan.zero_resume, get_config("cpu_smoke")
    r = dataclasses.replace
    cfg = r(
        base,
        output_dir=str(work / "zero_resume" / f"zero{stage}"),
        data=r(base.data, shard_dir=str(work / "smoke"), seq_len=p.seq_len, num_workers=0),
        train=r(base.train, max_steps=p.steps, micro_batch_size=2, global_batch_size=4, warmup_steps=1,
                lr_schedule="constant", mixed_precision="bf16"),
        eval=r(base.eval, every_steps=0, holdout_episodes=1),
        checkpoint=r(base.checkpoint, every_steps=p.steps // 2, keep_last=2),
        logging=r(base.logging, every_steps=1, wandb_mode="disabled"),
        distributed=r(base.distributed, deepspeed_config=str(ROOT / "launch" / f"ds_zero{stage}.json")),
    )  # fmt: skip
    return with_smoke_data(cfg)


def resume_case(plan: Plan, work: Path, stage: int) -> dict[str, Any]:
    from omnisat_train.training.trainer import train

    r = dataclasses.replace
    cfg = smoke_recipe(plan, work, stage)
    half, steps = plan.zero_resume.steps // 2, plan.zero_resume.steps
    t0 = time.perf_counter()
    straight = train(r(cfg, run_name="straight"))
    t_straight = time.perf_counter() - t0
    first = train(r(cfg, run_name="resumed", train=r(cfg.train, max_steps=half)))
    second = train(r(cfg, run_name="resumed", resume=True))
    state = second.checkpoint / "training_state" if second.checkpoint else None
    record = {
        "zero_stage": stage, "steps": steps, "checkpoint_step": half,
        "statuses": [straight.status, first.status, second.status],
        "losses_straight": straight.losses, "losses_resumed": first.losses + second.losses,
        "deepspeed_state_files": sorted(p.name for p in (state / "deepspeed").rglob("*") if p.is_file())
        if state and (state / "deepspeed").is_dir() else [],
        "straight_run_s": round(t_straight, 2),
    }  # fmt: skip
    diffs = [abs(a - b) for a, b in zip(record["losses_straight"], record["losses_resumed"])]
    record["max_abs_loss_diff"] = max(diffs) if diffs else None
    if record["statuses"] != ["completed"] * 3 or first.step != half or second.step != steps:
        raise CheckFailed(f"runs ended {record['statuses']} at steps {straight.step}/{first.step}/{second.step}",
                          **record)  # fmt: skip
    if record["losses_resumed"] != record["losses_straight"]:
        raise CheckFailed(f"resumed loss trace differs (max |Δ| {record['max_abs_loss_diff']:.3e})", **record)
    if not record["deepspeed_state_files"]:
        raise CheckFailed("the checkpoint holds no DeepSpeed engine state", **record)
    return record


def run(plan: Plan, deadline: Deadline, work: Path) -> dict[str, Any]:
    import torch

    if importlib.util.find_spec("deepspeed") is None:
        return {"status": "skipped", "reason": "deepspeed not installed", "cases": []}
    if torch.cuda.is_available():
        torch.use_deterministic_algorithms(True, warn_only=True)
    cases, spent = [], 0.0
    for stage in plan.zero_resume.stages:

        def one(stage: int = stage, spent: float = spent) -> dict[str, Any]:
            # ZeRO-3 costs about what ZeRO-2 did (the smoke build is done by then).
            deadline.require(max(15.0, 1.2 * spent), f"ZeRO-{stage} resume")
            return resume_case(plan, work, stage)

        t0 = time.perf_counter()
        cases.append(guarded(f"zero{stage}", one))
        spent = spent or time.perf_counter() - t0
    try:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    except Exception:  # the results are in; a teardown hiccup must not turn them into a failure
        pass
    return {"status": overall(cases), "cases": cases}
