"""One optimizer step, lerobot's way: accumulate -> autocast -> backward -> clip on sync -> step -> schedule.

The loss is the plugin core's (:mod:`omnisat_train.core.loss`): per (type, embodiment) sums divided by the target
counts of the *whole* optimizer step, all micro-batches and all ranks (counted before the first forward), so
gradient accumulation and data parallelism give exactly the gradient of one big batch. ``vla_loss`` multiplies
each micro-batch loss by ``grad_divisor(GA, world)`` once, undoing the ``1/GA`` of ``accelerator.backward`` /
DeepSpeed's ``engine.backward`` and the ``1/world`` of DDP/ZeRO gradient averaging.

A step whose loss (or gradient norm) is NaN/inf on any rank is not applied: no parameter, optimizer-state or
learning-rate update. Under DeepSpeed the engine steps inside ``backward`` and already refuses non-finite
gradients (its overflow check); the step reads ``engine.was_step_applied()``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from omnisat_train.core.loss import LossConfig, LossMetrics, TargetCounts, grad_divisor, vla_loss
from omnisat_train.core.packing import PackedBatch

log = logging.getLogger("omnisat_train.train")


@dataclass
class StepResult:
    """What one optimizer step did, summed over its micro-batches and all ranks (``step``, ``seconds`` and
    ``logged`` are filled in by the trainer; ``on_step`` callbacks receive it)."""

    loss: float
    """L of the step (NaN/inf when non-finite)."""
    applied: bool
    """The parameters were updated (False: a skipped non-finite step)."""
    grad_norm: float | None
    """Global gradient norm before clipping."""
    metrics: LossMetrics
    """Per-type, per-embodiment CE sums, target counts and action accuracy (all ranks)."""
    tokens: int
    """Real (non-padding) tokens."""
    samples: int
    rows: int
    flops: float
    """Model FLOPs (fwd + bwd, :mod:`.flops`)."""
    step: int = 0
    """Optimizer steps completed after this one (skipped ones not counted)."""
    seconds: float = 0.0
    """Wall time of the step, data loading included."""
    logged: dict[str, float] = field(default_factory=dict)
    """The metrics logged at this step (empty between logging steps)."""


def train_step(
    model: torch.nn.Module,
    optimizer: Any,
    scheduler: Any,
    accelerator: Any,
    micro_batches: Sequence[PackedBatch],
    *,
    embodiments: Sequence[str],
    loss_config: LossConfig,
    clip_grad_norm: float | None,
    flops_of: Callable[[PackedBatch], float] | None = None,
) -> StepResult:
    """Accumulate over ``micro_batches`` (this rank's GA micro-batches of one step) -> autocast -> backward ->
    clip on sync -> step -> schedule. Every rank calls it with the same number of micro-batches."""
    ga = len(micro_batches)
    if ga != accelerator.gradient_accumulation_steps:
        raise ValueError(
            f"{ga} micro-batches for gradient_accumulation_steps={accelerator.gradient_accumulation_steps}"
        )
    # Pass 1: the step's target counts N_k^e over every micro-batch of every rank (one small all-reduce).
    counts = TargetCounts.from_batches(micro_batches, len(embodiments)).all_reduce()
    divisor = grad_divisor(ga, accelerator.num_processes)

    # Pass 2: forward/backward; each micro-batch contributes its exact share of L.
    stats = LossMetrics(embodiments, loss_config)
    share = torch.zeros((), dtype=torch.float64)
    flops = 0.0
    grad_norm = None
    for i, batch in enumerate(micro_batches):
        with accelerator.accumulate(model):
            if accelerator.sync_gradients != (i == ga - 1):
                raise RuntimeError(
                    "accelerate's accumulation counter is out of step with the loop's micro-batches"
                )
            with accelerator.autocast():
                out = vla_loss(model, batch.to(accelerator.device), counts, loss_config, grad_divisor=divisor)
            # Under DeepSpeed this also runs engine.step() on the last micro-batch (clipping inside the engine).
            accelerator.backward(out.loss)
            stats.update(out)
            share += out.share.double().cpu()
            flops += flops_of(batch) if flops_of is not None else 0.0
            if accelerator.sync_gradients:
                # Without DeepSpeed: clip now (inf = measure only). With it: the norm the engine just computed.
                norm = accelerator.clip_grad_norm_(model.parameters(), clip_grad_norm or math.inf)
                grad_norm = None if norm is None else float(norm)

    # One all-reduce for everything the step reports (and for the skip decision, so all ranks agree).
    e = len(embodiments)
    sizes = [
        sum(b.num_tokens for b in micro_batches),  # tokens
        sum(len(row) for b in micro_batches for row in b.seq_lens),  # samples
        sum(len(b.seq_lens) for b in micro_batches),  # rows
        flops,
    ]
    local = torch.cat([
        share.view(1), stats.ce_sum.flatten(), stats.count.flatten().double(), stats.act_correct.double(),
        torch.tensor(sizes, dtype=torch.float64),
    ])  # fmt: skip
    total = (
        accelerator.reduce(local.to(accelerator.device), reduction="sum").cpu()
        if accelerator.num_processes > 1
        else local
    )
    loss = float(total[0])
    stats.ce_sum = total[1 : 1 + 2 * e].view(2, e).clone()
    stats.count = total[1 + 2 * e : 1 + 4 * e].view(2, e).round().long()
    stats.act_correct = total[1 + 4 * e : 1 + 5 * e].round().long()
    tokens, samples, rows, flops = total[1 + 5 * e :].tolist()

    finite = math.isfinite(loss) and (grad_norm is None or math.isfinite(grad_norm))
    if _is_deepspeed(accelerator):
        # The engine has already stepped, or refused to (non-finite gradients): ask it which.
        applied = bool(model.was_step_applied())  # prepare() returned the DeepSpeedEngine itself
        if applied and not finite:
            log.warning("DeepSpeed applied a step whose loss was %s", loss)
    else:
        applied = finite
        if applied:
            optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    if applied:
        scheduler.step()
    return StepResult(loss, applied, grad_norm, stats, int(tokens), int(samples), int(rows), flops)


def _is_deepspeed(accelerator: Any) -> bool:
    return str(accelerator.distributed_type).split(".")[-1] == "DEEPSPEED"
