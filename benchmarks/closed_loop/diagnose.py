"""Why a policy fails in closed loop: its open-loop error on unseen expert episodes, next to the calibration
baseline's and a constant predictor's, and on the demonstrations it was trained on.

The closed loop compounds every error; the open-loop error separates "the model has not learned the
observation -> chunk map" (high here too) from "small errors compound in closed loop" (low here, low success).
The same error on training episodes separates "has not fit the data" (high on both) from "memorized the
demonstrations' layouts instead of a function of the observation" (low on train, high on unseen).
Validation episodes are fresh expert rollouts on seeds no demo used (``VALIDATION_SEED_BASE``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

VALIDATION_SEED_BASE = 500_000


def validation_episodes(tasks: list[str], per_task: int, *, image_size: int = 64, camera: str = "corner",
                        max_steps: int = 200, tail_steps: int = 0,
                        expert_aim: str = "fingertips") -> list[dict[str, Any]]:  # fmt: skip
    """Successful expert episodes on unseen seeds: ``{"task", "instruction", "images", "state", "actions"}``."""
    from omnisat_train.sim.demos import rollout_expert
    from omnisat_train.sim.metaworld import MetaWorldTask

    out = []
    for task in tasks:
        with MetaWorldTask(task, image_size=image_size, camera=camera, max_steps=max_steps,
                           expert_aim=expert_aim) as env:  # fmt: skip
            seed = VALIDATION_SEED_BASE
            while sum(e["task"] == task for e in out) < per_task:
                ep, ok = rollout_expert(env, seed, tail_steps=tail_steps)
                seed += 1
                if ok:
                    out.append({"task": task, "instruction": ep.instruction, "images": ep.images, "state": ep.state,
                                "actions": ep.actions})  # fmt: skip
    return out


def training_episodes(episodes: list[Any], tasks: list[str], per_task: int) -> list[dict[str, Any]]:
    """The first ``per_task`` demonstrations of each task (read back from the dataset), in the same form."""
    from omnisat_train.sim.metaworld import INSTRUCTIONS

    task_of = {INSTRUCTIONS.get(t, t): t for t in tasks}
    out: list[dict[str, Any]] = []
    for ep in episodes:
        task = task_of.get(ep.instruction or "")
        if task is not None and sum(e["task"] == task for e in out) < per_task:
            images = ep.frames[:, 0] if ep.frames is not None else None
            out.append({"task": task, "instruction": ep.instruction, "images": images, "state": ep.state,
                        "actions": ep.actions})  # fmt: skip
    return out


#: A chunk whose mean absolute error exceeds this (action units, in [-1, 1]) goes the wrong way or flips the
#: gripper: a gross error, which one chunk of a rollout is enough to turn into a failure.
GROSS_ERROR = 0.2


def error_tails(errors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per task, the 90th / 99th percentile of the chunk errors and the share of gross ones (> ``GROSS_ERROR``):
    a mean hides whether a policy is a little off everywhere or badly off now and then."""
    return {t: {"p90": float(np.percentile(e, 90)), "p99": float(np.percentile(e, 99)),
                "gross": float(np.mean(e > GROSS_ERROR))} for t, e in errors.items()}  # fmt: skip


def open_loop_errors(policy: Any, episodes: list[dict[str, Any]], *, embodiment: str, view: str, horizon: int,
                     stride: int, use_images: bool) -> dict[str, np.ndarray]:  # fmt: skip
    """Per task, every chunk's mean absolute error against the expert's next ``horizon`` actions at every
    ``stride``-th step (what the policy would do there, with the expert's observation)."""
    per_task: dict[str, list[float]] = {}
    for ep in episodes:
        starts = list(range(0, len(ep["actions"]) - horizon + 1, stride))
        obs = [{"embodiment": embodiment, "instruction": ep["instruction"], "state": ep["state"][t],
                "images": {view: ep["images"][t]} if use_images else {}} for t in starts]  # fmt: skip
        outs = policy.infer_batch(obs)
        err = [np.abs(np.asarray(o.actions[:horizon]) - ep["actions"][t : t + horizon]).mean()
               for o, t in zip(outs, starts)]  # fmt: skip
        per_task.setdefault(ep["task"], []).extend(err)
    return {t: np.asarray(v) for t, v in per_task.items()}


def constant_mae(train_actions: np.ndarray, episodes: list[dict[str, Any]], *, horizon: int,
                 stride: int) -> dict[str, float]:  # fmt: skip
    """The same error for the best constant chunk (the train actions' per-dimension median)."""
    c = np.median(train_actions, axis=0)
    per_task: dict[str, list[float]] = {}
    for ep in episodes:
        for t in range(0, len(ep["actions"]) - horizon + 1, stride):
            per_task.setdefault(ep["task"], []).append(float(np.abs(ep["actions"][t : t + horizon] - c).mean()))
    return {t: float(np.mean(v)) for t, v in per_task.items()}
