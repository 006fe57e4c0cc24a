"""The per-type, per-embodiment loss: hand computation, GA / DP invariance, accelerate's 1/GA, chunked CE."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from omnisat_train.core.loss import LossConfig, LossMetrics, TargetCounts, grad_divisor, vla_loss
from omnisat_train.core.packing import PackingCollator, pack_lengths
from omnisat_train.core.sequence import SampleBuilder, SampleConfig
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import add_action_tokens

from .conftest import CODEBOOK, tiny_emu3

SEQ_LEN = 512


@pytest.fixture
def setup(text_tokenizer, action_tokenizer, bridge_episodes):
    """A tiny Emu3 with the action vocab and 9 real one-keyframe Bridge samples, relabelled into two embodiments.

    Samples 5-8 play a second embodiment ("e1") whose vision loss is off, so masks are uneven across embodiments,
    kinds and micro-batches.
    """
    model = tiny_emu3(len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer)
    layout = ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=text_tokenizer.bos_token_id, max_frames=1))
    samples = [s for ep in bridge_episodes for s in builder.build(ep)]
    for s in samples[5:]:
        s.embodiment_id[:] = 1
        s.vis_target[:] = False
    return model, samples


def collate(samples):
    rows = pack_lengths([len(s) for s in samples], SEQ_LEN)
    return PackingCollator(SEQ_LEN, pad_id=1)([[samples[i] for i in r] for r in rows])


def grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def test_loss_matches_a_hand_computation(setup):
    model, samples = setup
    config = LossConfig(lambda_vis=0.3, lambda_act=1.0, chunk_size=50)
    batch = collate(samples)
    counts = TargetCounts.from_batches([batch], num_embodiments=2)
    with torch.no_grad():
        out = vla_loss(model, batch, counts, config)

    # By hand: every sample alone, full logits in float64, CE at each target from the previous position.
    ce = {(k, e): [] for k in ("vis", "act") for e in (0, 1)}
    hits = {0: [], 1: []}
    with torch.no_grad():
        for s in samples:
            logits = model(input_ids=torch.from_numpy(s.input_ids)[None], use_cache=False).logits[0].double()
            e = s.embodiment
            for kind, mask in (("vis", s.vis_target), ("act", s.act_target)):
                for t in np.flatnonzero(mask):
                    target = torch.tensor([s.input_ids[t]])
                    ce[(kind, e)].append(F.cross_entropy(logits[t - 1][None], target).item())
                    if kind == "act":
                        hits[e].append(int(logits[t - 1].argmax() == s.input_ids[t]))
    assert len(ce[("vis", 1)]) == 0 and all(len(v) for k, v in ce.items() if k != ("vis", 1))
    per_e = [
        0.3 * np.mean(ce[("vis", 0)]) + np.mean(ce[("act", 0)]),
        np.mean(ce[("act", 1)]),
    ]  # vis of e1: off
    expected = np.mean(per_e)  # (1/|E|) Σ_e (λ_vis L_vis^e + λ_act L_act^e), |E| = 2

    assert out.share.item() == pytest.approx(expected, rel=1e-5)
    assert out.loss.item() == pytest.approx(expected, rel=1e-5)  # grad_divisor = 1
    assert out.count.tolist() == [[len(ce[("vis", 0)]), 0], [len(ce[("act", 0)]), len(ce[("act", 1)])]]
    metrics = LossMetrics(["e0", "e1"], config)
    metrics.update(out)
    m = metrics.compute()
    assert m["loss"] == pytest.approx(expected, rel=1e-5)
    assert m["loss/vis/e0"] == pytest.approx(np.mean(ce[("vis", 0)]), rel=1e-5)
    assert m["loss/act/e1"] == pytest.approx(np.mean(ce[("act", 1)]), rel=1e-5)
    assert "loss/vis/e1" not in m and m["tokens/vis/e1"] == 0
    assert m["acc/act/e0"] == pytest.approx(np.mean(hits[0])) and m["acc/act/e1"] == pytest.approx(
        np.mean(hits[1])
    )


def test_ce_never_sees_more_than_a_chunk_of_positions(setup):
    model, samples = setup
    batch = collate(samples)
    seen = []
    hook = model.get_output_embeddings().register_forward_hook(
        lambda m, i, o: seen.append(i[0].shape[:-1].numel())
    )
    counts = TargetCounts.from_batches([batch], 2)
    out = vla_loss(model, batch, counts, LossConfig(chunk_size=64))
    out.loss.backward()  # recomputes each chunk's logits
    hook.remove()
    n_targets = int(counts.counts.sum())
    assert (
        n_targets > 64 * 4 and max(seen) <= 64
    )  # never [B·L, vocab] logits, not even from the model's forward
    assert sum(n for n in seen if n == 64) >= 2 * 64 * (
        n_targets // 64
    )  # each chunk twice (forward + recompute)


def test_grad_accumulation_gives_the_same_gradients(setup):
    model, samples = setup
    config = LossConfig(chunk_size=100)

    # GA = 1: all nine samples in one micro-batch.
    whole = collate(samples)
    model.zero_grad()
    vla_loss(model, whole, TargetCounts.from_batches([whole], 2), config).loss.backward()
    ref = grads(model)

    # GA = 4 on the same data: uneven micro-batches, counts gathered over the whole step first.
    micro = [collate(samples[i:j]) for i, j in ((0, 1), (1, 4), (4, 6), (6, 9))]
    counts = TargetCounts.from_batches(micro, 2)
    assert counts.counts.tolist() == TargetCounts.from_batches([whole], 2).counts.tolist()
    model.zero_grad()
    shares = []
    for b in micro:
        out = vla_loss(model, b, counts, config)
        out.loss.backward()
        shares.append(out.share.item())
    for name, g in grads(model).items():
        torch.testing.assert_close(g, ref[name], rtol=1e-4, atol=1e-7, msg=name)
    # The shares add up to the GA=1 loss.
    assert sum(shares) == pytest.approx(vla_loss(model, whole, counts, config).share.item(), rel=1e-5)

    # The bug this guards against: averaging per-micro-batch losses gives different gradients.
    model.zero_grad()
    for b in micro:
        (vla_loss(model, b, TargetCounts.from_batches([b], 2), config).loss / len(micro)).backward()
    naive = grads(model)
    rel = max(((naive[n] - ref[n]).norm() / ref[n].norm()).item() for n in ref if ref[n].norm() > 0)
    assert rel > 1e-2


def test_data_parallel_and_framework_scaling(setup):
    """Two simulated ranks x GA 2: each rank's backward is divided by GA (accelerate) and the ranks' gradients are
    averaged (DDP); with grad_divisor = GA x world the result is the single-process GA=1 gradient."""
    model, samples = setup
    whole = collate(samples)
    model.zero_grad()
    vla_loss(model, whole, TargetCounts.from_batches([whole], 2)).loss.backward()
    ref = grads(model)

    ranks = [[collate(samples[0:2]), collate(samples[2:5])], [collate(samples[5:6]), collate(samples[6:9])]]
    ga, world = 2, 2
    # What all_reduce would give: the sum of every rank's local counts.
    counts = TargetCounts(sum(TargetCounts.from_batches(r, 2).counts for r in ranks))
    per_rank = []
    for micro in ranks:
        model.zero_grad()
        for b in micro:
            (vla_loss(model, b, counts, grad_divisor=grad_divisor(ga, world)).loss / ga).backward()
        per_rank.append(grads(model))
    for name in ref:
        torch.testing.assert_close(
            (per_rank[0][name] + per_rank[1][name]) / world, ref[name], rtol=1e-4, atol=1e-7
        )


def test_accelerate_gradient_accumulation(setup):
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState

    model, samples = setup
    whole = collate(samples)
    model.zero_grad()
    vla_loss(model, whole, TargetCounts.from_batches([whole], 2)).loss.backward()
    ref = grads(model)

    try:
        acc = Accelerator(cpu=True, gradient_accumulation_steps=4)
        assert acc.num_processes == 1
        wrapped = acc.prepare(model)
        micro = [collate(samples[i:j]) for i, j in ((0, 2), (2, 3), (3, 7), (7, 9))]
        counts = TargetCounts.from_batches(micro, 2).all_reduce()
        wrapped.zero_grad()
        for b in micro:
            with acc.accumulate(wrapped):
                out = vla_loss(
                    wrapped,
                    b,
                    counts,
                    grad_divisor=grad_divisor(acc.gradient_accumulation_steps, acc.num_processes),
                )
                acc.backward(out.loss)
        assert acc.sync_gradients
        for name, g in grads(model).items():
            torch.testing.assert_close(g, ref[name], rtol=1e-4, atol=1e-7, msg=name)
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)


def test_weights_and_bad_input(setup):
    model, samples = setup
    batch = collate(samples)
    counts = TargetCounts.from_batches([batch], 2)
    w = counts.weights(LossConfig(lambda_vis=0.3, lambda_act=1.0))
    n = counts.counts.double()
    assert w[0, 1] == 0 and w[0, 0] == pytest.approx(0.3 / (2 * n[0, 0].item()))
    assert w[1, 1] == pytest.approx(1.0 / (2 * n[1, 1].item()))
    with pytest.raises(ValueError, match="no loss targets"):
        TargetCounts(torch.zeros(2, 2, dtype=torch.long)).weights(LossConfig())
    with pytest.raises(ValueError, match="embodiment_id"):
        TargetCounts.from_batches([batch], 1)
    with pytest.raises(ValueError, match="weights"):
        LossConfig(lambda_vis=0.0, lambda_act=0.0)
    with pytest.raises(ValueError, match="do not include this micro-batch"):
        vla_loss(model, batch, TargetCounts.from_batches([collate(samples[:2])], 2))
    # λ_vis = 0: only the action terms remain, still averaged over the two embodiments.
    with torch.no_grad():
        out = vla_loss(model, batch, counts, LossConfig(lambda_vis=0.0))
    metrics = LossMetrics(["e0", "e1"])
    metrics.update(out)
    m = metrics.compute()
    assert out.share.item() == pytest.approx((m["loss/act/e0"] + m["loss/act/e1"]) / 2, rel=1e-5)


def test_flash_layout_batch_gives_the_same_loss(setup):
    """The padding-free flash layout (one row, cu_seq_lens) through the same loss: same value and gradients.

    Run on sdpa, where transformers derives the same block-diagonal mask from the restarting position ids
    (use_cache=False), so this checks our flattened labels, masks and shift, not a flash kernel."""
    model, samples = setup
    padded = collate(samples)
    rows = pack_lengths([len(s) for s in samples], SEQ_LEN)
    flat = PackingCollator(SEQ_LEN, pad_id=1, attn_implementation="flash_attention_2")(
        [[samples[i] for i in r] for r in rows]
    )
    assert flat.input_ids.shape[0] == 1 and flat.attention_mask is None
    counts = TargetCounts.from_batches([flat], 2)
    assert counts.counts.tolist() == TargetCounts.from_batches([padded], 2).counts.tolist()
    model.zero_grad()
    a = vla_loss(model, padded, counts)
    a.loss.backward()
    ref = grads(model)
    model.zero_grad()
    b = vla_loss(model, flat, counts)
    b.loss.backward()
    assert b.share.item() == pytest.approx(a.share.item(), rel=1e-5)
    for name, g in grads(model).items():
        torch.testing.assert_close(g, ref[name], rtol=1e-4, atol=1e-7, msg=name)
