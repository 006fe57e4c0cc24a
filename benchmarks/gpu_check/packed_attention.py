"""Part 1: packed attention is exact. A packed micro-batch (several samples per row, block-causal) gives every target
token the cross-entropy it gets when its sample runs alone, through the project's own path:
:class:`~omnisat_train.core.packing.PackingCollator` (4-D mask for sdpa/eager, one padding-free row with
``cu_seq_lens`` for flash varlen), ``final_hidden_states`` and ``vla_loss``.

Tolerances: fp32 cases must agree to 1e-4 nats per token. bf16 cases are held to the error bf16 itself makes: the
same weights in fp32 give a per-token noise floor (alone, bf16 vs fp32), and packed-vs-alone must stay within it
(packing only changes the kernels' reduction order, a far smaller effect than bf16 weights and activations). Every
case also runs a control: the same rows with a mask that lets the samples see each other must *fail* the same
tolerance, or the case is inconclusive.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import torch
import torch.nn.functional as F

from benchmarks.gpu_check.harness import (
    EMBODIMENTS,
    build_decoder,
    cuda_available,
    flash_attn_available,
    rows_of_lengths,
)
from benchmarks.gpu_check.outcome import CheckFailed, Deadline, Skip, guarded, overall
from benchmarks.gpu_check.plan import Plan, Widths
from omnisat_train.core.loss import LossConfig, TargetCounts, final_hidden_states, vla_loss
from omnisat_train.core.packing import PackedBatch, PackingCollator, block_causal_mask

FP32_TOL = 1e-4
#: bf16 cases: never stricter than this (a floor of exactly 0 would make the check flaky on an all-equal run).
BF16_MIN_TOL = 1e-3
CE_CHUNK = 2048


@torch.no_grad()
def per_token_ce(model: torch.nn.Module, batch: PackedBatch, device: str) -> torch.Tensor:
    """fp32 cross-entropy of every target token, in row-major order (``[N]`` on CPU)."""
    batch = batch.to(device)
    hidden = final_hidden_states(model, batch)
    head = model.get_output_embeddings()
    sel = batch.vis_mask[:, 1:] | batch.act_mask[:, 1:]
    h, t = hidden[:, :-1][sel], batch.labels[:, 1:][sel]
    out = [F.cross_entropy(head(h[i : i + CE_CHUNK]).float(), t[i : i + CE_CHUNK], reduction="none")
           for i in range(0, len(h), CE_CHUNK)]  # fmt: skip
    return torch.cat(out).cpu()


def leaky(batch: PackedBatch, dtype: torch.dtype) -> PackedBatch:
    """The same rows with every row's samples attending to each other (the bug the packing must not have)."""
    whole = [[sum(lens)] for lens in batch.seq_lens]
    if batch.flash_kwargs:
        total = int(batch.flash_kwargs["cu_seq_lens_q"][-1])
        cu = torch.tensor([0, total], dtype=torch.int32)
        flash = {"cu_seq_lens_q": cu, "cu_seq_lens_k": cu, "max_length_q": total, "max_length_k": total}
        return dataclasses.replace(batch, flash_kwargs=flash)
    return dataclasses.replace(
        batch, attention_mask=block_causal_mask(whole, batch.input_ids.shape[1], dtype)
    )


def compare(model: torch.nn.Module, rows: list, seq_len: int, attn: str, device: str, dtype: torch.dtype,
            reference: torch.nn.Module | None = None) -> dict[str, Any]:  # fmt: skip
    """Packed vs alone for ``model``; with ``reference`` (the same weights in fp32) the tolerance is the bf16 floor."""
    collate = PackingCollator(seq_len, pad_id=0, attn_implementation=attn, mask_dtype=dtype)
    packed = collate(rows)
    samples = [s for row in rows for s in row]
    alone = [PackingCollator(len(s), 0, attn_implementation=attn, mask_dtype=dtype)([[s]]) for s in samples]

    ce_packed = per_token_ce(model, packed, device)
    ce_alone = torch.cat([per_token_ce(model, b, device) for b in alone])
    ce_leak = per_token_ce(model, leaky(packed, dtype), device)
    if ce_packed.shape != ce_alone.shape:
        raise CheckFailed(f"{len(ce_packed)} target tokens packed, {len(ce_alone)} alone")
    diff = (ce_packed - ce_alone).abs()
    leak = (ce_leak - ce_alone).abs()
    result: dict[str, Any] = {
        "attn_implementation": attn, "device": device, "dtype": str(dtype).removeprefix("torch."),
        "rows": [list(r) for r in packed.seq_lens], "target_tokens": len(diff),
        "mean_ce": round(float(ce_alone.mean()), 4),
        "max_abs_diff": float(diff.max()), "mean_abs_diff": float(diff.mean()),
        "leak_control_max_abs_diff": float(leak.max()),
    }  # fmt: skip
    if reference is not None:  # the reference's own fp32 masks (sdpa wants the mask in the query's dtype)
        ref_batches = [PackingCollator(len(s), 0, attn_implementation="sdpa")([[s]]) for s in samples]
        ce_ref = torch.cat([per_token_ce(reference, b, device) for b in ref_batches])
        floor = (ce_alone - ce_ref).abs()
        result.update(
            bf16_vs_fp32_max_abs_diff=float(floor.max()), bf16_vs_fp32_mean_abs_diff=float(floor.mean())
        )
        tol = max(float(floor.max()), BF16_MIN_TOL)
    else:
        tol = FP32_TOL
    result["tolerance"] = tol

    # The project's loss: the packed micro-batch's CE sums equal the sums over the samples run alone.
    counts = TargetCounts.from_batches([packed], len(EMBODIMENTS))
    with torch.no_grad():
        out_packed = vla_loss(model, packed.to(device), counts, LossConfig())
        out_alone = [vla_loss(model, b.to(device), counts, LossConfig()) for b in alone]
    sum_packed, sum_alone = out_packed.ce_sum, sum(o.ce_sum for o in out_alone)
    result["vla_loss_packed"] = float(out_packed.share)
    result["vla_loss_alone"] = float(sum(o.share for o in out_alone))
    result["vla_loss_ce_sum_max_rel_diff"] = float(
        ((sum_packed - sum_alone).abs() / sum_alone.abs().clamp(min=1e-12)).max()
    )

    if result["leak_control_max_abs_diff"] <= tol:
        raise CheckFailed(
            f"inconclusive: the leaking-mask control stays within the tolerance {tol:.2e}", **result
        )
    if result["max_abs_diff"] > tol:
        raise CheckFailed(f"packed per-token CE differs from alone by {result['max_abs_diff']:.3e} > {tol:.2e}",
                          **result)  # fmt: skip
    if result["vla_loss_ce_sum_max_rel_diff"] > max(tol, 1e-5):
        raise CheckFailed("vla_loss CE sums differ between packed and alone", **result)
    return result


def use_attention(model: torch.nn.Module, attn: str) -> None:
    """Switch a built model's attention kernel (the same weights)."""
    if model.config._attn_implementation == attn:
        return
    setter = getattr(model, "set_attn_implementation", None)
    if setter is not None:
        setter(attn)
    else:  # older transformers read the config at every forward
        model.config._attn_implementation = attn


def case(widths: Widths, layers: int, seq_len: int, rows_lengths: Any, *, attn: str, device: str,
         bf16: bool) -> dict[str, Any]:  # fmt: skip
    rows = rows_of_lengths(rows_lengths, widths.vocab_size)
    # bf16 cases: the weights are made in fp32 (the floor's reference, through sdpa: flash has no fp32 kernel)
    # and rounded to bf16 for the model under test.
    fp32 = build_decoder(
        widths, layers, seq_len, device=device, dtype="float32", attn="sdpa" if bf16 else attn
    )
    fp32.eval()
    if not bf16:
        return compare(fp32, rows, seq_len, attn, device, torch.float32)
    model = copy.deepcopy(fp32).to(torch.bfloat16)
    use_attention(model, attn)
    try:
        return compare(model, rows, seq_len, attn, device, torch.bfloat16, reference=fp32)
    finally:
        del model, fp32


def run(plan: Plan, deadline: Deadline, work: Any) -> dict[str, Any]:
    p = plan.packed_attention
    cases = []
    for attn in ("sdpa", "eager"):
        cases.append(guarded(f"cpu-float32-{attn}", lambda a=attn: case(
            p.cpu_widths, p.cpu_layers, p.cpu_seq_len, p.cpu_rows, attn=a, device="cpu", bf16=False)))  # fmt: skip
    if p.cpu_bf16:
        cases.append(guarded("cpu-bfloat16-sdpa", lambda: case(
            p.cuda_widths, p.cuda_layers, p.cuda_seq_len, p.cuda_rows, attn="sdpa", device="cpu", bf16=True)))  # fmt: skip

    def on_cuda(attn: str) -> dict[str, Any]:
        if not cuda_available():
            raise Skip("no CUDA device")
        if attn == "flash_attention_2" and not flash_attn_available():
            raise Skip("flash-attn not installed (no wheel carried): the flash varlen path is unchecked")
        deadline.require(10, f"cuda {attn}")
        try:
            return case(
                p.cuda_widths, p.cuda_layers, p.cuda_seq_len, p.cuda_rows, attn=attn, device="cuda", bf16=True
            )
        finally:
            torch.cuda.empty_cache()

    for attn in ("sdpa", "flash_attention_2"):
        cases.append(guarded(f"cuda-bfloat16-{attn}", lambda a=attn: on_cuda(a)))
    return {"status": overall(cases), "cases": cases}
