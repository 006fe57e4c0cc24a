import itertools

import numpy as np
import pytest
import torch

from omnisat_train.tokenizer.bpe import CodeBPE
from omnisat_train.tokenizer.bspline import BSpline
from omnisat_train.tokenizer.rvq import ResidualVQ


@pytest.fixture(scope="module")
def ctrl_items(panda_episodes) -> torch.Tensor:
    """Real B-spline control points: every DoF of every 30-step Panda window (stride 3), normalized roughly."""
    x = np.concatenate(panda_episodes)
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    ep = torch.from_numpy(x.astype(np.float32))
    windows = ep.unfold(0, 30, 3).permute(0, 2, 1)  # [B, 30, 7]
    return BSpline(8, 3).fit(windows).reshape(-1, 8)


def _rvq(levels=8, **kw):
    torch.manual_seed(0)
    return ResidualVQ(dim=8, codebook_size=64, num_levels=levels, **kw)


def test_error_falls_as_levels_are_added(ctrl_items):
    vq = _rvq()
    vq.kmeans_init(ctrl_items, iters=10)
    codes = vq.encode(ctrl_items)
    errs = [(vq.decode(codes[:, :k]) - ctrl_items).pow(2).mean().item() for k in range(0, 9)]
    assert all(b < a for a, b in itertools.pairwise(errs)), errs
    assert errs[8] < 0.05 * errs[1]
    # Missing levels (-1) contribute nothing: same as decoding the prefix.
    padded = torch.cat([codes[:, :3], torch.full_like(codes[:, 3:], -1)], 1)
    torch.testing.assert_close(vq.decode(padded), vq.decode(codes[:, :3]))


def test_layer_dropout_only_in_training(ctrl_items):
    vq = _rvq(layer_dropout=0.1)
    vq.kmeans_init(ctrl_items, iters=5)
    vq.eval()
    out = vq(ctrl_items)
    torch.testing.assert_close(out["dropped"], out["quantized"])
    vq.train()
    out = vq(ctrl_items)
    differs = (out["dropped"] - out["quantized"]).abs().sum(1) > 0
    # Each of 8 levels is skipped with p=0.1 independently: P(no level skipped) = 0.9^8 = 0.43.
    assert 0.45 < differs.float().mean().item() < 0.68


def test_ema_updates_codebooks_only_in_training(ctrl_items):
    vq = _rvq()
    vq.kmeans_init(ctrl_items[:2000], iters=5)
    before = vq.codebooks.clone()
    vq.eval()
    vq(ctrl_items)
    torch.testing.assert_close(vq.codebooks, before)
    vq.train()
    vq(ctrl_items)
    assert not torch.equal(vq.codebooks, before)
    usage = vq.usage(vq.encode(ctrl_items))
    assert len(usage) == 8 and all(0 < u["used"] <= 1 and 1 <= u["perplexity"] <= 64 for u in usage)
    assert usage[0]["used"] > 0.9  # k-means init + dead-code restarts: no collapse at level 1


def test_nan_batch_never_touches_codebooks(ctrl_items):
    vq = _rvq()
    vq.kmeans_init(ctrl_items, iters=3)
    vq.train()
    before = vq.codebooks.clone()
    bad = ctrl_items.clone()
    bad[5, 2] = float("nan")
    for fn in (vq, vq.encode, vq.kmeans_init):
        with pytest.raises(ValueError, match="non-finite"):
            fn(bad)
    torch.testing.assert_close(vq.codebooks, before)
    assert torch.isfinite(vq.ema_sum).all()


# --- BPE ----------------------------------------------------------------------------------------------------
def test_bpe_round_trip_is_exact_and_compresses():
    rng = np.random.default_rng(0)
    # Skewed symbol streams, like residual codes: a few symbols dominate.
    train = rng.zipf(1.6, size=(3000, 40)) % 300
    bpe = CodeBPE.train([train], alphabet_size=300, vocab_size=1024)
    assert bpe.vocab_size == 1024
    test = rng.zipf(1.6, size=(500, 40)) % 300
    test[0] = 299  # a symbol possibly never seen in training still round-trips (all base symbols in vocab)
    ids = bpe.encode(test)
    assert np.mean([len(i) for i in ids]) < 40
    symbols, n_bad = bpe.decode(ids)
    assert n_bad.sum() == 0
    for s, t in zip(symbols, test, strict=True):
        np.testing.assert_array_equal(s, t)
    # BPE switched off: ids are the symbols.
    plain = CodeBPE.train([train], alphabet_size=300, vocab_size=None)
    assert plain.vocab_size == 300 and plain.encode(test[:1]) == [test[0].tolist()]
    # Serialization round trip gives the same ids.
    assert CodeBPE.from_str(bpe.to_str(), 300).encode(test) == ids


def test_bpe_rejects_alphabet_larger_than_vocab_and_flags_bad_ids():
    with pytest.raises(ValueError, match="smaller than the base alphabet"):
        CodeBPE.train([np.zeros((2, 3), int)], alphabet_size=600, vocab_size=512)
    bpe = CodeBPE.train([np.arange(10)[None].repeat(5, 0)], alphabet_size=10, vocab_size=20)
    symbols, n_bad = bpe.decode([[0, 10**6, -1]])
    assert n_bad.tolist() == [2] and symbols[0].tolist() == [0]


def test_blocked_numpy_search_matches_dense_argmin(ctrl_items):
    """The CPU path (numpy, row blocks) picks the same codewords as one dense distance matrix."""
    from omnisat_train.tokenizer.rvq import block_rows, nearest_np, rvq_encode_np

    vq = _rvq(levels=4)
    vq.kmeans_init(ctrl_items, iters=5)
    x = ctrl_items[: 3 * block_rows(64) + 17]  # a ragged last block
    cb = vq.codebooks[0]
    dense = torch.cdist(x.double(), cb.double()).argmin(1).numpy()
    assert (nearest_np(x.numpy(), cb.numpy()) == dense).mean() > 0.999  # ties / fp32 rounding only
    # Residual encode: level by level equals the reference loop.
    codes, residual = [], x.clone()
    for lvl in range(4):
        idx = torch.cdist(residual.double(), vq.codebooks[lvl].double()).argmin(1)
        codes.append(idx)
        residual = residual - vq.codebooks[lvl][idx]
    ref = torch.stack(codes, 1).numpy()
    assert (rvq_encode_np(x.numpy(), vq.codebooks.numpy()) == ref).all(1).mean() > 0.99
    # With a tolerance (rows within it skip the search at later levels): the same rule as the reference loop.
    cb0 = vq.codebooks.clone()
    cb0[:, 0] = 0  # code 0 is the zero vector, as in a ResidualVQ with residual_tol
    tol, codes, residual = 0.3, [], x.clone()
    for lvl in range(4):
        idx = torch.cdist(residual.double(), cb0[lvl].double()).argmin(1)
        idx[residual.pow(2).mean(1) <= tol**2] = 0
        codes.append(idx)
        residual = residual - cb0[lvl][idx]
    ref = torch.stack(codes, 1).numpy()
    got = rvq_encode_np(x.numpy(), cb0.numpy(), tol)
    assert (ref == 0).mean() > 0.2 and (got == ref).all(1).mean() > 0.99


def test_residual_tolerance_zero_code(ctrl_items):
    """Variable rate: a residual already within tol takes the pinned zero code 0, at every later level too."""
    tol = 0.05
    vq = _rvq(levels=6, residual_tol=tol)
    vq.kmeans_init(ctrl_items, iters=5)
    assert (vq.codebooks[:, 0] == 0).all()
    vq.train()
    vq(ctrl_items)  # one EMA step keeps the zero code at zero
    vq.eval()
    assert (vq.codebooks[:, 0] == 0).all()
    codes = vq.encode(ctrl_items)
    for lvl in range(6):
        rms = (ctrl_items - vq.decode(codes[:, :lvl])).pow(2).mean(1).sqrt()
        assert (codes[rms <= tol, lvl] == 0).all()
    zero_share = (codes == 0).float().mean(0)
    assert zero_share[-1] > max(0.3, zero_share[0]), zero_share  # (code 0 can also be a plain nearest pick)
    # Coding stops only inside the tolerance: the error stays close to full-rate coding.
    full = _rvq(levels=6)
    full.kmeans_init(ctrl_items, iters=5)
    rms_tol = (ctrl_items - vq.decode(codes)).pow(2).mean(1).sqrt()
    rms_full = (ctrl_items - full.decode(full.encode(ctrl_items))).pow(2).mean(1).sqrt()
    assert rms_tol.mean() < rms_full.mean() + tol
    with pytest.raises(ValueError, match="residual_tol must be > 0"):
        _rvq(residual_tol=0.0)
