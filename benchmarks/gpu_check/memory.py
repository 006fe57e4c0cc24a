"""Part 3: launch/README.md's memory arithmetic as one function (:func:`predict`), checked against
``torch.cuda.max_memory_allocated``.

:func:`predict` gives, per GPU and in bytes, what the caching allocator holds at the peak of a training step:

* model state: DeepSpeed ZeRO-2 ``2Ψ + 16Ψ/N`` (bf16 weights; fp32 gradient accumulation, fp32 master, Adam m and
  v sharded; ``14Ψ/N`` with bf16 accumulation), ZeRO-3 ``18Ψ/N`` (``16Ψ/N``) plus the gathered working set
  (``stage3_max_live_parameters`` = 1e9 bf16 values); without DeepSpeed weights, gradients and both Adam moments in
  the weights' dtype: ``4 · bytes(weight) · Ψ`` (16 bytes/param in fp32, 8 in bf16);
* activations: ``201,352`` bytes per token per layer at Emu3's widths without checkpointing (measured by
  ``benchmarks.activation_memory``; ``20·d + 4·d_kv + 8·d_ff`` scaled by the measured/formula ratio at other
  widths), or with checkpointing the layer inputs (``2·d`` per token per layer) plus one layer recomputed; and
  the final norm's ``6·d + 4`` per token either way;
* the loss's logits chunk: ``chunk_size × V`` bf16 head output plus its fp32 copy (6 bytes per entry);
* the sdpa/eager 4-D packing mask, ``rows × L²`` bf16 values (flash varlen has none);
* ZeRO-2's all-gather bucket (``allgather_bucket_size`` 5e8 bf16 values, launch/ds_zero2.json);
* without DeepSpeed, the fp32 copies of all hidden states that accelerate's autocast wrapper returns
  (``(L + 1) · 4d`` per token; measured on CPU: every ``hidden_states`` entry comes back as float32).

The CUDA/NCCL context and the allocator's cached-but-free blocks are outside ``max_memory_allocated``; the README's
"buffers + context" column holds them. On the GPU the part measures ZeRO-2 on one GPU (the ``emu3_8b`` per-GPU
setting, depth scaled down) and compares every ``mfu`` run too; where measured and predicted differ by more than
10% it reports the measured figure to put in the README. On CPU it computes the predictions only.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from benchmarks.gpu_check.harness import (
    GB,
    cuda_available,
    memory_gb,
    packed_rows,
    reset_peak,
    select_attn_implementation,
)
from benchmarks.gpu_check.outcome import Deadline, Skip, guarded, overall
from benchmarks.gpu_check.plan import EMU3, Plan, Widths

ROOT = Path(__file__).resolve().parents[2]
#: benchmarks.activation_memory at d=4096, d_ff=14336, 8 KV heads (launch/README.md), and the formula's value.
MEASURED_ACT_BYTES, FORMULA_ACT_BYTES = 201_352, 200_704
EMU3_8B_PARAMS = 8_492_011_520
ALLGATHER_BUCKET = 5e8  # launch/ds_zero2.json
STAGE3_MAX_LIVE = 1e9  # launch/ds_zero3.json
TOLERANCE = 0.10


@dataclass(frozen=True)
class MemoryInputs:
    """One GPU's share of a training step, as the README's arithmetic sees it."""

    n_params: int
    """Ψ: every parameter (embedding and head included)."""
    n_layers: int
    hidden_size: int
    kv_dim: int
    intermediate_size: int
    vocab_size: int
    rows: int
    """Packed rows per micro-batch."""
    seq_len: int
    checkpointing: bool
    attn: str
    """sdpa / eager (a 4-D mask) or flash_attention_2 (none)."""
    zero_stage: int | None
    """None: no DeepSpeed (weights, gradients, Adam m and v all in ``weight_bytes``)."""
    world: int = 1
    weight_bytes: int = 2
    """Without DeepSpeed: bytes per weight (bf16 2, fp32 4)."""
    grad_accum_fp32: bool = True
    """DeepSpeed ``data_types.grad_accum_dtype: fp32`` (the project's JSONs)."""
    loss_chunk: int = 2048
    """``loss.chunk_size``."""
    tokens: int | None = None
    """Tokens per micro-batch; None: ``rows × seq_len``."""

    @classmethod
    def for_decoder(cls, widths: Widths, layers: int, n_params: int, **kw: Any) -> MemoryInputs:
        return cls(n_params=n_params, n_layers=layers, hidden_size=widths.hidden_size, kv_dim=widths.kv_dim,
                   intermediate_size=widths.intermediate_size, vocab_size=widths.vocab_size, **kw)  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MemoryInputs:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def activation_bytes_per_token_layer(hidden: int, kv_dim: int, intermediate: int) -> float:
    """What one decoder layer keeps for backward per token without checkpointing (bf16, sdpa/flash)."""
    formula = 20 * hidden + 4 * kv_dim + 8 * intermediate
    return formula * MEASURED_ACT_BYTES / FORMULA_ACT_BYTES


def final_norm_bytes_per_token(hidden: int) -> float:
    """The final RMSNorm's saved tensors (fp32 input copy + bf16 output + the RMS statistic): 24,580 bytes at
    d = 4096, measured by ``benchmarks.activation_memory``; outside the checkpointed layers."""
    return 6 * hidden + 4


def predict(m: MemoryInputs) -> dict[str, float]:
    """Bytes per GPU at the peak of a step, by term, and their ``total`` (see the module docstring)."""
    if m.attn == "eager":
        raise ValueError(
            "predict: eager attention keeps 192·S² bytes per layer; the README rules it out at 8k"
        )
    psi, n = float(m.n_params), m.world
    if m.zero_stage is None:
        state = 4 * m.weight_bytes * psi
    elif m.zero_stage == 2:
        state = 2 * psi + (16 if m.grad_accum_fp32 else 14) * psi / n
    elif m.zero_stage == 3:
        state = (18 if m.grad_accum_fp32 else 16) * psi / n + 2 * STAGE3_MAX_LIVE
    else:
        raise ValueError(f"predict: zero_stage must be None, 2 or 3, got {m.zero_stage}")
    tokens = m.tokens if m.tokens is not None else m.rows * m.seq_len
    per_layer = activation_bytes_per_token_layer(m.hidden_size, m.kv_dim, m.intermediate_size)
    if m.checkpointing:
        activations = 2 * m.hidden_size * tokens * m.n_layers + per_layer * tokens
    else:
        activations = per_layer * tokens * m.n_layers
    activations += final_norm_bytes_per_token(m.hidden_size) * tokens
    terms = {
        "model_state": state,
        "activations": activations,
        "logits_chunk": 6.0 * m.loss_chunk * m.vocab_size,
        "packing_mask": 0.0 if m.attn.startswith("flash") else 2.0 * m.rows * m.seq_len**2,
        "deepspeed_buckets": 2 * ALLGATHER_BUCKET if m.zero_stage == 2 else 0.0,
        # Without DeepSpeed, accelerate's mixed-precision forward returns every output in fp32, and the loss asks
        # for all hidden states (``output_hidden_states``): L + 1 fp32 copies at the end of the forward.
        "fp32_hidden_states": 4.0 * m.hidden_size * tokens * (m.n_layers + 1)
        if m.zero_stage is None
        else 0.0,
    }
    terms["total"] = sum(terms.values())
    return terms


def in_gb(terms: dict[str, float]) -> dict[str, float]:
    return {k: round(v / GB, 2) for k, v in terms.items()}


def readme_arithmetic() -> dict[str, Any]:
    """The README's own numbers for Emu3 8.5B (the test checks them against the README's tables)."""
    d, kv, ff, layers, row = EMU3.hidden_size, EMU3.kv_dim, EMU3.intermediate_size, 32, 8192
    per_layer = activation_bytes_per_token_layer(d, kv, ff)
    norm = final_norm_bytes_per_token(d) * row
    out: dict[str, Any] = {"params": EMU3_8B_PARAMS, "activation_bytes_per_token_layer": per_layer,
                           "activations_8k_row_gb": round((per_layer * row * layers + norm) / GB, 1),
                           "checkpointed_8k_row_gb": round((2 * d * row * layers + norm) / GB, 1),
                           "recomputed_layer_gb": round(per_layer * row / GB, 2),
                           "logits_chunk_fp32_gb": round(4 * 2048 * EMU3.vocab_size / GB, 2)}  # fmt: skip
    for stage in (2, 3):
        for world in (8, 16):
            m = MemoryInputs.for_decoder(EMU3, layers, EMU3_8B_PARAMS, rows=1, seq_len=row, checkpointing=True,
                                         attn="flash_attention_2", zero_stage=stage, world=world)  # fmt: skip
            state = predict(m)["model_state"] - (2 * STAGE3_MAX_LIVE if stage == 3 else 0)
            out[f"zero{stage}_{world}gpu_model_state_gb"] = round(state / GB, 1)
            out[f"zero{stage}_{world}gpu_allocated_gb"] = in_gb(predict(m))["total"]
    return out


def comparison(source: str, label: str, inputs: MemoryInputs, measured: dict[str, float] | None,
               steady_gb: float | None) -> dict[str, Any]:  # fmt: skip
    """Predicted vs ``max_memory_allocated`` of one measured configuration."""
    predicted = predict(inputs)
    record: dict[str, Any] = {"source": source, "config": label, "inputs": asdict(inputs),
                              "predicted_gb": in_gb(predicted)}  # fmt: skip
    if measured is None:
        return record
    peak = measured["max_allocated"]
    ratio = peak * GB / predicted["total"]
    record.update(measured_max_allocated_gb=peak, measured_max_reserved_gb=measured["max_reserved"],
                  measured_steady_allocated_gb=steady_gb, ratio=round(ratio, 3),
                  within_tolerance=abs(ratio - 1) <= TOLERANCE)  # fmt: skip
    if not inputs.checkpointing and inputs.zero_stage is None and steady_gb is not None:
        # Non-DeepSpeed: steady = weights + Adam moments (gradients freed); the peak adds the gradients and the
        # other terms of predict: solve for the activations' bytes per token per layer.
        grads = inputs.weight_bytes * inputs.n_params
        rest = predicted["logits_chunk"] + predicted["packing_mask"] + predicted["fp32_hidden_states"]
        tokens = inputs.tokens or inputs.rows * inputs.seq_len
        implied = (peak * GB - steady_gb * GB - grads - rest) / (tokens * inputs.n_layers)
        record["implied_activation_bytes_per_token_layer"] = round(implied)
    return record


def zero2_case(plan: Plan, checkpointing: bool, deadline: Deadline) -> dict[str, Any]:
    """ZeRO-2 on this one device through the project's accelerator, model and ``train_step``."""
    import importlib.util

    from benchmarks.gpu_check.mfu import Stepper, recipe
    from omnisat_train.core.packing import PackingCollator
    from omnisat_train.training.distributed import build_accelerator

    if importlib.util.find_spec("deepspeed") is None:
        raise Skip("deepspeed not installed")
    m = plan.memory
    device = "cuda" if cuda_available() else "cpu"
    attn, _ = select_attn_implementation(device)
    mfu_plan = dataclasses.replace(plan.mfu, widths=m.widths, seq_len=m.seq_len)
    cfg = recipe(mfu_plan, attn, m.layers, checkpointing, str(ROOT / "launch" / "ds_zero2.json"))
    _reset_accelerate()
    accelerator = build_accelerator(cfg)
    stepper = Stepper(accelerator, cfg, device)
    try:
        after_prepare = memory_gb(device)
        rows = packed_rows(m.micro_batch, m.seq_len, plan.mfu.sample_lengths, m.widths.vocab_size)
        batch = PackingCollator(m.seq_len, 0, attn_implementation=attn, mask_dtype=_bf16())(rows)
        reset_peak(device)
        losses = [stepper.step(batch).loss for _ in range(3)]
        measured = memory_gb(device)
        inputs = MemoryInputs.for_decoder(m.widths, m.layers, stepper.counts["params_total"], rows=m.micro_batch,
                                          seq_len=m.seq_len, checkpointing=checkpointing, attn=attn, zero_stage=2)  # fmt: skip
        record = comparison("memory", f"zero2-1gpu-{m.layers}layers-{'ckpt' if checkpointing else 'no_ckpt'}",
                            inputs, measured, None if measured is None else measured["allocated"])  # fmt: skip
        record.update(after_prepare_gb=after_prepare, losses=losses, engine=type(stepper.model).__name__)
        return record
    finally:
        stepper.close()
        _reset_accelerate()


def _bf16() -> Any:
    import torch

    return torch.bfloat16


def _reset_accelerate() -> None:
    """A new Accelerator (another DeepSpeed config) in this process needs accelerate's singletons reset, as the
    trainer does between runs; the process group stays up."""
    import os

    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()
    os.environ.pop("ACCELERATE_USE_DEEPSPEED", None)


def run(plan: Plan, deadline: Deadline, work: Path) -> dict[str, Any]:
    cases = [guarded("readme_arithmetic", readme_arithmetic)]
    for ckpt in plan.memory.checkpointing:

        def one(ckpt: bool = ckpt) -> dict[str, Any]:
            deadline.require(20, f"ZeRO-2 checkpointing={ckpt}")
            if not ckpt and cuda_available():
                used = memory_gb("cuda")
                if used is not None and used["allocated"] > 1.0:
                    raise Skip(f"{used['allocated']} GB still allocated after the previous engine")
            return zero2_case(plan, ckpt, deadline)

        cases.append(guarded(f"zero2-{'ckpt' if ckpt else 'no_ckpt'}", one))

    # Every mfu measurement (it ran in its own process before this one).
    comparisons = [c for c in cases[1:] if c["status"] == "ok"]
    mfu_file = work / "parts" / "mfu.json"
    if mfu_file.is_file():
        for c in json.loads(mfu_file.read_text()).get("cases", []):
            for p in c.get("probes", []):
                if p.get("fits") and "memory_inputs" in p:
                    label = f"mfu-{c['model']}-{'ckpt' if c['activation_checkpointing'] else 'no_ckpt'}-mb{p['micro_batch']}"
                    comparisons.append(comparison("mfu", label, MemoryInputs.from_dict(p["memory_inputs"]),
                                                  p.get("memory_gb"), p.get("steady_allocated_gb")))  # fmt: skip
    measured = [c for c in comparisons if "ratio" in c]
    corrections = [{"config": c["config"], "predicted_gb": c["predicted_gb"]["total"],
                    "measured_gb": c["measured_max_allocated_gb"], "ratio": c["ratio"],
                    **({"implied_activation_bytes_per_token_layer": c["implied_activation_bytes_per_token_layer"]}
                       if "implied_activation_bytes_per_token_layer" in c else {})}
                   for c in measured if not c["within_tolerance"]]  # fmt: skip
    return {"status": overall(cases), "tolerance": TOLERANCE, "cases": cases,
            "comparisons": [c for c in comparisons if c.get("source") == "mfu"],
            "measured": len(measured), "corrections_needed": corrections,
            "note": None if measured else "no GPU measurement: predictions only"}  # fmt: skip
