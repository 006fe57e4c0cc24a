"""Round 8's levers (benchmarks/tokenizers/levers.py): the encode rule, the centroid offsets, and the tokenizer with a
KLT across DoFs, on known values and the bundled robosuite slice."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from benchmarks.tokenizers.levers import (
    SpatialKLTTokenizer,
    centroid_offsets,
    decode_codes,
    drop_trailing_ones,
    family_config,
)
from omnisat_train.tokenizer.fit import EmbodimentData, fit_tokenizer
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

DATA = Path(__file__).resolve().parents[1] / "data" / "robosuite_human_demos" / "panda_osc_pose.npz"


def test_trailing_ones_go_only_while_they_barely_round_to_one():
    half = 8
    #             components: 0    1    2    3    4
    comps = np.array([[3.2, 0.0, 0.65, 0.0, 0.62],   # both trailing ones are below 1 - 0.3: both go
                      [3.2, 0.0, 0.95, 0.0, 0.62],   # the last goes, the one before it stays (0.95 >= 0.7)
                      [3.2, 0.0, 0.0, 0.0, -1.9],    # a trailing -2 stays
                      [0.3, 0.0, 0.0, 0.0, 0.0]])    # all zero: unchanged  # fmt: skip
    k = np.array([[3, 0, 1, 0, 1], [3, 0, 1, 0, 1], [3, 0, 0, 0, -2], [0, 0, 0, 0, 0]])
    out = drop_trailing_ones(k + half, comps, half, rounding=0.3) - half
    assert out.tolist() == [[3, 0, 0, 0, 0], [3, 0, 1, 0, 0], [3, 0, 0, 0, -2], [0, 0, 0, 0, 0]]


def test_centroid_offsets_are_the_mean_excess_of_nonzero_values():
    half = 4
    comps = np.array([[2.3, 0.2], [-1.1, -0.4], [0.2, 1.3]])
    codes = np.array([[2, 0], [-1, 0], [0, 1]]) + half
    off = centroid_offsets(comps, codes, half)
    np.testing.assert_allclose(off, [(0.3 + 0.1) / 2, 0.3])  # component 1: only the one nonzero item


@pytest.fixture(scope="module")
def panda() -> dict:
    d = np.load(DATA)
    eps = np.split(d["action"], d["episode_ends"][:-1])
    return {"name": "panda", "episodes": eps, "layout": ActionLayout.single_arm(7),
            "chunks": np.stack([eps[3][i : i + 30] for i in range(0, len(eps[3]) - 30, 7)])}  # fmt: skip


def _fit(panda: dict, step: float, build: Callable[..., OmniSATTokenizer]) -> OmniSATTokenizer:
    cfg = family_config(step)
    return fit_tokenizer([EmbodimentData("panda", panda["episodes"], panda["layout"])], cfg, build, progress=False)


@pytest.fixture(scope="module")
def plain(panda) -> OmniSATTokenizer:
    return _fit(panda, 0.1, OmniSATTokenizer)


def test_spatial_tokenizer_rotates_and_rotates_back(panda, plain):
    chunks = panda["chunks"]
    same = _fit(panda, 0.1, SpatialKLTTokenizer.builder({}))  # no rotation: the shipped tokenizer exactly
    assert same.encode(chunks, "panda") == plain.encode(chunks, "panda")
    # A random rotation of the position and the rotation DoFs: the decode still returns the chunk at the error of
    # the unrotated tokenizer (the rotation is undone after the spline; a missing inverse costs ~0.3), and the codes
    # differ from the unrotated ones.
    rng = np.random.default_rng(0)
    rots = {("panda", g): np.linalg.qr(rng.normal(size=(3, 3)))[0] for g in ("position", "rotation")}
    rotated = _fit(panda, 0.1, SpatialKLTTokenizer.builder(rots))
    st = plain.stats["panda"]
    err = {}
    for name, tok in (("plain", plain), ("rotated", rotated)):
        back = tok.decode(tok.encode(chunks, "panda"), 30, "panda")
        err[name] = float(np.abs(st.normalize(back) - st.normalize(chunks))[..., :6].mean())
    assert err["plain"] < 3e-2 and err["rotated"] < 1.5 * err["plain"], err
    assert not np.array_equal(rotated.encode_codes(chunks, "panda"), plain.encode_codes(chunks, "panda"))


def test_decode_codes_without_offsets_is_the_tokenizers_decode(panda, plain):
    tok = plain
    chunks = panda["chunks"]
    codes = tok.encode_codes(chunks, "panda")
    np.testing.assert_allclose(decode_codes(tok, "panda", codes, 30), tok.decode(tok.encode(chunks, "panda"), 30),
                               atol=1e-5)  # fmt: skip


def test_quick_run_writes_its_tables_with_consistent_points(quick_study):
    result = quick_study("benchmarks.tokenizers.levers", "tokenizer_levers_quick")
    for step, p in result["points"]["robosuite"].items():
        base = p["default family"]
        # The centroid decode changes no id; the tail rule only drops codes (never more tokens).
        assert p["centroid decode"]["tokens"] == base["tokens"], step
        assert p["tail dead zone + centroid"]["tokens"] <= base["tokens"], step
        assert 0 < p["centroid decode"]["mae_norm"] < 1.1 * base["mae_norm"], step
    coders = result["coders"]["robosuite"]
    assert set(coders) >= {"BPE (refit on these strings)", "Unigram", "class alphabets", "ideal: per position"}
    assert all(c["tokens"] > 0 for c in coders.values())
