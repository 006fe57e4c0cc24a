"""The trainer's metrics component: what is logged after each step, at which cadence, and the run's totals.

It owns the window of steps since the last log line (loss per type and embodiment, throughput, FLOPs), the
realized data mixture, the tokenizer statistics logged once at start, and the totals the closing summary reports.
Writing goes through :class:`~omnisat_train.training.metrics.MetricsLogger` (JSONL + wandb).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from omnisat_train.core.loss import KINDS, LossConfig, LossMetrics
from omnisat_train.core.packing import PackedBatch
from omnisat_train.training.metrics import MetricsLogger, perf_metrics
from omnisat_train.training.step import StepResult


class _Window:
    """Statistics of the steps since the last log line."""

    def __init__(self, embodiments: Sequence[str], loss_config: LossConfig) -> None:
        self.loss = LossMetrics(embodiments, loss_config)
        self.losses: list[float] = []
        self.steps = self.tokens = self.samples = self.capacity = 0
        self.seconds = self.flops = 0.0
        self.grad_norm: float | None = None

    def add(self, out: StepResult, capacity: int) -> None:
        self.loss.ce_sum += out.metrics.ce_sum
        self.loss.count += out.metrics.count
        self.loss.act_correct += out.metrics.act_correct
        self.losses.append(out.loss)
        self.steps += 1
        self.tokens += out.tokens
        self.samples += out.samples
        self.capacity += capacity
        self.seconds += out.seconds
        self.flops += out.flops
        self.grad_norm = out.grad_norm

    def loss_metrics(self) -> dict[str, float]:
        """``loss/total`` (mean of the steps' L), ``loss/{act,vis}/<emb>``, ``acc/act/<emb>``, target counts."""
        out = {"loss/total": float(np.mean(self.losses))}
        for k, v in self.loss.compute().items():
            if k.startswith(tuple(f"loss/{kind}/" for kind in KINDS)) or k.startswith("acc/act/"):
                out[k] = v
            elif k.startswith("tokens/"):
                out["data/targets/" + k.split("/", 1)[1]] = v
        return out


class TrainingMetrics:
    """Logs every ``every_steps`` steps (and the first and last), counts totals for the summary."""

    def __init__(self, *, every_steps: int, total_steps: int, embodiments: Sequence[str],
                 loss_config: LossConfig, seq_len: int, flops_model: Any, peak_flops: float | None,
                 accelerator: Any, loader: Any, mixture: Any, steps_per_epoch: int) -> None:  # fmt: skip
        self.logger: MetricsLogger | None = (
            None  # opened by the trainer once it knows the wandb run to resume
        )
        self.every_steps, self.total_steps = every_steps, total_steps
        self.embodiments, self.loss_config, self.seq_len = list(embodiments), loss_config, seq_len
        self.flops_model, self.peak_flops, self.accelerator = flops_model, peak_flops, accelerator
        self.loader, self.mixture, self.steps_per_epoch = loader, mixture, steps_per_epoch
        self.world = accelerator.num_processes
        self.window = _Window(self.embodiments, loss_config)
        self.totals = {
            "tokens": 0,
            "capacity": 0,
            "seconds": 0.0,
            "steps": 0,
            "eval_s": 0.0,
            "checkpoint_s": 0.0,
        }
        self.lr = math.nan  # the learning rate after the last step, set by the trainer

    def flops_of(self, batch: PackedBatch) -> float:
        """Model FLOPs of one packed micro-batch (attention over each sample's own context)."""
        from omnisat_train.training.flops import packed_attention_context

        lens = [n for row in batch.seq_lens for n in row]
        targets = int((batch.vis_mask[:, 1:] | batch.act_mask[:, 1:]).sum()) + len(batch.seq_lens)
        return self.flops_model.step_flops(sum(lens), packed_attention_context(lens), head_tokens=targets)

    def after_step(self, out: StepResult, progress: Any) -> dict[str, float]:
        """Count an applied step; log the window when the cadence says so. Returns what was logged."""
        capacity = out.rows * self.seq_len
        self.window.add(out, capacity)
        for k, v in (("tokens", out.tokens), ("capacity", capacity), ("seconds", out.seconds), ("steps", 1)):
            self.totals[k] += v
        step = progress.step
        if not (step % self.every_steps == 0 or step == 1 or step == self.total_steps):
            return {}
        metrics = self._window_metrics(progress)
        self.logger.log(metrics, step=step)
        return metrics

    def log_skipped(self, progress: Any) -> None:
        self.logger.log({"health/nonfinite_steps": progress.nonfinite_total}, step=progress.step + 1)

    def _window_metrics(self, progress: Any) -> dict[str, float]:
        w = self.window
        metrics = w.loss_metrics()
        metrics.update(
            perf_metrics(
                step_seconds=w.seconds, tokens=w.tokens, samples=w.samples, capacity_tokens=w.capacity,
                flops=w.flops, n_devices=self.world, peak_flops=self.peak_flops,
                gpu_mem_bytes=torch.cuda.max_memory_allocated() if torch.cuda.is_available() else None,
            )
        )  # fmt: skip
        metrics["perf/step_s"] = w.seconds / w.steps
        metrics["optim/lr"] = self.lr
        if w.grad_norm is not None:
            metrics["optim/grad_norm"] = w.grad_norm
        metrics["health/nonfinite_steps"] = progress.nonfinite_total
        metrics.update(self._data_metrics())
        metrics["data/epoch"] = progress.step / self.steps_per_epoch
        self.window = _Window(self.embodiments, self.loss_config)
        return metrics

    def _data_metrics(self) -> dict[str, float]:
        """Realized mixture over all ranks so far: ``data/ratio/<emb>`` (share of samples), the target ratio and
        ``data/tokens/<emb>``."""
        loader = self.loader
        local = torch.tensor(
            [loader.samples.get(e, 0) for e in self.embodiments]
            + [loader.tokens.get(e, 0) for e in self.embodiments],
            dtype=torch.float64,
        )
        if self.world > 1:
            local = self.accelerator.reduce(local.to(self.accelerator.device), reduction="sum").cpu()
        e = len(self.embodiments)
        samples, tokens = local[:e].tolist(), local[e:].tolist()
        total = sum(samples) or 1.0
        targets = self.mixture.target_ratios()
        out = {}
        for name, s, t in zip(self.embodiments, samples, tokens):
            if name in targets:
                out[f"data/ratio/{name}"] = s / total
                out[f"data/target/{name}"] = targets[name]
                out[f"data/tokens/{name}"] = t
        return out

    def log_run_start(self, vocab: Any, config: dict[str, Any]) -> None:
        """Tokenizer statistics and action-token usage, measured on (up to 256 of) each source's training
        episodes: tokenizer-agnostic, so FAST/BEAST/binning runs report the same numbers."""
        stats: dict[str, float] = {"vocab_size": float(vocab.size)}
        counts: dict[str, np.ndarray] = {}
        for src in self.loader.sources:
            emb = src.source.embodiment
            eps = [src[i] for i in range(min(256, len(src)))]
            packets = [np.asarray(f.action_ids) for ep in eps for f in ep.frames]
            if not packets:
                continue
            lengths = np.array([len(p) for p in packets], dtype=np.float64)
            stats[f"act_tokens_per_chunk/{emb}"] = float(lengths.mean())
            fps, steps = eps[0].meta.get("fps"), eps[0].meta.get("chunk_steps")
            if fps and steps:
                stats[f"act_tokens_per_s/{emb}"] = float(lengths.mean() / (steps / fps))
            ids = np.concatenate(packets).astype(np.int64)
            counts[f"action/{emb}"] = counts.get(f"action/{emb}", 0) + np.bincount(ids, minlength=vocab.size)
        self.logger.log_run_start(tokenizer_stats=stats, codebook_counts=counts, config=config)

    def summary(self, losses: Sequence[float], step: int, first_step: int, t_start: float, t_loop: float,
                nonfinite_total: int) -> dict[str, float]:  # fmt: skip
        """Totals of this process's run (a resumed run counts from where it resumed)."""
        t = self.totals
        out = {
            "steps": float(step),
            "first_step": float(first_step),
            "wall_s": time.perf_counter() - t_start,
            "setup_s": t_loop - t_start,
            "train_s": t["seconds"],
            "eval_s": t["eval_s"],
            "checkpoint_s": t["checkpoint_s"],
            "tokens_per_s": t["tokens"] / t["seconds"] if t["seconds"] else 0.0,
            "packing_efficiency": t["tokens"] / t["capacity"] if t["capacity"] else 0.0,
            "nonfinite_steps": float(nonfinite_total),
        }
        finite = [x for x in losses if math.isfinite(x)]
        if finite:
            k = min(5, len(finite))
            out.update(loss_start=finite[0], loss_end=finite[-1], loss_start_mean5=float(np.mean(finite[:k])),
                       loss_end_mean5=float(np.mean(finite[-k:])))  # fmt: skip
        return out
