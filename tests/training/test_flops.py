"""FLOP formula and MFU on hand-computed examples."""

import pytest
import torch
from transformers import Emu3ForCausalLM, Emu3TextConfig

from omnisat_train.training.flops import (
    FlopsModel,
    current_device_peak_flops,
    mfu,
    packed_attention_context,
    peak_flops_per_device,
)


def tiny_emu3() -> Emu3ForCausalLM:
    torch.manual_seed(0)
    config = Emu3TextConfig(
        vocab_size=320, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=128, attention_dropout=0.0, pad_token_id=0,
        bos_token_id=1, eos_token_id=2,
    )  # fmt: skip
    return Emu3ForCausalLM(config)


def test_flops_model_counts_the_decoder_matrices_by_hand():
    fm = FlopsModel.from_model(tiny_emu3())
    # Per layer: q 64·64 + k 64·32 + v 64·32 + o 64·64 (head_dim 16, 2 kv heads) + SwiGLU 3·64·128 + 2 norms·64.
    per_layer = 64 * 64 + 64 * 32 + 64 * 32 + 64 * 64 + 3 * 64 * 128 + 2 * 64
    assert fm.n_params == 2 * per_layer + 64  # + the final norm; embedding and LM head excluded
    assert (fm.n_layers, fm.attn_dim, fm.hidden_size, fm.vocab_size) == (2, 64, 64, 320)


def test_step_flops_and_mfu_on_a_hand_computed_example():
    fm = FlopsModel(n_params=1_000_000, n_layers=4, attn_dim=256, hidden_size=256, vocab_size=1000)
    # 2 rows of 512 tokens, each holding samples of 256 + 128 + 128 tokens; logits at 100 positions.
    context = packed_attention_context([256, 128, 128] * 2)
    assert context == pytest.approx((256**2 + 2 * 128**2) / 512)  # = 192, not the row length 512
    flops = fm.step_flops(tokens=1024, attention_context=context, head_tokens=100)
    dense = 6 * 1_000_000 * 1024  # 6.144e9
    attention = 12 * 4 * 256 * 192 * 1024  # 2.4159e9
    head = 6 * 256 * 1000 * 100  # 1.536e8
    assert flops == pytest.approx(dense + attention + head)
    assert flops == pytest.approx(8.7135e9, rel=1e-4)
    # 0.5 s on 2 A100s: 8.7135e9 / (0.5 · 2 · 312e12).
    assert mfu(flops, 0.5, 2, peak_flops_per_device("NVIDIA A100-SXM4-80GB")) == pytest.approx(
        8.7135e9 / 312e12, rel=1e-4
    )
    assert mfu(flops, 0.5, 2, None) is None
    with pytest.raises(ValueError, match="step_seconds > 0"):
        mfu(flops, 0.0, 2, 1e12)


def test_textbook_formula_for_emu3_8b():
    # 8.49 B parameters: 6.98 B in the decoder layers, 0.756 B each in the embedding and the LM head. One 8k
    # sample per row, logits everywhere: 6 · (N_all - N_embedding) + 12 · L · d · S (Kaplan's non-embedding N).
    fm = FlopsModel(n_params=6_979_588_096, n_layers=32, attn_dim=4096, hidden_size=4096, vocab_size=184_622)
    per_token = fm.step_flops(tokens=1, attention_context=8192)
    assert per_token == pytest.approx(6 * (8_492_011_520 - 756_211_712) + 12 * 32 * 4096 * 8192, rel=1e-9)
    assert per_token == pytest.approx(5.92997e10, rel=1e-5)


def test_peak_flops_table():
    assert peak_flops_per_device("NVIDIA H100 80GB HBM3") == 989e12
    assert peak_flops_per_device("NVIDIA H100 PCIe") == 756e12
    assert peak_flops_per_device("NVIDIA H100 NVL") == 835e12
    assert peak_flops_per_device("NVIDIA H200") == 989e12
    assert peak_flops_per_device("NVIDIA A100 80GB PCIe") == 312e12
    assert peak_flops_per_device("NVIDIA GeForce RTX 3090") is None
    assert peak_flops_per_device(None) is None
    assert current_device_peak_flops("cpu") is None
