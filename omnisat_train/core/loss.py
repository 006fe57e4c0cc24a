"""The per-type, per-embodiment loss, exact under gradient accumulation and data parallelism.

The paper's objective for one optimizer step over the set E of embodiments present in it:

    L = (1/|E|) Σ_e ( λ_vis · L_vis^e + λ_act · L_act^e ),     L_k^e = S_k^e / N_k^e

where S_k^e is the summed cross-entropy over the step's targets of kind k (vis / act) of embodiment e and N_k^e
their count -- over *all* micro-batches and *all* ranks of the step. Averaging micro-batch means instead is wrong
as soon as masks are uneven (torchtitan's argument). So the training loop does two passes over the step's
micro-batches (torchtitan's pattern, per (kind, embodiment) instead of one global count):

    counts = TargetCounts.from_batches(micro_batches, num_embodiments).all_reduce()   # global N_k^e
    divisor = grad_divisor(accelerator.gradient_accumulation_steps, accelerator.num_processes)
    for batch in micro_batches:
        with accelerator.accumulate(model):
            out = vla_loss(model, batch, counts, config, grad_divisor=divisor)
            accelerator.backward(out.loss)       # the gradient of L, exactly, after GA and DP averaging

Each micro-batch's loss is its own weighted CE sum divided by the *global* counts, i.e. its exact share of L;
``out.loss`` multiplies that share by ``grad_divisor`` once, because ``accelerator.backward`` (and DeepSpeed's
``engine.backward``) divide by the accumulation steps and DDP/ZeRO average gradients over ranks.

Cross-entropy is computed from the final hidden states, only at target positions, ``chunk_size`` positions at a
time with the logits recomputed in backward: the ``[L, vocab]`` fp32 logits of the whole sequence (4.7 GB for
6.4k tokens at Emu3's 184k vocab) never exist.

With several data-parallel ranks ``vla_loss`` is a collective (like the counts' all-reduce): ranks hold different
numbers of target positions, but under ZeRO-3 (or FSDP) every call of the output head all-gathers its partitioned
weight, in forward and again in the backward recompute. So every rank runs as many head calls as the rank with the
most chunks, padding with empty chunks (zero positions: nothing added to the loss, no logits made); otherwise the
ranks' gathers pair up wrongly and gloo/NCCL fail or hang.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from omnisat_train.core.packing import PackedBatch

KINDS = ("vis", "act")


@dataclass(frozen=True)
class LossConfig:
    """Weights and memory knobs of :func:`vla_loss`."""

    lambda_vis: float = 0.3
    """λ_vis: weight of the per-embodiment vision (next VQ code) loss; 0.3 in the paper."""
    lambda_act: float = 1.0
    """λ_act: weight of the per-embodiment action-token loss."""
    chunk_size: int = 2048
    """Target positions per cross-entropy chunk: bounds the live fp32 logits to ``chunk_size × vocab``."""
    recompute_logits: bool = True
    """Recompute each chunk's logits in backward instead of keeping them (activation checkpointing of the head)."""
    vision_loss_off: tuple[str, ...] = ()
    """Embodiments whose visual tokens are context only, never targets (the sample builder reads it, see
    :meth:`sample_targets`); every other embodiment has L_vis."""

    def __post_init__(self) -> None:
        if self.lambda_vis < 0 or self.lambda_act < 0 or self.lambda_vis + self.lambda_act == 0:
            raise ValueError(f"LossConfig: bad weights λ_vis={self.lambda_vis}, λ_act={self.lambda_act}")
        if self.chunk_size < 1:
            raise ValueError(f"LossConfig.chunk_size must be >= 1, got {self.chunk_size}")

    def sample_targets(self) -> dict[str, Any]:
        """``SampleConfig.targets``: the embodiments whose vision loss is switched off."""
        from omnisat_train.core.sequence import Targets

        return {embodiment: Targets(vision=False) for embodiment in self.vision_loss_off}


def _shifted_targets(batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(selected [B, L-1] bool, kind [B, L-1] long: 0 vis / 1 act, embodiment [B, L-1]) for next-token targets."""
    vis, act = batch.vis_mask[:, 1:], batch.act_mask[:, 1:]
    return vis | act, act.long(), batch.embodiment_id[:, 1:]


def count_targets(batch: PackedBatch, num_embodiments: int) -> torch.Tensor:
    """``[2, E]`` int64 target counts (rows: vis, act) of one micro-batch."""
    sel, kind, emb = _shifted_targets(batch)
    if sel.any() and (emb[sel].min() < 0 or emb[sel].max() >= num_embodiments):
        raise ValueError(f"embodiment_id outside [0, {num_embodiments}) at a target position")
    group = (kind * num_embodiments + emb)[sel]
    return torch.bincount(group.cpu(), minlength=2 * num_embodiments).view(2, num_embodiments)


@dataclass
class TargetCounts:
    """N_k^e for one optimizer step: target counts per (kind, embodiment), summed over micro-batches (and ranks)."""

    counts: torch.Tensor
    """``[2, E]`` int64; row 0 vision, row 1 action."""

    @classmethod
    def from_batches(cls, batches: Iterable[PackedBatch], num_embodiments: int) -> TargetCounts:
        """Local counts of all micro-batches of the step (call :meth:`all_reduce` to make them global)."""
        total = torch.zeros(2, num_embodiments, dtype=torch.long)
        for b in batches:
            total += count_targets(b, num_embodiments)
        return cls(total)

    def all_reduce(self, group: dist.ProcessGroup | None = None) -> TargetCounts:
        """Sum over data-parallel ranks (no-op without an initialized process group)."""
        if dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1:
            device = "cuda" if dist.get_backend(group) == "nccl" else "cpu"
            t = self.counts.to(device)
            dist.all_reduce(t, op=dist.ReduceOp.SUM, group=group)
            return TargetCounts(t.cpu())
        return self

    @property
    def present(self) -> torch.Tensor:
        """``[E]`` bool: embodiments with at least one target in the step (the set E of the formula)."""
        return self.counts.sum(0) > 0

    def weights(self, config: LossConfig) -> torch.Tensor:
        """``[2, E]`` float64: the factor of each summed CE term, λ_k / (|E| · N_k^e), 0 where N_k^e = 0."""
        n_present = int(self.present.sum())
        if n_present == 0:
            raise ValueError("no loss targets in this optimizer step (all masks empty)")
        lam = torch.tensor([config.lambda_vis, config.lambda_act], dtype=torch.float64)[:, None]
        n = self.counts.double()
        return torch.where(n > 0, lam / (n_present * n.clamp(min=1)), torch.zeros_like(n))


def grad_divisor(gradient_accumulation_steps: int = 1, world_size: int = 1) -> int:
    """What the framework divides a micro-batch loss's gradient by, to be multiplied back once.

    ``accelerator.backward`` divides by ``gradient_accumulation_steps`` (DeepSpeed's ``engine.backward`` does
    the same), and DDP / ZeRO average gradients over the data-parallel world. With a plain ``loss.backward()``
    and no DDP both are 1. For accelerate: ``grad_divisor(acc.gradient_accumulation_steps, acc.num_processes)``.
    """
    if gradient_accumulation_steps < 1 or world_size < 1:
        raise ValueError(f"grad_divisor: bad GA={gradient_accumulation_steps} / world={world_size}")
    return gradient_accumulation_steps * world_size


@dataclass
class LossOutput:
    """One micro-batch's loss and its (local, detached) statistics."""

    loss: torch.Tensor
    """Scalar to back-propagate: this micro-batch's share of L times ``grad_divisor``."""
    share: torch.Tensor
    """This micro-batch's share of L (detached); summed over the step's micro-batches and ranks it is L."""
    ce_sum: torch.Tensor
    """``[2, E]`` float64 summed CE per (kind, embodiment)."""
    count: torch.Tensor
    """``[2, E]`` int64 target counts."""
    act_correct: torch.Tensor
    """``[E]`` int64 action targets whose argmax prediction is right."""


def _unwrap(model: nn.Module) -> nn.Module:
    # DDP / DeepSpeed engine (.module) and torch.compile (._orig_mod) wrappers.
    while True:
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if not isinstance(inner, nn.Module):
            return model
        model = inner


@cache
def _logits_to_keep_kwarg(model_type: type) -> str | None:
    params = inspect.signature(model_type.forward).parameters
    for name in ("logits_to_keep", "num_logits_to_keep"):  # renamed in transformers 4.50
        if name in params:
            return name
    return None


def final_hidden_states(model: nn.Module, batch: PackedBatch) -> torch.Tensor:
    """``[B, L, H]`` output of the final norm, through the (possibly wrapped) model's own forward.

    Going through ``model(...)`` keeps DDP's and DeepSpeed's hooks in play; the head is skipped (``logits_to_keep=1``
    computes one position) so no full-vocab logits are made here. The final norm's output is taken with a forward
    hook rather than ``output_hidden_states=True``: under accelerate's mixed precision every output tensor is cast
    to fp32, and all L+1 hidden states would be (about 2 GB per 8k row for 14 layers of Emu3's width).
    """
    kwargs = batch.model_inputs()
    kwargs["return_dict"] = True
    inner = _unwrap(model)
    keep = _logits_to_keep_kwarg(type(inner))
    if keep is not None:
        kwargs[keep] = 1
    norm = _final_norm(inner)
    if norm is None:  # a decoder without a final ``norm`` module: ask for the hidden states instead
        return model(**kwargs, output_hidden_states=True).hidden_states[-1]
    captured: list[torch.Tensor] = []
    handle = norm.register_forward_hook(lambda module, args, output: captured.append(output))
    try:
        model(**kwargs)
    finally:
        handle.remove()
    if len(captured) != 1:
        raise RuntimeError(f"the final norm ran {len(captured)} times in one forward (expected once)")
    return captured[0]


def _final_norm(model: nn.Module) -> nn.Module | None:
    get_decoder = getattr(model, "get_decoder", None)
    decoder = get_decoder() if callable(get_decoder) else getattr(model, "model", None)
    norm = getattr(decoder, "norm", None)
    return norm if isinstance(norm, nn.Module) else None


def _chunks_on_every_rank(n_chunks: int, device: torch.device, group: dist.ProcessGroup | None) -> int:
    """The most CE chunks any rank of ``group`` has in this micro-batch (``n_chunks`` without a process group)."""
    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1):
        return n_chunks
    t = torch.tensor([n_chunks], device=device if dist.get_backend(group) == "nccl" else "cpu")
    dist.all_reduce(t, op=dist.ReduceOp.MAX, group=group)
    return int(t)


def _chunk_ce(head: nn.Module, h: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    logits = head(h).float()
    return F.cross_entropy(logits, t, reduction="none"), logits.argmax(-1)


def vla_loss(
    model: nn.Module,
    batch: PackedBatch,
    step_counts: TargetCounts,
    config: LossConfig | None = None,
    *,
    grad_divisor: int = 1,
    group: dist.ProcessGroup | None = None,
) -> LossOutput:
    """Forward one packed micro-batch and return its exact share of the step loss (see the module docstring).

    With an initialized process group of several ranks this is a collective over ``group`` (default: the world,
    the data-parallel group of DDP / ZeRO): call it on every rank, the same number of times.
    """
    config = config or LossConfig()
    num_emb = step_counts.counts.shape[1]
    weights = step_counts.weights(config).flatten()

    hidden = final_hidden_states(model, batch)
    head = _unwrap(model).get_output_embeddings()
    sel, kind, emb = _shifted_targets(batch)
    sel = sel.to(hidden.device)
    h = hidden[:, :-1][sel]  # [N, H]: position i predicts the label at i + 1
    targets = batch.labels[:, 1:].to(hidden.device)[sel]
    # The (kind, embodiment) cell of each target.
    slot = (kind.to(hidden.device) * num_emb + emb.to(hidden.device))[sel]
    w = weights.to(hidden.device)[slot].float()
    if (targets < 0).any():
        raise ValueError("a vis/act target position has label -100; the masks and labels disagree")

    ce_sum = torch.zeros(2 * num_emb, dtype=torch.float64, device=hidden.device)
    correct = torch.zeros(2 * num_emb, dtype=torch.long, device=hidden.device)
    # Keeps the head and the hidden states in the graph even without targets (DDP expects every parameter).
    total = head(hidden.reshape(-1, hidden.shape[-1])[:1]).sum() * 0.0
    recompute = config.recompute_logits and torch.is_grad_enabled()
    size = config.chunk_size
    # Same number of head calls on every rank (module docstring); the chunks past this rank's targets are empty.
    n_chunks = _chunks_on_every_rank(-(-len(h) // size), hidden.device, group)
    for c in range(0, n_chunks * size, size):
        hc, tc = h[c : c + size], targets[c : c + size]
        if recompute:
            ce, pred = checkpoint(_chunk_ce, head, hc, tc, use_reentrant=False)
        else:
            ce, pred = _chunk_ce(head, hc, tc)
        sc = slot[c : c + size]
        total = total + (w[c : c + size] * ce).sum()
        ce_sum.index_add_(0, sc, ce.detach().double())
        correct.index_add_(0, sc, (pred == tc).long())

    count = torch.bincount(slot, minlength=2 * num_emb).view(2, num_emb).cpu()
    if (count > step_counts.counts).any():
        raise ValueError(
            "step_counts do not include this micro-batch (count them over all of the step's batches)"
        )
    return LossOutput(
        loss=total * grad_divisor,
        share=total.detach(),
        ce_sum=ce_sum.view(2, num_emb).cpu(),
        count=count,
        act_correct=correct.view(2, num_emb)[1].cpu(),
    )


class LossMetrics:
    """Accumulates :class:`LossOutput` statistics over a step (or a logging window) and reports them.

    ``compute()`` gives ``loss`` (L recomputed from the summed statistics, equal to the sum of the shares when the
    window is one step), ``loss/vis/<e>``, ``loss/act/<e>`` (token means), ``acc/act/<e>`` (argmax accuracy on
    action targets) and ``tokens/{vis,act}/<e>``.
    """

    def __init__(self, embodiments: Sequence[str], config: LossConfig | None = None) -> None:
        self.embodiments = list(embodiments)
        self.config = config or LossConfig()
        e = len(self.embodiments)
        self.ce_sum = torch.zeros(2, e, dtype=torch.float64)
        self.count = torch.zeros(2, e, dtype=torch.long)
        self.act_correct = torch.zeros(e, dtype=torch.long)

    def update(self, out: LossOutput) -> None:
        self.ce_sum += out.ce_sum
        self.count += out.count
        self.act_correct += out.act_correct

    def all_reduce(self, group: dist.ProcessGroup | None = None) -> LossMetrics:
        if dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1:
            device = "cuda" if dist.get_backend(group) == "nccl" else "cpu"
            for name in ("ce_sum", "count", "act_correct"):
                t = getattr(self, name).to(device)
                dist.all_reduce(t, op=dist.ReduceOp.SUM, group=group)
                setattr(self, name, t.cpu())
        return self

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.count.sum() > 0:
            w = TargetCounts(self.count).weights(self.config)
            out["loss"] = float((w * self.ce_sum).sum())
        for j, e in enumerate(self.embodiments):
            for k, kind in enumerate(KINDS):
                n = int(self.count[k, j])
                out[f"tokens/{kind}/{e}"] = float(n)
                if n:
                    out[f"loss/{kind}/{e}"] = float(self.ce_sum[k, j] / n)
            if self.count[1, j]:
                out[f"acc/act/{e}"] = float(self.act_correct[j] / self.count[1, j])
        return out
