"""Closed-loop evaluation: a policy acts in Meta-World, chunk by chunk, and we count successes.

Receding horizon, as pi0 / ACT deploy chunked policies: at a re-plan point the policy sees the current frame and
state, predicts a ``T``-step chunk (structured decoding: every packet decodes), the first ``execute_steps`` actions
run open loop, then it re-plans. The ``episodes`` seeded layouts of a task run in lockstep so that every re-plan
is one batched ``generate`` call (:meth:`~omnisat_train.policy.Policy.infer_batch`); each episode's result does
not depend on which others share its batch (greedy decoding, no sampling).

Measured per task: success rate, episode length (steps until success or the step limit), generation latency per
chunk (the batch's latency divided among the chunks it produced is *not* what a robot sees, so both the batch
call's wall time and its per-chunk share are reported), tokens per chunk, the fraction of invalid packets and the
achieved control rate (simulated steps per wall-clock second of policy + simulator time), and per episode the
smallest success distance it reached (Meta-World's ``obj_to_target``) and the distance it ended at, so a failure
by millimetres is told from one that went elsewhere. The first few episodes of each task are recorded
as GIFs.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from omnisat_train.atomic import atomic_file
from omnisat_train.sim.metaworld import FPS, MetaWorldTask, Observation

#: Evaluation layouts start here, far from the demonstration seeds (0, 1, 2, ...), so no layout is seen twice.
EVAL_SEED_BASE = 1_000_000


@dataclass
class ClosedLoopConfig:
    """What to run."""

    tasks: tuple[str, ...] = ("reach-v3", "push-v3", "pick-place-v3")
    """Meta-World tasks (``omnisat_train.sim.metaworld.INSTRUCTIONS`` has the defaults' instructions)."""
    episodes: int = 50
    """Seeded evaluation episodes per task."""
    seed_base: int = EVAL_SEED_BASE
    """Episode ``i`` of a task uses layout ``seed_base + i``."""
    execute_steps: int = 8
    """Actions of each predicted chunk executed before re-planning (at most the chunk length)."""
    max_steps: int = 200
    """Step limit per episode (the experts need 40–95 steps on the default tasks)."""
    batch_size: int = 10
    """Episodes run in lockstep (one ``generate`` per re-plan for all of them). Each is a MuJoCo environment of
    ~115 MB kept for reuse (:class:`EnvPool`): 3 tasks x 10 is ~3.5 GB."""
    videos_per_task: int = 2
    """Episodes of each task saved as GIFs (0: none)."""
    image_size: int = 64
    camera: str = "corner"


@dataclass
class TaskResult:
    task: str
    episodes: int
    success_rate: float
    successes: list[bool]
    mean_episode_steps: float
    """Steps until success, or ``max_steps`` for a failure."""
    chunk_latency_ms_p50: float
    """Wall time of one re-plan call (``infer_batch`` over the running episodes), median."""
    chunk_latency_ms_per_chunk: float
    """Amortized cost of a chunk: the re-plan calls' total wall time over the chunks they produced. (Before
    2026-12-23 the mean of each call's time per chunk, which weighs a call that re-plans one remaining episode as
    much as a full batch, so it rose as a policy's episodes ended at different times.) For a comparison of
    policies on the same observations see ``benchmarks/closed_loop/latency.py``."""
    tokens_per_chunk: float
    invalid_frac: float
    control_hz: float
    """Simulated steps per second of (policy + simulator) wall time, all episodes of the task together."""
    closest: list[float] = field(default_factory=list)
    """Per episode, the smallest success distance it reached (Meta-World's ``obj_to_target``, metres): a failure
    that came within millimetres of the task's threshold reads differently from one that went elsewhere."""
    final: list[float] = field(default_factory=list)
    """Per episode, the success distance at its last step."""
    videos: list[str] = field(default_factory=list)

    def failed_closest_median(self) -> float:
        """Median closest approach of the failed episodes (nan when none failed)."""
        failed = [c for c, ok in zip(self.closest, self.successes) if not ok]
        return float(np.median(failed)) if failed else float("nan")


@dataclass
class ClosedLoopReport:
    config: dict[str, Any]
    tasks: dict[str, TaskResult]

    @property
    def mean_success(self) -> float:
        return float(np.mean([r.success_rate for r in self.tasks.values()])) if self.tasks else 0.0

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """``eval/success/<task>`` ... for the metrics logger (wandb dashboard)."""
        out = {f"{prefix}/success/mean": self.mean_success}
        for name, r in self.tasks.items():
            out[f"{prefix}/success/{name}"] = r.success_rate
            out[f"{prefix}/episode_steps/{name}"] = r.mean_episode_steps
            out[f"{prefix}/chunk_latency_ms/{name}"] = r.chunk_latency_ms_per_chunk
            if r.closest:  # moves before the success rate does: how near the goal the episodes get
                out[f"{prefix}/closest_goal_m/{name}"] = float(np.median(r.closest))
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config, "mean_success": self.mean_success,
                "tasks": {k: asdict(v) for k, v in self.tasks.items()}}  # fmt: skip


class ObservationAdapter:
    """Meta-World observation -> the policy's observation dict (view name, instruction, state)."""

    def __init__(self, embodiment: str, view: str, *, use_state: bool) -> None:
        self.embodiment, self.view, self.use_state = embodiment, view, use_state

    def __call__(self, obs: Observation, instruction: str) -> dict[str, Any]:
        out: dict[str, Any] = {"embodiment": self.embodiment, "instruction": instruction,
                               "images": {self.view: obs.image} if self.view else {}}  # fmt: skip
        if self.use_state:
            out["state"] = obs.state
        return out


def _save_gif(frames: Sequence[np.ndarray], path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    with atomic_file(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(20, int(1000 / fps)), loop=0)  # fmt: skip


class EnvPool:
    """Meta-World environments kept for reuse (creating one takes ~2–3 s; a reset with a new seed is ~50 ms), so
    a benchmark evaluating many checkpoints builds each task's environments once."""

    def __init__(self) -> None:
        self._envs: dict[tuple[Any, ...], list[MetaWorldTask]] = {}

    def get(self, task: str, n: int, cfg: ClosedLoopConfig) -> list[MetaWorldTask]:
        key = (task, cfg.image_size, cfg.camera, cfg.max_steps)
        envs = self._envs.setdefault(key, [])
        while len(envs) < n:
            envs.append(MetaWorldTask(task, image_size=cfg.image_size, camera=cfg.camera, max_steps=cfg.max_steps))
        return envs[:n]

    def close(self) -> None:
        for envs in self._envs.values():
            for env in envs:
                env.close()
        self._envs.clear()


def run_task(policy: Any, task: str, adapter: ObservationAdapter, cfg: ClosedLoopConfig, *,
             video_dir: Path | None = None, progress: bool = True, pool: EnvPool | None = None) -> TaskResult:  # fmt: skip
    """``cfg.episodes`` seeded episodes of ``task``, ``cfg.batch_size`` at a time (environments from ``pool``)."""
    own = pool is None
    pool = EnvPool() if pool is None else pool
    try:
        return _run_task(policy, task, adapter, cfg, video_dir=video_dir, progress=progress, pool=pool)
    finally:
        if own:
            pool.close()


def _run_task(policy: Any, task: str, adapter: ObservationAdapter, cfg: ClosedLoopConfig, *,
              video_dir: Path | None, progress: bool, pool: EnvPool) -> TaskResult:  # fmt: skip
    successes, lengths, latencies, chunks, tokens, invalid = [], [], [], [], [], []
    closest_all: list[float] = []
    final_all: list[float] = []
    busy, steps_total, videos = 0.0, 0, []
    bar = tqdm(total=cfg.episodes, desc=f"closed loop {task}", unit="ep", disable=not progress, dynamic_ncols=True)
    for first in range(0, cfg.episodes, cfg.batch_size):
        seeds = list(range(cfg.seed_base + first, cfg.seed_base + min(first + cfg.batch_size, cfg.episodes)))
        envs = pool.get(task, len(seeds), cfg)
        t0 = time.perf_counter()
        obs = [env.reset(s) for env, s in zip(envs, seeds)]
        record = [first + i < cfg.videos_per_task for i in range(len(envs))]
        frames: list[list[np.ndarray]] = [[o.image] if r else [] for o, r in zip(obs, record)]
        plans: list[list[np.ndarray]] = [[] for _ in envs]
        done = [False] * len(envs)
        ok = [False] * len(envs)
        closest = [np.inf] * len(envs)
        while not all(done):
            need = [i for i in range(len(envs)) if not done[i] and not plans[i]]
            if need:
                t1 = time.perf_counter()
                outs = policy.infer_batch([adapter(obs[i], envs[i].instruction) for i in need])
                dt = time.perf_counter() - t1
                latencies.append(dt * 1e3)
                chunks.append(len(need))
                for i, o in zip(need, outs):
                    k = min(cfg.execute_steps, len(o.actions))
                    plans[i] = list(np.asarray(o.actions[:k], dtype=np.float32))
                    tokens.append(o.num_tokens)
                    invalid.append(not o.valid)
            for i in range(len(envs)):
                if done[i]:
                    continue
                action = plans[i].pop(0)
                look = record[i] or (adapter.view and not plans[i])  # the next re-plan needs the frame
                obs[i], ok[i], done[i] = envs[i].step(action, render=bool(look))
                closest[i] = min(closest[i], envs[i].goal_distance)
                steps_total += 1
                if record[i]:
                    frames[i].append(obs[i].image)
        busy += time.perf_counter() - t0
        for i, env in enumerate(envs):
            successes.append(ok[i])
            lengths.append(env.steps)
            closest_all.append(round(float(closest[i]), 5))
            final_all.append(round(env.goal_distance, 5))
            if record[i] and video_dir is not None:
                path = Path(video_dir) / f"{task}_ep{first + i:03d}_{'success' if ok[i] else 'fail'}.gif"
                _save_gif(frames[i][::4], path, FPS / 4)  # every 4th frame at 20 fps: real time, 4x smaller
                videos.append(str(path))
        bar.update(len(envs))
        bar.set_postfix(success=f"{np.mean(successes):.2f}")
    bar.close()
    return TaskResult(
        task=task, episodes=len(successes), success_rate=float(np.mean(successes)), successes=successes,
        mean_episode_steps=float(np.mean(lengths)), chunk_latency_ms_p50=float(np.median(latencies)),
        chunk_latency_ms_per_chunk=float(np.sum(latencies) / np.sum(chunks)), tokens_per_chunk=float(np.mean(tokens)),
        invalid_frac=float(np.mean(invalid)), control_hz=steps_total / max(busy, 1e-9), closest=closest_all,
        final=final_all, videos=videos,
    )  # fmt: skip


def evaluate_closed_loop(policy: Any, cfg: ClosedLoopConfig, *, embodiment: str, view: str | None = None,
                         video_dir: str | Path | None = None, progress: bool = True,
                         pool: EnvPool | None = None) -> ClosedLoopReport:  # fmt: skip
    """Run every task of ``cfg`` with ``policy`` (a :class:`~omnisat_train.policy.Policy` or anything with its
    ``infer_batch`` / ``embodiments`` API) as ``embodiment``. ``view`` defaults to the embodiment's only camera."""
    io = policy.embodiments[embodiment]
    views = list(getattr(io, "camera_views", ()))
    if view is None:
        if len(views) > 1:
            raise ValueError(f"embodiment {embodiment!r} has cameras {views}: name the one to feed (view=)")
        view = views[0] if views else ""
    adapter = ObservationAdapter(embodiment, view, use_state=bool(getattr(io, "state_dim", 0)))
    if cfg.execute_steps < 1:
        raise ValueError(f"execute_steps must be >= 1, got {cfg.execute_steps}")
    results = {t: run_task(policy, t, adapter, cfg, video_dir=Path(video_dir) if video_dir else None,
                           progress=progress, pool=pool) for t in cfg.tasks}  # fmt: skip
    return ClosedLoopReport(config=asdict(cfg), tasks=results)


def checkpoint_hook(cfg: ClosedLoopConfig, *, embodiment: str, video_dir: str | Path | None = None,
                    device: str = "cpu", reports: list[tuple[int, ClosedLoopReport]] | None = None,
                    pool: EnvPool | None = None) -> Any:  # fmt: skip
    """A trainer ``on_checkpoint`` hook: every checkpoint runs in closed loop; ``eval/success/<task>`` and the
    other :meth:`ClosedLoopReport.metrics` go to the dashboard, the first GIF of each task as ``eval/video/<task>``.
    ``reports`` collects ``(step, report)`` for the caller (a benchmark). The environments are built once and
    reused by every checkpoint's evaluation (``pool``, or the hook's own ``hook.pool``: close it when done)."""
    pool = EnvPool() if pool is None else pool

    def hook(checkpoint: Path, step: int) -> dict[str, Any]:
        from omnisat_train.policy import Policy

        policy = Policy.from_pretrained(checkpoint, device=device)
        where = Path(video_dir) / f"step{step:06d}" if video_dir is not None else None
        report = evaluate_closed_loop(policy, cfg, embodiment=embodiment, video_dir=where, progress=False, pool=pool)
        if reports is not None:
            reports.append((step, report))
        out: dict[str, Any] = dict(report.metrics())
        for name, r in report.tasks.items():
            if r.videos:
                out[f"eval/video/{name}"] = Path(r.videos[0])
        return out

    hook.pool = pool  # type: ignore[attr-defined]
    return hook
