"""Packing: exact block-diagonal attention on tiny Emu3 and Qwen2, collation details, and the bin packers."""

import numpy as np
import pytest
import torch
from transformers import DataCollatorWithFlattening

from omnisat_train.core.packing import (
    IGNORE_INDEX,
    PackingCollator,
    SequencePacker,
    pack_lengths,
)
from omnisat_train.core.sequence import SampleBuilder, SampleConfig
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import add_action_tokens

from .conftest import CODEBOOK, tiny_emu3, tiny_qwen2

SEQ_LEN = 1024


@pytest.fixture
def built(text_tokenizer, action_tokenizer, bridge_episodes):
    """Real Bridge samples, one keyframe each (≈185 tokens), and the action vocab of a fresh tiny Emu3."""
    model = tiny_emu3(len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer)
    layout = ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=text_tokenizer.bos_token_id, max_frames=1))
    samples = [s for ep in bridge_episodes for s in builder.build(ep)]
    return model, vocab, samples


@pytest.mark.parametrize("arch", ["emu3", "qwen2"])
@pytest.mark.parametrize("attn", ["sdpa", "eager"])
def test_packed_logits_equal_unpacked(built, arch, attn, action_tokenizer):
    _, vocab, samples = built
    make = tiny_emu3 if arch == "emu3" else tiny_qwen2
    model = make(vocab.first_id, attn=attn)
    add_action_tokens(model, action_tokenizer)
    rows = [[samples[i] for i in row] for row in pack_lengths([len(s) for s in samples], SEQ_LEN)]
    assert len(rows) < len(samples)  # several samples share a row
    batch = PackingCollator(SEQ_LEN, pad_id=1, attn_implementation=attn)(rows)
    with torch.no_grad():
        packed = model(**batch.model_inputs()).logits
        worst = 0.0
        for r, row in enumerate(rows):
            at = 0
            for s in row:
                alone = model(input_ids=torch.from_numpy(s.input_ids)[None], use_cache=False).logits[0]
                worst = max(worst, (packed[r, at : at + len(s)] - alone).abs().max().item())
                at += len(s)
    assert worst < 1e-5, worst
    # The mistake the mask prevents: without it, samples after the first of a row see their neighbours.
    with torch.no_grad():
        leaky = model(input_ids=batch.input_ids, position_ids=batch.position_ids, use_cache=True).logits
    second = slice(len(rows[0][0]), len(rows[0][0]) + len(rows[0][1]))
    assert (leaky[0, second] - packed[0, second]).abs().max() > 1e-3


def test_collated_fields(built):
    _, _, samples = built
    rows = [samples[:3], samples[3:5]]
    batch = PackingCollator(SEQ_LEN, pad_id=1)(rows)
    assert batch.input_ids.shape == batch.labels.shape == (2, SEQ_LEN)
    assert batch.seq_lens == [[len(s) for s in samples[:3]], [len(s) for s in samples[3:5]]]
    assert batch.efficiency == pytest.approx(sum(len(s) for s in samples[:5]) / (2 * SEQ_LEN))
    for r, row in enumerate(rows):
        at = 0
        for s in row:
            sl = slice(at, at + len(s))
            assert batch.position_ids[r, sl].tolist() == list(range(len(s)))
            assert batch.input_ids[r, sl].tolist() == s.input_ids.tolist()
            assert batch.labels[r, at] == IGNORE_INDEX  # first token of a sample: never a label
            tgt = s.vis_target | s.act_target
            assert (batch.labels[r, sl] != IGNORE_INDEX).tolist() == tgt.tolist()
            assert batch.vis_mask[r, sl].tolist() == s.vis_target.tolist()
            assert (batch.embodiment_id[r, sl] == 0).all()
            at += len(s)
        assert (batch.labels[r, at:] == IGNORE_INDEX).all() and (batch.embodiment_id[r, at:] == -1).all()
        assert (batch.input_ids[r, at:] == 1).all()
    # Mask: row 0, a token of sample 1 sees its own sample's earlier tokens only.
    m = batch.attention_mask[0, 0]
    q = len(samples[0]) + 5
    assert (m[q, len(samples[0]) : q + 1] == 0).all() and (m[q, : len(samples[0])] < -1e30).all()
    assert (m[q, q + 1 :] < -1e30).all()
    assert batch.attention_mask.dtype == torch.float32 and "use_cache" in batch.model_inputs()


def test_flash_kwargs_match_transformers_flattening_collator(built):
    _, _, samples = built
    rows = [samples[:3], samples[3:5]]
    ours = PackingCollator(SEQ_LEN, pad_id=1, attn_implementation="flash_attention_2")(rows)
    flat = [s for row in rows for s in row]
    ref = DataCollatorWithFlattening(return_flash_attn_kwargs=True, return_position_ids=True)(
        [{"input_ids": s.input_ids.tolist()} for s in flat], return_tensors="pt"
    )
    assert ours.attention_mask is None and ours.input_ids.shape == (1, sum(len(s) for s in flat))
    for key in ("input_ids", "position_ids"):
        assert torch.equal(ours.model_inputs()[key], ref[key])
    for key in ("cu_seq_lens_q", "cu_seq_lens_k", "max_length_q", "max_length_k"):
        ref_v, our_v = ref[key], ours.flash_kwargs[key]
        assert torch.equal(our_v, ref_v) if isinstance(ref_v, torch.Tensor) else our_v == ref_v
    assert ours.flash_kwargs["cu_seq_lens_q"].dtype == torch.int32
    # HF's labels are every token but the first of each sample; ours are the same positions restricted to targets.
    ours_lab, ref_lab = ours.labels[0], ref["labels"][0]
    assert ((ours_lab != IGNORE_INDEX) <= (ref_lab != IGNORE_INDEX)).all()
    assert torch.equal(ours_lab[ours_lab != IGNORE_INDEX], ref_lab[ours_lab != IGNORE_INDEX])


def test_collator_rejects_bad_input(built):
    _, _, samples = built
    with pytest.raises(ValueError, match="more than seq_len"):
        PackingCollator(64, pad_id=1)([samples[:1]])
    with pytest.raises(ValueError, match="flex_attention"):
        PackingCollator(SEQ_LEN, pad_id=1, attn_implementation="flex_attention")
    with pytest.raises(ValueError, match="empty"):
        PackingCollator(SEQ_LEN, pad_id=1)([[]])
    samples[0].vis_target[0] = True  # a builder never does this; the collator still masks it
    batch = PackingCollator(SEQ_LEN, pad_id=1)([samples[:2]])
    assert batch.labels[0, 0] == IGNORE_INDEX and samples[0].vis_target[0]  # and the sample is not modified


@pytest.mark.parametrize("strategy", ["bfd", "subset_sum", "auto"])
def test_pack_lengths_is_a_partition_within_capacity(strategy):
    lengths = np.random.default_rng(1).integers(1, 900, size=300).tolist()
    rows = pack_lengths(lengths, 1000, strategy)
    assert sorted(i for r in rows for i in r) == list(range(300))
    assert all(sum(lengths[i] for i in r) <= 1000 for r in rows)
    assert len(rows) >= -(-sum(lengths) // 1000)
    with pytest.raises(ValueError, match="longer than the row"):
        pack_lengths([1001], 1000, strategy)


def realistic_lengths(n: int, rng: np.random.Generator) -> list[int]:
    """One-keyframe samples shaped like real ones: prefix 20-60 tokens, a frame of 1k-4k visual tokens (h*(w+1)
    plus its 8-9 structure tokens), one action packet of 10-60 tokens."""
    return (rng.integers(20, 61, n) + rng.integers(1000, 4001, n) + 9 + rng.integers(10, 61, n)).tolist()


def efficiency(rows: list[list[int]], seq_len: int) -> float:
    return sum(map(sum, rows)) / (len(rows) * seq_len)


def test_packing_efficiency_at_8192_on_realistic_lengths():
    """Rounds of 1024 samples, as the mixing loader packs its rounds: ``auto`` reaches 98%, BFD alone does not."""
    lengths = realistic_lengths(4096, np.random.default_rng(0))
    packer = SequencePacker(8192, length=int)
    rows = [row for i in range(0, 4096, 1024) for row in packer.pack(lengths[i : i + 1024])]
    assert sorted(n for r in rows for n in r) == sorted(lengths)
    assert all(sum(r) <= 8192 for r in rows)
    assert efficiency(rows, 8192) >= 0.98, efficiency(rows, 8192)
    # Plain best-fit-decreasing on the same rounds stays below: the subset-sum rows are what reach 98%.
    bfd = SequencePacker(8192, strategy="bfd", length=int)
    bfd_rows = [row for i in range(0, 4096, 1024) for row in bfd.pack(lengths[i : i + 1024])]
    assert efficiency(bfd_rows, 8192) < efficiency(rows, 8192)


def test_packer_shuffles_rows_with_the_given_generator():
    lengths = np.random.default_rng(2).integers(1, 900, size=200).tolist()
    packer = SequencePacker(1000, length=int)
    plain = packer.pack(lengths)
    assert plain == [[lengths[i] for i in row] for row in pack_lengths(lengths, 1000)]
    shuffled = packer.pack(lengths, np.random.default_rng(3))
    assert shuffled != plain and sorted(shuffled) == sorted(plain)
    assert shuffled == packer.pack(lengths, np.random.default_rng(3))  # a regenerated round matches
    with pytest.raises(ValueError, match="unknown packing strategy 'ffd'"):
        SequencePacker(1000, strategy="ffd")
