"""The input contract every action tokenizer shares (OmniSAT, FAST, BEAST, binning), on real robosuite chunks.

Encode: a chunk beyond what the tokenizer represents raises, naming the chunk, the DoF and the value; ``clip=True``
clips it and the encode report gives the clipped fraction. Decode: integer ids and an integer horizon only.
"""

import numpy as np
import pytest
import torch

from omnisat_train.tokenizer.base import TokenizerInputError
from omnisat_train.tokenizer.baselines import BEASTTokenizer, BinningTokenizer, FASTTokenizer
from omnisat_train.tokenizer.layout import ActionLayout

KINDS = ("omnisat", "fast", "beast", "binning")


@pytest.fixture(scope="module")
def tokenizers(panda_tok, panda_episodes):
    lay = ActionLayout.single_arm(7)
    out = {"omnisat": panda_tok}
    for name, cls in (("fast", FASTTokenizer), ("beast", BEASTTokenizer), ("binning", BinningTokenizer)):
        out[name] = cls.fit(panda_episodes, lay, embodiment="panda")
    return out


@pytest.fixture(scope="module")
def inside(tokenizers, panda_chunks):
    """Real chunks every tokenizer represents (binning's range is the 1st/99th percentiles: most chunks leave it)."""
    ok = np.ones(len(panda_chunks), dtype=bool)
    for tok in tokenizers.values():
        ok &= ~tok.encode_report(panda_chunks, "panda").clipped
    assert ok.sum() >= 4
    return panda_chunks[ok][:4]


@pytest.mark.parametrize("kind", KINDS)
def test_out_of_range_chunks_raise_or_are_clipped_and_reported(tokenizers, inside, kind):
    tok = tokenizers[kind]
    far = inside.copy()
    far[2, 5, 2] = 100 * np.abs(inside[:, :, 2]).max()  # one value of chunk 2 (step 5, dof 2), 100x too far
    # OmniSAT used to encode this silently (98% relative error, relaxed decode valid); now every tokenizer refuses.
    msg = r"1 of 4 chunks are outside the fitted range .*chunk 2: .*dof 2.*not in \[.*pass clip=True"
    with pytest.raises(TokenizerInputError, match=msg):
        tok.encode(far, "panda")
    ids = tok.encode(far, "panda", clip=True)
    rep = tok.encode_report(far, "panda")
    assert rep.ids == ids and rep.clipped.tolist() == [False, False, True, False]
    assert rep.clipped_fraction == 0.25 and "dof 2" in rep.reasons[2] and rep.reasons[0] == ""
    # The other chunks keep their ids: the check only flags, it never moves in-range data.
    assert [ids[i] for i in (0, 1, 3)] == tok.encode(inside[[0, 1, 3]], "panda")
    assert all(0 <= i < tok.vocab_size for seq in ids for i in seq)


def test_omnisat_encodable_range_is_the_robust_range_plus_margin(panda_tok, panda_episodes, inside):
    """|x| <= 1 + encode_margin (= 3) normalized, widened to the fitted min/max: training data never raises."""
    st, (lo, hi) = panda_tok.stats["panda"], panda_tok.encodable_range("panda")
    m = panda_tok.config.encode_margin
    assert m == 2.0
    np.testing.assert_allclose(lo, np.minimum(-1 - m, st.normalize(st.min)), rtol=1e-6)
    np.testing.assert_allclose(hi, np.maximum(1 + m, st.normalize(st.max)), rtol=1e-6)
    for ep in panda_episodes:  # every window of every episode, held-out ones included (peak |x| = 2.97)
        windows = np.stack([ep[i : i + 30] for i in range(0, len(ep) - 30, 5)])
        assert not panda_tok.encode_report(windows, "panda").clipped.any()
    # Just inside / just outside the margin, in original units.
    x = st.normalize(inside[:1]).astype(np.float32)
    for value, ok in ((2.99, True), (3.01, False)):
        x[0, 7, 0] = value
        assert panda_tok.encode_report(st.denormalize(x), "panda").clipped.tolist() == [not ok]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "ids",
    [
        [[1.0, 2.0]],
        [["1", "2"]],
        [[True, False]],
        [[[1, 2]]],
        [[1, [2, 3]]],
        [None],
        [5, 6],
        ["12"],
        "12",
        None,
        [],
        np.array([[1.5, 2.0]]),
        torch.tensor([[1.0, 2.0]]),
    ],
    ids=lambda v: repr(v)[:24],
)
def test_decode_takes_integer_ids_only(tokenizers, kind, ids):
    with pytest.raises(
        TokenizerInputError, match=r"decode: (ids\[0\] must be a 1-D sequence of integers|expected)"
    ):
        tokenizers[kind].decode(ids, 30, "panda", strict=False)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("horizon", [True, False, 30.9, 30.0, np.float64(30), "30", None, 0, -1])
def test_decode_takes_an_integer_horizon_only(tokenizers, inside, kind, horizon):
    tok = tokenizers[kind]
    ids = tok.encode(inside[:2], "panda")
    with pytest.raises(TokenizerInputError, match="horizon must be a positive integer"):
        tok.decode(ids, horizon, "panda")


@pytest.mark.parametrize("kind", KINDS)
def test_decode_accepts_every_integer_container(tokenizers, inside, kind):
    tok = tokenizers[kind]
    ids = tok.encode(inside, "panda")
    ref = tok.decode(ids, 30, "panda")
    forms = [
        [np.asarray(s, dtype=np.int32) for s in ids],
        [torch.tensor(s) for s in ids],
        tuple(tuple(s) for s in ids),
        np.array(ids, dtype=object) if len({len(s) for s in ids}) > 1 else np.array(ids),
    ]
    for form in forms:
        np.testing.assert_array_equal(tok.decode(form, np.int64(30), "panda"), ref)
