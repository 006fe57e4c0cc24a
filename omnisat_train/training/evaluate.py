"""Evaluation on held-back episodes, per embodiment, in the units of the data.

Two measurements over the same episodes (never trained on, see :mod:`.data`):

- **Teacher forced**: the episodes' samples packed like training rows, through
  :func:`~omnisat_train.core.loss.vla_loss` without gradients: per-type loss and action-token accuracy (argmax of the
  next token at every action target).
- **Decoded actions**: for every keyframe, the prompt the model sees at inference (prefix, the window's earlier
  frames with their true packets, the current views, ``<|action start|>``) -> one generated packet (constrained
  to action ids, :func:`~omnisat_train.core.generation.predict_actions`) -> the action tokenizer's relaxed decode ->
  mean absolute error against the true chunk in original units (m, rad, gripper units, ...), and the fraction of
  packets that were invalid (no ``<|action end|>``, or ids the tokenizer had to repair). Invalid packets still
  count in the MAE with their repaired decode: a tokenizer whose packets often break pays for it there too.

With several ranks the work is dealt out round-robin; a rank with less work repeats a dummy item so that every
rank runs the same number of forwards (ZeRO-3 gathers parameters collectively), and generation runs with
``synced_gpus`` under ZeRO-3. Results are gathered, so every rank returns the same report.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from omnisat_train.core.generation import predict_actions
from omnisat_train.core.loss import LossConfig, LossMetrics, TargetCounts, vla_loss
from omnisat_train.core.packing import PackedBatch, SequencePacker
from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.core.sequence import SampleBuilder
from omnisat_train.core.vocab import ActionVocab


@dataclass
class Trajectory:
    """One held-back episode's decoded and true actions, keyframe chunks concatenated in time order."""

    embodiment: str
    episode_id: str
    decoded: np.ndarray
    """``[N, D]`` original units."""
    true: np.ndarray
    """``[N, D]`` original units."""
    fps: float | None = None


@dataclass
class EvalReport:
    metrics: dict[str, float] = field(default_factory=dict)
    """``eval/...`` metrics (names for :class:`~omnisat_train.training.metrics.MetricsLogger`)."""
    trajectories: list[Trajectory] = field(default_factory=list)
    """The first ``plot_episodes`` episodes of each embodiment, for the decoded-vs-true plots."""


def _deal(n: int, rank: int, world: int) -> list[tuple[int, bool]]:
    """Items ``rank, rank + world, ...`` of ``n``, padded with dummies (item 0, ``real=False``) to the same length
    on every rank."""
    mine = [(i, True) for i in range(rank, n, world)]
    per_rank = -(-n // world) if n else 0
    return mine + [(0, False)] * (per_rank - len(mine))


def _gather(obj: list[Any], world: int) -> list[Any]:
    if world == 1:
        return obj
    from accelerate.utils import gather_object

    return gather_object(obj)


@torch.no_grad()
def teacher_forced_metrics(
    model: torch.nn.Module,
    episodes: Sequence[TokenizedEpisode],
    *,
    builder: SampleBuilder,
    collate: Callable[[list[list[Any]]], PackedBatch],
    seq_len: int,
    rows_per_batch: int,
    loss_config: LossConfig,
    device: torch.device,
    rank: int = 0,
    world: int = 1,
    autocast: Callable[[], Any] | None = None,
) -> dict[str, float]:
    """``eval/loss/total``, ``eval/loss/{act,vis}/<emb>``, ``eval/acc/<emb>`` over the episodes' packed
    samples."""
    embodiments = builder.vocab.embodiments
    samples = [s for ep in episodes for s in builder.build(ep)]
    if not samples:
        return {}
    rows = SequencePacker(seq_len, strategy="bfd").pack(samples)
    batches = [collate(rows[b : b + rows_per_batch]) for b in range(0, len(rows), rows_per_batch)]
    plan = _deal(len(batches), rank, world)
    counts = TargetCounts.from_batches(
        [batches[i] for i, real in plan if real], len(embodiments)
    ).all_reduce()
    metrics = LossMetrics(embodiments, loss_config)
    for i, real in plan:
        with autocast() if autocast is not None else contextlib.nullcontext():
            out = vla_loss(model, batches[i].to(device), counts, loss_config)
        if real:
            metrics.update(out)
    m = metrics.all_reduce().compute()
    out: dict[str, float] = {}
    if "loss" in m:
        out["eval/loss/total"] = m["loss"]
    for e in embodiments:
        for key, name in ((f"loss/act/{e}", f"eval/loss/act/{e}"), (f"loss/vis/{e}", f"eval/loss/vis/{e}"),
                          (f"acc/act/{e}", f"eval/acc/{e}")):  # fmt: skip
            if key in m:
                out[name] = m[key]
    return out


@dataclass
class _Item:
    episode: int
    frame: int
    prompt: np.ndarray


@torch.no_grad()
def decoded_action_metrics(
    model: torch.nn.Module,
    episodes: Sequence[TokenizedEpisode],
    *,
    builder: SampleBuilder,
    vocab: ActionVocab,
    action_tokenizer: Any,
    horizon: int | None = None,
    max_new_tokens: int | None = None,
    batch_size: int = 8,
    plot_episodes: int = 1,
    rank: int = 0,
    world: int = 1,
    synced_gpus: bool = False,
    structured: bool = False,
) -> EvalReport:
    """Generate and decode every keyframe's packet (under the packet grammar with ``structured``); ``eval/mae/<emb>`` (original units, first ``horizon`` steps of
    each chunk), ``eval/invalid_frac/<emb>``, ``eval/chunks/<emb>``, plus trajectories for plotting."""
    # Work items: one per keyframe of every episode with ground-truth actions, in the window its sample has.
    items: list[_Item] = []
    for j, ep in enumerate(episodes):
        if ep.actions is None:
            continue
        for sample in builder.build(ep):
            a, b = sample.frames
            for t in range(a, b):
                prompt = builder.prompt(ep.instruction_ids, ep.embodiment, ep.frames[t].views, ep.frames[a:t])
                items.append(_Item(j, t, prompt))
    if not items:
        return EvalReport()
    longest_packet = max(len(f.action_ids) for ep in episodes for f in ep.frames)
    # A quarter more than the longest true packet: an untrained model that never closes its packet stops there
    # (flagged invalid), a trained one closes near the true length.
    limit = max_new_tokens or int(1.25 * longest_packet) + 4

    # Batches of prompts of one embodiment and one length (generate takes no padding here).
    groups: dict[tuple[str, int], list[int]] = {}
    for k, it in enumerate(items):
        groups.setdefault((episodes[it.episode].embodiment, len(it.prompt)), []).append(k)
    batches = [ks[i : i + batch_size] for ks in groups.values() for i in range(0, len(ks), batch_size)]

    results: list[tuple[int, np.ndarray, bool]] = []
    for bi, real in _deal(len(batches), rank, world):
        ks = batches[bi]
        ep0 = episodes[items[ks[0]].episode]
        chunk_len = int(ep0.actions.shape[1])
        if structured:  # room for a packet of single-symbol tokens: under the grammar it always closes
            limit = max(limit, action_tokenizer.packet_grammar(ep0.embodiment, chunk_len).length + 1)
        pred = predict_actions(
            model, np.stack([items[k].prompt for k in ks]), vocab, action_tokenizer, ep0.embodiment, chunk_len,
            max_new_tokens=limit, use_cache=True, synced_gpus=synced_gpus, structured=structured,
        )  # fmt: skip
        if real:
            results += [(k, pred.actions[i], bool(pred.valid[i])) for i, k in enumerate(ks)]
    results = sorted(_gather(results, world), key=lambda r: r[0])

    err: dict[str, list[float]] = {}
    invalid: dict[str, list[bool]] = {}
    decoded_by_episode: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, actions, valid in results:
        it = items[k]
        ep = episodes[it.episode]
        true = ep.actions[it.frame]
        h = min(horizon or len(true), len(true))
        err.setdefault(ep.embodiment, []).append(float(np.abs(actions[:h] - true[:h]).mean()))
        invalid.setdefault(ep.embodiment, []).append(not valid)
        decoded_by_episode.setdefault(it.episode, []).append((it.frame, actions))

    report = EvalReport()
    for emb in err:
        report.metrics[f"eval/mae/{emb}"] = float(np.mean(err[emb]))
        report.metrics[f"eval/invalid_frac/{emb}"] = float(np.mean(invalid[emb]))
        report.metrics[f"eval/chunks/{emb}"] = float(len(err[emb]))
    plotted: dict[str, int] = {}
    for j, frames in sorted(decoded_by_episode.items()):
        ep = episodes[j]
        if plotted.get(ep.embodiment, 0) >= plot_episodes:
            continue
        plotted[ep.embodiment] = plotted.get(ep.embodiment, 0) + 1
        frames.sort(key=lambda f: f[0])
        report.trajectories.append(
            Trajectory(
                embodiment=ep.embodiment,
                episode_id=ep.episode_id,
                decoded=np.concatenate([a for _, a in frames]),
                true=np.concatenate([ep.actions[t] for t, _ in frames]),
                fps=ep.meta.get("fps"),
            )
        )
    return report


def evaluate(
    model: torch.nn.Module,
    episodes: Sequence[TokenizedEpisode],
    *,
    builder: SampleBuilder,
    collate: Callable[[list[list[Any]]], PackedBatch],
    seq_len: int,
    rows_per_batch: int,
    loss_config: LossConfig,
    action_tokenizer: Any,
    device: torch.device,
    horizon: int | None = None,
    plot_episodes: int = 1,
    rank: int = 0,
    world: int = 1,
    synced_gpus: bool = False,
    autocast: Callable[[], Any] | None = None,
    structured: bool = False,
) -> EvalReport:
    """Both measurements on ``episodes``; call on every rank with the unwrapped model in eval mode."""
    forced = teacher_forced_metrics(
        model, episodes, builder=builder, collate=collate, seq_len=seq_len, rows_per_batch=rows_per_batch,
        loss_config=loss_config, device=device, rank=rank, world=world, autocast=autocast,
    )  # fmt: skip
    report = decoded_action_metrics(
        model, episodes, builder=builder, vocab=builder.vocab, action_tokenizer=action_tokenizer, horizon=horizon,
        plot_episodes=plot_episodes, rank=rank, world=world, synced_gpus=synced_gpus, structured=structured,
    )  # fmt: skip
    report.metrics.update(forced)
    return report


class Evaluator:
    """The trainer's evaluation component: :func:`evaluate` every ``eval.every_steps`` steps (and at the end) on
    the held-back episodes, with the run's fixed context bound once; logs the metrics and the decoded-vs-true
    trajectory figures."""

    def __init__(self, cfg: Any, episodes: Sequence[TokenizedEpisode], *, builder: SampleBuilder,
                 collate: Callable[[list[list[Any]]], PackedBatch], seq_len: int, rows_per_batch: int,
                 loss_config: LossConfig, action_tokenizer: Any, accelerator: Any, synced_gpus: bool) -> None:  # fmt: skip
        self.cfg, self.episodes, self.accelerator = cfg, list(episodes), accelerator
        self.context = dict(
            builder=builder, collate=collate, seq_len=seq_len, rows_per_batch=rows_per_batch, loss_config=loss_config,
            action_tokenizer=action_tokenizer, device=accelerator.device, horizon=cfg.horizon,
            plot_episodes=cfg.plot_episodes, rank=accelerator.process_index, world=accelerator.num_processes,
            synced_gpus=synced_gpus, autocast=accelerator.autocast, structured=cfg.structured,
        )  # fmt: skip
        self.last: dict[str, float] = {}
        """Metrics of the last evaluation, with its ``step``."""
        self.seconds = 0.0

    @property
    def enabled(self) -> bool:
        return bool(self.cfg.every_steps) and bool(self.episodes)

    def due(self, step: int) -> bool:
        return self.enabled and step % self.cfg.every_steps == 0

    def run(self, model: Any, step: int, logger: Any) -> dict[str, float]:
        """Evaluate the (prepared) model at ``step`` on every rank; the main process logs metrics and figures."""
        import time

        from omnisat_train.training.metrics import trajectory_figure

        t0 = time.perf_counter()
        model.eval()
        report = evaluate(self.accelerator.unwrap_model(model), self.episodes, **self.context)
        model.train()
        report.metrics["perf/eval_s"] = time.perf_counter() - t0
        self.seconds += report.metrics["perf/eval_s"]
        logger.log(report.metrics, step=step)
        if self.accelerator.is_main_process:
            for traj in report.trajectories:
                dims = min(traj.true.shape[1], 8)  # a 60-D hand pose would need 60 panels: show the first 8
                fig = trajectory_figure(
                    traj.decoded[:, :dims], traj.true[:, :dims], fps=traj.fps,
                    title=f"{traj.embodiment} {traj.episode_id}: decoded (dashed) vs true, step {step}",
                )  # fmt: skip
                logger.log_figure(f"eval/trajectory/{traj.embodiment}", fig, step=step)
        self.last = {**report.metrics, "step": step}
        return report.metrics
