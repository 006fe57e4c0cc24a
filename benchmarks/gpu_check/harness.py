"""What the parts share: the project's decoder at given widths, synthetic packed samples, the attention path, and
device clocks and memory counters.

Models are built by the project's own ``build_model`` (random Emu3 of the given sizes, gradient checkpointing
through the same switch a recipe uses), under ``torch.device(device)`` so a multi-billion-parameter decoder is
initialized on the GPU instead of on the host. Samples are synthetic but shaped like real ones: a short text
prefix, VQ-code blocks (vision targets) and action packets (action targets), two embodiments.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from benchmarks.gpu_check.plan import Widths
from omnisat_train.core.packing import SequencePacker
from omnisat_train.core.records import TokenType
from omnisat_train.core.sequence import Sample

EMBODIMENTS = ("robot", "human")
SYNTHETIC_HASH = "gpu-check-synthetic"
GB = 1e9


def cuda_available() -> bool:
    return torch.cuda.is_available()


def flash_attn_available() -> bool:
    return importlib.util.find_spec("flash_attn") is not None


def select_attn_implementation(device: str) -> tuple[str, str]:
    """The fastest packed-attention path available on ``device`` and why: flash varlen on CUDA when flash-attn is
    installed, else sdpa with the 4-D block-causal mask (:class:`~omnisat_train.core.packing.PackingCollator`)."""
    if device == "cuda" and flash_attn_available():
        return "flash_attention_2", "flash-attn installed"
    if device == "cuda":
        return "sdpa", "flash-attn not installed: sdpa with the 4-D block-causal mask"
    return "sdpa", "CPU: sdpa with the 4-D block-causal mask"


@dataclass(frozen=True)
class SpecialIds:
    """The part of a text tokenizer ``build_model`` reads (its length and special ids) for a random decoder."""

    vocab_size: int
    pad_token_id: int = 0
    bos_token_id: int = 1
    eos_token_id: int = 2

    def __len__(self) -> int:
        return self.vocab_size


def model_config(
    widths: Widths, layers: int, seq_len: int, *, dtype: str, attn: str, checkpointing: bool
) -> Any:
    from omnisat_train.training.config import ModelConfig

    return ModelConfig(
        vocab_size=widths.vocab_size, hidden_size=widths.hidden_size, intermediate_size=widths.intermediate_size,
        num_hidden_layers=layers, num_attention_heads=widths.num_attention_heads,
        num_key_value_heads=widths.num_key_value_heads, max_position_embeddings=seq_len, dtype=dtype,
        attn_implementation=attn, gradient_checkpointing=checkpointing, dropout=0.0,
    )  # fmt: skip


def build_decoder(
    widths: Widths, layers: int, seq_len: int, *, device: str, dtype: str = "bfloat16", attn: str = "sdpa",
    checkpointing: bool = False, seed: int = 0,
) -> torch.nn.Module:  # fmt: skip
    """A random ``Emu3ForCausalLM`` through the project's ``build_model``, created on ``device``."""
    from omnisat_train.training.model import build_model

    cfg = model_config(widths, layers, seq_len, dtype=dtype, attn=attn, checkpointing=checkpointing)
    torch.manual_seed(seed)
    with torch.device(device):
        model = build_model(cfg, SpecialIds(widths.vocab_size))
    return model.to(device)


def parameter_counts(model: torch.nn.Module) -> dict[str, int]:
    """All parameters and the decoder's matrix parameters N of the FLOP formula (without embedding and head)."""
    from omnisat_train.training.flops import FlopsModel

    return {
        "params_total": sum(p.numel() for p in model.parameters()),
        "params_decoder": FlopsModel.from_model(model).n_params,
    }


# ------------------------------------------------------------------------------------------------ synthetic samples
def synthetic_sample(length: int, vocab_size: int, rng: np.random.Generator, embodiment: int) -> Sample:
    """``[bos, text…, tag, (VQ block, action packet)…]`` of exactly ``length`` tokens with random ids: the VQ codes
    are vision targets, the action ids (a 40-token packet after every 1,000 codes) action targets."""
    types = np.full(length, TokenType.VISUAL, dtype=np.int8)
    prefix = min(14, length)
    types[:prefix] = TokenType.TEXT
    types[0] = TokenType.SPECIAL
    for start in range(prefix + 1000, length, 1040):
        types[start : start + 40] = TokenType.ACTION
    ids = rng.integers(3, vocab_size, size=length, dtype=np.int64)
    return Sample(
        input_ids=ids, token_type=types, embodiment_id=np.full(length, embodiment, dtype=np.int16),
        vis_target=types == TokenType.VISUAL, act_target=types == TokenType.ACTION,
        episode_id=f"synthetic-{length}", content_hash=SYNTHETIC_HASH,
    )  # fmt: skip


def rows_of_lengths(rows: tuple[tuple[int, ...], ...], vocab_size: int, seed: int = 0) -> list[list[Sample]]:
    """Packed rows with exactly these sample lengths (embodiments alternate)."""
    rng = np.random.default_rng(seed)
    out, k = [], 0
    for lengths in rows:
        row = []
        for n in lengths:
            row.append(synthetic_sample(n, vocab_size, rng, k % len(EMBODIMENTS)))
            k += 1
        out.append(row)
    return out


def packed_rows(
    n_rows: int, seq_len: int, lengths: tuple[int, int], vocab_size: int, seed: int = 0
) -> list[list[Sample]]:
    """The ``n_rows`` fullest rows the project's packer makes of random-length samples (lengths uniform in
    ``lengths``), fullest first."""
    rng = np.random.default_rng(seed)
    mean = (lengths[0] + lengths[1]) / 2
    pool = max(8, int(1.6 * n_rows * seq_len / mean) + 4)
    samples = [synthetic_sample(int(rng.integers(lengths[0], lengths[1] + 1)), vocab_size, rng, i % 2)
               for i in range(pool)]  # fmt: skip
    rows = SequencePacker(seq_len, strategy="bfd").pack(samples)
    rows.sort(key=lambda row: -sum(len(s) for s in row))
    if len(rows) < n_rows:
        raise ValueError(f"packed_rows: {len(rows)} rows from {pool} samples, {n_rows} wanted")
    return rows[:n_rows]


# ----------------------------------------------------------------------------------------------- clocks and memory
def sync(device: str | torch.device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def timed(fn: Any, device: str | torch.device) -> tuple[Any, float]:
    """``fn()`` and its wall seconds, device work included."""
    sync(device)
    t0 = time.perf_counter()
    out = fn()
    sync(device)
    return out, time.perf_counter() - t0


def reset_peak(device: str | torch.device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats()


def memory_gb(device: str | torch.device) -> dict[str, float] | None:
    """The caching allocator's counters in GB (what ``max_memory_allocated`` sees: tensors, not the CUDA context),
    and the device's free/total; None on CPU."""
    if torch.device(device).type != "cuda":
        return None
    free, total = torch.cuda.mem_get_info()
    return {
        "allocated": round(torch.cuda.memory_allocated() / GB, 3),
        "max_allocated": round(torch.cuda.max_memory_allocated() / GB, 3),
        "reserved": round(torch.cuda.memory_reserved() / GB, 3),
        "max_reserved": round(torch.cuda.max_memory_reserved() / GB, 3),
        "device_used": round((total - free) / GB, 3),
        "device_total": round(total / GB, 3),
    }


def free_device_memory() -> None:
    import gc

    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def is_oom(exc: BaseException) -> bool:
    return isinstance(exc, torch.OutOfMemoryError) or "out of memory" in str(exc).lower()
