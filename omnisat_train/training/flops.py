"""Model FLOPs of a training step and MFU (model FLOPs utilization).

The formula (Kaplan et al. 2020; the attention term as in PaLM, Chowdhery et al. 2022, appendix B), per trained
token, forward + backward (backward = 2 × forward):

    flops/token = 6 · N                   every weight matrix: 2 FLOPs per multiply-add, ×3 for fwd+bwd
                + 12 · L · d_attn · S_ctx  attention scores QKᵀ and the weighted sum AV: 2 · 2 · S_ctx · d_attn
                                           per layer forward, ×3
                + 6 · d · V · (head tokens / tokens)   the LM head, only where logits are computed

- ``N`` counts the decoder's matrix parameters: everything except the input embedding (a lookup, no FLOPs) and
  the LM head (counted separately, because the loss computes logits at supervised positions only). With the
  head applied at every token this reduces to the textbook ``6 · N_all + 12 · L · d · S``.
- ``d_attn = num_attention_heads · head_dim`` (GQA shrinks K/V projections, which ``N`` already reflects, not
  the score computation).
- ``S_ctx`` is the attention context per token. With packing, samples in a row do not attend to each other, so
  the honest value is ``Σ sᵢ² / Σ sᵢ`` over the samples (:func:`packed_attention_context`), not the row length;
  for an unpacked row it is the row length. Like PaLM, the causal mask's halving is not discounted.
- Gradient-checkpointing recomputation is *not* counted: MFU measures useful model FLOPs, not hardware FLOPs.

``MFU = step FLOPs / (step seconds × n_devices × peak FLOP/s per device)``. On a device without a table entry
(CPU, unknown GPU) :func:`peak_flops_per_device` is None and only achieved FLOP/s are reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

#: Dense (no sparsity) bf16 tensor-core peak FLOP/s per device, from NVIDIA's datasheets. Matched against
#: ``torch.cuda.get_device_name()`` by substring, first match wins (so the specific names come first).
PEAK_BF16_FLOPS: tuple[tuple[str, float], ...] = (
    ("GH200", 989e12),
    ("H200 NVL", 835e12),
    ("H200", 989e12),  # H200 SXM (141 GB): the H100 SXM's tensor cores with more, faster memory
    ("H100 NVL", 835e12),
    ("H100 PCIe", 756e12),
    ("H100", 989e12),  # H100 SXM5, reported as "NVIDIA H100 80GB HBM3"
    ("H800 PCIe", 756e12),
    ("H800", 989e12),
    ("A100", 312e12),  # SXM4 and PCIe, 40 and 80 GB
    ("A800", 312e12),
)


def peak_flops_per_device(device_name: str | None) -> float | None:
    """Peak dense bf16 FLOP/s for a CUDA device name, or None (CPU, unknown device)."""
    if not device_name:
        return None
    for key, flops in PEAK_BF16_FLOPS:
        if key.lower() in device_name.lower():
            return flops
    return None


def current_device_peak_flops(device: Any = None) -> float | None:
    """Peak bf16 FLOP/s of the current (or given) torch device; None on CPU."""
    import torch

    device = torch.device(device) if device is not None else None
    if (device is not None and device.type != "cuda") or not torch.cuda.is_available():
        return None
    return peak_flops_per_device(torch.cuda.get_device_name(device))


@dataclass(frozen=True)
class FlopsModel:
    """The shapes the FLOP formula needs."""

    n_params: int
    """Matrix parameters of the decoder layers (all parameters minus input embedding and LM head)."""
    n_layers: int
    """Decoder layers L."""
    attn_dim: int
    """``num_attention_heads × head_dim`` (the query width)."""
    hidden_size: int
    """Width d entering the LM head."""
    vocab_size: int
    """Rows of the LM head V (including added action tokens)."""

    @classmethod
    def from_model(cls, model: Any) -> FlopsModel:
        """From an HF causal LM (unwrapped): counts parameters, reads sizes from ``model.config``."""
        config = model.config
        embed = model.get_input_embeddings().weight
        head = model.get_output_embeddings().weight
        skip = {id(embed), id(head)}
        n_params = sum(_numel(p) for p in model.parameters() if id(p) not in skip)
        head_dim = getattr(config, "head_dim", None) or config.hidden_size // config.num_attention_heads
        return cls(
            n_params=n_params,
            n_layers=config.num_hidden_layers,
            attn_dim=config.num_attention_heads * head_dim,
            hidden_size=config.hidden_size,
            vocab_size=_shape(head)[0],
        )

    def step_flops(self, tokens: int, attention_context: float, head_tokens: int | None = None) -> float:
        """Model FLOPs (fwd + bwd) of a step that trains ``tokens`` tokens (all ranks' or one rank's: be
        consistent with the device count in :func:`mfu`) with logits at ``head_tokens`` positions (default:
        all)."""
        head_tokens = tokens if head_tokens is None else head_tokens
        dense = 6.0 * self.n_params * tokens
        attention = 12.0 * self.n_layers * self.attn_dim * attention_context * tokens
        head = 6.0 * self.hidden_size * self.vocab_size * head_tokens
        return dense + attention + head


def packed_attention_context(sample_lengths: Sequence[int]) -> float:
    """Mean attention context per token of packed samples: ``Σ sᵢ² / Σ sᵢ`` (equals S for one sample)."""
    total = sum(sample_lengths)
    if total <= 0:
        raise ValueError("packed_attention_context: no tokens")
    return sum(s * s for s in sample_lengths) / total


def mfu(step_flops: float, step_seconds: float, n_devices: int, peak_flops: float | None) -> float | None:
    """Model FLOPs utilization in [0, 1] (None when the device's peak is unknown)."""
    if step_seconds <= 0 or n_devices < 1:
        raise ValueError(f"mfu: need step_seconds > 0 and n_devices >= 1, got {step_seconds}, {n_devices}")
    if peak_flops is None:
        return None
    return step_flops / (step_seconds * n_devices * peak_flops)


def _numel(p: Any) -> int:
    # Under ZeRO-3 a parameter's local numel is 0; DeepSpeed keeps the full count in ds_numel.
    return int(getattr(p, "ds_numel", 0) or p.numel())


def _shape(p: Any) -> tuple[int, ...]:
    return tuple(getattr(p, "ds_shape", None) or p.shape)
