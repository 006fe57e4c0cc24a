"""Real Bridge frames -> VQ grids -> samples -> packed batch -> loss (3 steps) -> generate -> decoded actions."""

import numpy as np
import torch

from omnisat_train.core.generation import predict_actions
from omnisat_train.core.loss import LossConfig, LossMetrics, TargetCounts, vla_loss
from omnisat_train.core.packing import PackingCollator, SequencePacker
from omnisat_train.core.records import TokenType
from omnisat_train.core.sequence import SampleBuilder, SampleConfig
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import add_action_tokens

from .conftest import CODEBOOK, HORIZON, KEYFRAMES, tiny_emu3

CONTEXT = 1024  # tokens per sample (window) at most
ROW = 1600  # packed row length: the three ~525-token Bridge samples share one row


def test_bridge_round_trip(text_tokenizer, action_tokenizer, bridge, bridge_episodes):
    model = tiny_emu3(len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer)
    layout = ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)
    builder = SampleBuilder(
        vocab, layout, SampleConfig(max_length=CONTEXT, bos_id=text_tokenizer.bos_token_id)
    )

    samples = [s for ep in bridge_episodes for s in builder.build(ep)]
    assert len(samples) == 3  # one window per episode: 3 keyframes x 2 views fit in 1024 tokens
    for ep, s in zip(bridge_episodes, samples):
        n_views = len(bridge["views"])
        view = 8 * (8 + 1) + len("8*8") + 4  # a 64x64 frame -> 8x8 grid, Emu3 layout
        packets = sum(len(f.action_ids) + 2 for f in ep.frames)
        assert len(s) == 1 + len(ep.instruction_ids) + 1 + len(KEYFRAMES) * n_views * view + packets
        assert (s.token_type == TokenType.VISUAL).sum() == len(KEYFRAMES) * n_views * 64

    rows = SequencePacker(ROW).pack(samples)
    assert len(rows) == 1 and len(rows[0]) == 3
    batch = PackingCollator(ROW, pad_id=text_tokenizer.pad_token_id)(rows)
    assert batch.input_ids.shape == (1, ROW) and batch.seq_lens == [[len(s) for s in rows[0]]]
    assert batch.efficiency > 0.97

    # A few optimizer steps on the packed batch: the loss is finite, every term present, and it goes down.
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    config = LossConfig()
    counts = TargetCounts.from_batches([batch], len(vocab.embodiments))
    losses = []
    model.train()
    for _ in range(3):
        opt.zero_grad()
        out = vla_loss(model, batch, counts, config)
        out.loss.backward()
        opt.step()
        losses.append(out.share.item())
    model.eval()
    metrics = LossMetrics(vocab.embodiments, config)
    metrics.update(out)
    m = metrics.compute()
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    assert m["tokens/vis/bridge"] == 3 * len(KEYFRAMES) * 2 * 64 and 0 <= m["acc/act/bridge"] <= 1
    assert {"loss/vis/bridge", "loss/act/bridge"} <= set(m)

    # Inference: instruction + first keyframe's views -> an action packet -> a [HORIZON, 7] chunk in metres/radians.
    ep = bridge_episodes[0]
    prompt = builder.prompt(ep.instruction_ids, "bridge", ep.frames[0].views)
    pred = predict_actions(model, prompt, vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=32)
    assert pred.actions.shape == (1, HORIZON, 7) and np.isfinite(pred.actions).all()
    assert pred.valid.dtype == bool and (pred.valid[0] or pred.repairs[0])
    assert all(0 <= i < vocab.size for i in pred.action_ids[0])
