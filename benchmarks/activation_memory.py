"""Activation memory of Emu3 8.5B training, measured: the bytes autograd keeps for backward, per token.

What launch/README.md's memory arithmetic rests on. Every tensor saved for backward is recorded through
``torch.autograd.graph.saved_tensors_hooks`` (unique storages, parameters excluded), so the numbers are what the
HF code really keeps, not a formula:

* one ``Emu3DecoderLayer`` at the 8.5B widths (d=4096, SwiGLU 14336, 32 query / 8 KV heads), bf16, at two sequence
  lengths: the linear part is bytes per token per layer, the quadratic part is attention probabilities (eager only;
  sdpa/flash keep none). With gradient checkpointing only the layer input stays.
* the LM head + HF's causal-LM loss at the full Emu3 vocabulary (184,622): the fp32 logits it keeps per token.

Then extrapolated to 32 layers × 8192 tokens (one packed row). Runs on CPU in about a minute; the per-token
numbers do not depend on the device (flash attention on GPU keeps q, k, v, out and the log-sum-exp, as sdpa here).

    python -m benchmarks.activation_memory [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.activation_memory` from the repository root")

import argparse
import time
from pathlib import Path

import torch
from transformers import Emu3ForCausalLM, Emu3TextConfig
from transformers.loss.loss_utils import ForCausalLMLoss

from benchmarks.common import RESULTS, RunInfo, write_results

HIDDEN, FFN, HEADS, KV_HEADS, LAYERS, VOCAB, ROW = 4096, 14336, 32, 8, 32, 184_622, 8192


def saved_bytes(fn, exclude: set[int]) -> int:
    """Bytes of the distinct storages autograd saves while running ``fn`` (storages in ``exclude`` skipped)."""
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in exclude:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    del out
    return sum(seen.values())


def decoder_layer_bytes(attn: str, seq: int, checkpointing: bool) -> int:
    torch.manual_seed(0)
    config = Emu3TextConfig(
        vocab_size=256, hidden_size=HIDDEN, intermediate_size=FFN, num_hidden_layers=1, num_attention_heads=HEADS,
        num_key_value_heads=KV_HEADS, max_position_embeddings=ROW, attention_dropout=0.0, pad_token_id=0,
        bos_token_id=1, eos_token_id=2, attn_implementation=attn,
    )  # fmt: skip
    model = Emu3ForCausalLM(config).to(torch.bfloat16).train()
    if checkpointing:
        # transformers 5 renamed it; older versions only have gradient_checkpointing_enable.
        getattr(model, "activation_checkpointing_enable", model.gradient_checkpointing_enable)()
    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    x = torch.randn(1, seq, HIDDEN, dtype=torch.bfloat16, requires_grad=True)
    # The decoder stack without the LM head: one layer + the final norm (the norm is measured separately below).
    return saved_bytes(lambda: model.model(inputs_embeds=x, use_cache=False).last_hidden_state, params)


def final_norm_bytes(seq: int) -> int:
    from transformers.models.emu3.modeling_emu3 import Emu3RMSNorm

    norm = Emu3RMSNorm(HIDDEN).to(torch.bfloat16)
    x = torch.randn(1, seq, HIDDEN, dtype=torch.bfloat16, requires_grad=True)
    return saved_bytes(lambda: norm(x), {p.untyped_storage().data_ptr() for p in norm.parameters()})


def head_loss_bytes(seq: int) -> int:
    """LM head + HF's ForCausalLMLoss (which upcasts the logits to fp32) at the full vocabulary."""
    weight = (torch.randn(VOCAB, HIDDEN, dtype=torch.bfloat16) * 0.02).requires_grad_()
    hidden = torch.randn(1, seq, HIDDEN, dtype=torch.bfloat16, requires_grad=True)
    labels = torch.randint(0, VOCAB, (1, seq))
    fn = lambda: ForCausalLMLoss(torch.nn.functional.linear(hidden, weight), labels, VOCAB)  # noqa: E731
    return saved_bytes(fn, {weight.untyped_storage().data_ptr()})


def per_token(measure, s1: int, s2: int) -> tuple[float, float]:
    """Fit bytes(S) = a·S + b·S² from two lengths: (a, b)."""
    m1, m2 = measure(s1), measure(s2)
    b = (m2 - m1 * s2 / s1) / (s2 * s2 - s1 * s2)
    return (m1 - b * s1 * s1) / s1, b


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    info = RunInfo.start()
    t0 = time.time()
    norm, _ = per_token(final_norm_bytes, 256, 512)
    rows = []
    for attn, ckpt in [("sdpa", False), ("eager", False), ("sdpa", True)]:
        a, b = per_token(lambda s, attn=attn, ckpt=ckpt: decoder_layer_bytes(attn, s, ckpt), 256, 512)
        layer = a - norm  # the 1-layer stack includes the final norm once
        total = LAYERS * (layer * ROW + b * ROW * ROW) + norm * ROW
        rows.append({"attn_implementation": attn, "gradient_checkpointing": ckpt, "bytes_per_token_per_layer": layer,
                     "bytes_per_token_per_layer_over_d": layer / HIDDEN, "attention_bytes_per_S2_per_layer": b,
                     "row_8192_all_layers_gb": total / 1e9})  # fmt: skip
    head, _ = per_token(head_loss_bytes, 64, 128)
    result = {
        "model": {
            "hidden": HIDDEN,
            "ffn": FFN,
            "heads": HEADS,
            "kv_heads": KV_HEADS,
            "layers": LAYERS,
            "vocab": VOCAB,
            "dtype": "bfloat16",
        },
        "row_tokens": ROW,
        "decoder": rows,
        "final_norm_bytes_per_token": norm,
        "head_loss_bytes_per_token": head,
        "head_loss_bytes_per_token_over_vocab": head / VOCAB,
        "head_loss_row_8192_gb": head * ROW / 1e9,
        "torch": torch.__version__,
        "seconds": round(time.time() - t0, 1),
        **info.metadata(),
    }
    lines = [
        "Activation memory kept for backward, measured with saved-tensor hooks (`python -m benchmarks.activation_memory`),",
        f"Emu3 8.5B widths, bf16, extrapolated to {LAYERS} layers × {ROW} tokens (one packed row, micro-batch 1).",
        "",
        "| attention | gradient checkpointing | bytes / token / layer | ÷ d | attention bytes / S² / layer | one 8k row, 32 layers |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['attn_implementation']} | {'yes' if r['gradient_checkpointing'] else 'no'} | "
            f"{r['bytes_per_token_per_layer']:,.0f} | {r['bytes_per_token_per_layer_over_d']:.1f} | "
            f"{r['attention_bytes_per_S2_per_layer']:.0f} | {r['row_8192_all_layers_gb']:.1f} GB |"
        )
    lines += [
        "",
        f"LM head + HF causal-LM loss at V = {VOCAB:,}: {head:,.0f} bytes kept per token "
        f"({head / VOCAB:.1f} × V), {head * ROW / 1e9:.1f} GB for an 8k row, before the backward's gradient of the "
        "logits (another fp32 + bf16 copy). Checkpointing recomputes a layer in backward (one layer's activations, "
        "not counted above).",
    ]
    write_results(args.out, "activation_memory", result, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
