"""Part 2: tokens/s and MFU of Emu3-width decoders (hidden 4096, SwiGLU 14336, 32 query / 8 KV heads, 184,622-row
embedding and head; depth scaled down to ~1B and ~3B decoder parameters), bf16, packed 8k rows, activation
checkpointing off and on, at the largest micro-batch that fits.

Each step is the project's own ``train_step`` (accelerate, autocast, chunked CE at the target positions, clipping,
AdamW), on rows packed by :class:`~omnisat_train.core.packing.SequencePacker` and collated by
:class:`~omnisat_train.core.packing.PackingCollator` for the attention path the check selects. FLOPs are the
trainer's own (``TrainingMetrics.flops_of``: :class:`~omnisat_train.training.flops.FlopsModel` with the packed
attention context and the head at target positions only); MFU divides by ``flops.peak_flops_per_device``.

The weights are bf16 with bf16 AdamW moments (8 bytes per parameter): the 3B decoder with its 1.5B-parameter
embedding and head does not fit one 80 GB GPU with fp32 master weights (16-18 bytes per parameter). The matrix
work, which MFU measures, is the same bf16 work as under DeepSpeed.

The micro-batch search doubles until a step runs out of memory, then bisects, each probe one warm-up and a few
timed steps; it stops early when the next probe would not finish in the part's time.
"""

from __future__ import annotations

import statistics
import time
import types
from dataclasses import asdict
from typing import Any

import torch

from benchmarks.gpu_check import memory
from benchmarks.gpu_check.harness import (
    EMBODIMENTS,
    build_decoder,
    cuda_available,
    free_device_memory,
    is_oom,
    memory_gb,
    model_config,
    packed_rows,
    parameter_counts,
    reset_peak,
    select_attn_implementation,
    timed,
)
from benchmarks.gpu_check.outcome import CheckFailed, Deadline, guarded, overall
from benchmarks.gpu_check.plan import MfuPlan, Plan, Widths
from omnisat_train.core.loss import LossConfig
from omnisat_train.core.packing import PackingCollator


def recipe(
    p: MfuPlan, attn: str, layers: int, checkpointing: bool, deepspeed_config: str | None = None
) -> Any:
    """The run config of one measurement (one micro-batch per step, bf16)."""
    from omnisat_train.training.config import DataConfig, DistributedConfig, RecipeConfig, TrainConfig

    return RecipeConfig(
        name="gpu_check",
        model=model_config(p.widths, layers, p.seq_len, dtype="bfloat16", attn=attn, checkpointing=checkpointing),
        data=DataConfig(seq_len=p.seq_len, num_workers=0),
        train=TrainConfig(lr=1e-5, global_batch_size=None, grad_accum_steps=1, micro_batch_size=1,
                          mixed_precision="bf16", warmup_steps=0),
        distributed=DistributedConfig(deepspeed_config=deepspeed_config),
    )  # fmt: skip


class Stepper:
    """A prepared decoder + optimizer stepping the project's ``train_step`` on given micro-batches."""

    def __init__(self, accelerator: Any, cfg: Any, device: str) -> None:
        from omnisat_train.training.flops import FlopsModel
        from omnisat_train.training.model import build_optimizer, build_scheduler
        from omnisat_train.training.run_metrics import TrainingMetrics

        m = cfg.model
        self.widths = Widths(m.hidden_size, m.intermediate_size, m.num_attention_heads, m.num_key_value_heads,
                             m.vocab_size)  # fmt: skip
        self.device, self.cfg, self.accelerator = device, cfg, accelerator
        model = build_decoder(self.widths, m.num_hidden_layers, m.max_position_embeddings, device=device,
                              dtype=m.dtype, attn=m.attn_implementation, checkpointing=m.gradient_checkpointing)  # fmt: skip
        model.train()
        self.counts = parameter_counts(model)
        flops_model = FlopsModel.from_model(model)
        # The trainer's own accounting, called on a stand-in that holds only what the method reads.
        self.flops_of = lambda batch: TrainingMetrics.flops_of(
            types.SimpleNamespace(flops_model=flops_model), batch
        )
        optimizer = build_optimizer(model, cfg.train)
        self.scheduler = build_scheduler(optimizer, cfg.train, 0, 1_000_000)
        self.model, self.optimizer = accelerator.prepare(model, optimizer)

    def step(self, batch: Any) -> Any:
        from omnisat_train.training.step import train_step

        return train_step(
            self.model, self.optimizer, self.scheduler, self.accelerator, [batch], embodiments=EMBODIMENTS,
            loss_config=LossConfig(), clip_grad_norm=self.cfg.train.clip_grad_norm, flops_of=self.flops_of,
        )  # fmt: skip

    def close(self) -> None:
        engine = self.model
        if hasattr(engine, "destroy"):  # DeepSpeed's engine: frees its optimizer's flat buffers
            engine.destroy()
        self.model = self.optimizer = self.scheduler = None
        self.accelerator.free_memory()
        free_device_memory()


def probe(stepper: Stepper, rows: list, mb: int, p: MfuPlan, peak_flops: float | None,
          memory_inputs: dict[str, Any], timed_steps: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Warm-up + timed steps at micro-batch ``mb``: throughput, MFU and peak memory, or ``fits: False``."""
    from omnisat_train.training.flops import mfu

    attn = stepper.cfg.model.attn_implementation
    batch = PackingCollator(p.seq_len, 0, attn_implementation=attn, mask_dtype=torch.bfloat16)(rows[:mb])
    device = stepper.device
    reset_peak(device)
    oom = None
    try:
        for _ in range(p.warmup_steps):
            stepper.step(batch)
        times, result = [], None
        for _ in range(timed_steps or p.timed_steps):
            result, seconds = timed(lambda: stepper.step(batch), device)
            times.append(seconds)
    except Exception as e:
        if not is_oom(e):
            raise
        oom = str(e).strip().splitlines()[0][:300]
    if oom is not None:  # outside the except block, so the traceback's frames (and their tensors) are gone
        stepper.optimizer.zero_grad(set_to_none=True)
        free_device_memory()
        return {"micro_batch": mb, "fits": False, "error": oom}
    step_s = statistics.median(times)
    mem = memory_gb(device)
    stepper.optimizer.zero_grad(set_to_none=True)
    after = memory_gb(device)
    record = {
        "micro_batch": mb, "fits": True, "tokens": batch.num_tokens, "packing_efficiency": round(batch.efficiency, 4),
        "timed_steps": len(times), "step_s": round(step_s, 4), "tokens_per_s": round(batch.num_tokens / step_s, 1),
        "step_flops": result.flops, "achieved_tflops": round(result.flops / step_s / 1e12, 2),
        "mfu": None if peak_flops is None else round(mfu(result.flops, step_s, 1, peak_flops), 4),
        "loss": result.loss, "applied": result.applied, "grad_norm": result.grad_norm,
        "memory_gb": mem, "steady_allocated_gb": None if after is None else after["allocated"],
        "memory_inputs": {**memory_inputs, "rows": mb, "tokens": mb * p.seq_len},
    }  # fmt: skip
    if not (result.applied and result.loss == result.loss and abs(result.loss) < 1e4):
        raise CheckFailed(f"non-finite or absurd loss {result.loss} at micro-batch {mb}", **record)
    return record


def search(stepper: Stepper, p: MfuPlan, peak_flops: float | None, memory_inputs: dict[str, Any],
           seconds: float) -> dict[str, Any]:  # fmt: skip
    """Double the micro-batch until it does not fit, then bisect; stop when the next probe would not finish."""
    end = time.monotonic() + seconds
    rows = packed_rows(p.max_micro_batch, p.seq_len, p.sample_lengths, p.widths.vocab_size)
    probes: list[dict[str, Any]] = []
    fit, no_fit, stopped = 0, None, None
    per_row_s = None  # wall seconds of a probe per row: collation on the host + warm-up + timed steps
    mb = 1
    while True:
        if per_row_s is not None and time.monotonic() + 1.2 * per_row_s * mb > end:
            stopped = f"time budget: the micro-batch {mb} probe would not finish"
            break
        t0 = time.monotonic()
        r = probe(stepper, rows, mb, p, peak_flops, memory_inputs)
        probes.append(r)
        if r["fits"]:
            fit = mb
            per_row_s = (time.monotonic() - t0) / mb
        else:
            no_fit = mb
        if no_fit is None:
            if mb >= p.max_micro_batch:
                stopped = f"reached the plan's cap of {p.max_micro_batch} rows"
                break
            mb = min(2 * mb, p.max_micro_batch)
        elif no_fit - fit <= 1:
            break
        else:
            mb = (fit + no_fit) // 2
    best = max((r for r in probes if r["fits"]), key=lambda r: r["micro_batch"], default=None)
    # The reported throughput: the largest fitting micro-batch timed again over more steps, when time is left.
    if p.confirm_steps and best is not None:
        longer = (p.warmup_steps + p.confirm_steps) / (p.warmup_steps + p.timed_steps)
        if time.monotonic() + 1.2 * per_row_s * best["micro_batch"] * longer < end:
            again = probe(stepper, rows, best["micro_batch"], p, peak_flops, memory_inputs, p.confirm_steps)
            best = again if again["fits"] else best
    return {"largest_fitting_micro_batch": fit or None, "smallest_failing_micro_batch": no_fit,
            "search_stopped": stopped, "best": best, "probes": probes}  # fmt: skip


def measure(accelerator: Any, p: MfuPlan, label: str, layers: int, checkpointing: bool, attn: str,
            peak_flops: float | None, seconds: float) -> dict[str, Any]:  # fmt: skip
    device = accelerator.device.type
    t0 = time.monotonic()
    stepper = Stepper(accelerator, recipe(p, attn, layers, checkpointing), device)
    try:
        build_s = time.monotonic() - t0
        inputs = memory.MemoryInputs.for_decoder(
            stepper.widths, layers, stepper.counts["params_total"], rows=1, seq_len=p.seq_len,
            checkpointing=checkpointing, attn=attn, zero_stage=None, weight_bytes=2,
        )  # fmt: skip
        out = search(stepper, p, peak_flops, asdict(inputs), seconds - build_s)
        return {"model": label, "layers": layers, "activation_checkpointing": checkpointing, **stepper.counts,
                "build_s": round(build_s, 2), **out}  # fmt: skip
    finally:
        stepper.close()


def run(plan: Plan, deadline: Deadline, work: Any) -> dict[str, Any]:
    from omnisat_train.training.distributed import build_accelerator
    from omnisat_train.training.flops import peak_flops_per_device

    p = plan.mfu
    device = "cuda" if cuda_available() else "cpu"
    attn, why = select_attn_implementation(device)
    name = torch.cuda.get_device_name() if device == "cuda" else None
    peak = peak_flops_per_device(name)
    accelerator = build_accelerator(recipe(p, attn, 1, False))
    configs = [(label, layers, ckpt) for label, layers in p.models for ckpt in (False, True)]
    cases = []
    for i, (label, layers, ckpt) in enumerate(configs):
        share = deadline.left() / (len(configs) - i)

        def one(
            label: str = label, layers: int = layers, ckpt: bool = ckpt, share: float = share
        ) -> dict[str, Any]:
            deadline.require(min(share, 5.0), f"{label} checkpointing={ckpt}")
            return measure(accelerator, p, label, layers, ckpt, attn, peak, share)

        cases.append(guarded(f"{label}-{'ckpt' if ckpt else 'no_ckpt'}", one))
    return {"status": overall(cases), "device": device, "device_name": name, "peak_flops_per_device": peak,
            "attn_implementation": attn, "attn_why": why, "seq_len": p.seq_len, "cases": cases}  # fmt: skip
