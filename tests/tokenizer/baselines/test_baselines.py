"""FAST, BEAST and binning on real robosuite teleop chunks: round-trip bounds, bad input, relaxed decode, artifacts."""

import json
from pathlib import Path

import numpy as np
import pytest

from omnisat_train.episodes import chunk_episodes, load_dev_dataset
from omnisat_train.tokenizer.artifacts import TokenizerFileError
from omnisat_train.tokenizer.base import ActionTokenizer, DecodeResult, TokenizerInputError
from omnisat_train.tokenizer.baselines import (
    BEASTConfig,
    BEASTTokenizer,
    BinningTokenizer,
    FASTConfig,
    FASTTokenizer,
)
from omnisat_train.tokenizer.layout import ActionLayout

DATA = Path(__file__).resolve().parents[2] / "data"
KINDS = {
    "fast": (FASTTokenizer, FASTConfig()),
    "beast": (BEASTTokenizer, BEASTConfig()),
    "binning": (BinningTokenizer, None),
}


@pytest.fixture(scope="module")
def panda():
    eps = load_dev_dataset("robosuite_panda", DATA)
    test, _ = chunk_episodes(eps[4:], 30, 10)  # Stack: held out
    return eps[:4], test


@pytest.fixture(scope="module")
def fitted(panda):
    train, _ = panda
    return {k: cls.fit(train, config=cfg) for k, (cls, cfg) in KINDS.items()}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_protocol_and_basic_round_trip(fitted, panda, kind):
    tok = fitted[kind]
    _, test = panda
    assert isinstance(tok, ActionTokenizer) and tok.embodiments == ["panda_osc"]
    ids = tok.encode(test, embodiment="panda_osc", clip=True)
    assert all(0 <= i < tok.vocab_size for seq in ids for i in seq)
    out = tok.decode(ids, horizon=30)
    assert out.shape == test.shape and out.dtype == np.float32
    err = np.abs(np.asarray(tok.stats.normalize(out)) - np.asarray(tok.stats.normalize(test)))
    # Normalized MAE on held-out real teleop (Stack): each method's known operating point.
    assert err.mean() < {"fast": 0.02, "beast": 0.02, "binning": 0.005}[kind]


def test_binning_error_is_half_a_bin(fitted, panda):
    tok = fitted["binning"]
    _, test = panda
    rep = tok.encode_report(test)
    ok = ~rep.clipped
    assert 0 < ok.sum() < len(test)  # real data: some chunks leave the 1/99 percentile range
    x = tok.normalize(test[ok])
    err = np.asarray(tok.stats.normalize(tok.decode([rep.ids[i] for i in np.flatnonzero(ok)], 30))) - x
    assert np.abs(err).max() <= 1 / 256 + 1e-6 and len(rep.ids[0]) == 30 * 7


def test_fast_bpe_is_lossless_and_matches_rounding(fitted, panda):
    """After the range check, decode(encode(x)) is exactly DCT -> round -> inverse DCT: BPE adds no error."""
    tok = fitted["fast"]
    _, test = panda
    rep = tok.encode_report(test)
    assert not rep.clipped.any()
    decoded = np.asarray(tok.stats.normalize(tok.decode(rep.ids, 30)))
    np.testing.assert_allclose(decoded - tok.normalize(test), tok.quantization_error(test), atol=2e-5)
    # Variable length (FAST's point): steady chunks take fewer tokens than busy ones.
    lengths = np.array([len(i) for i in rep.ids])
    assert lengths.min() < lengths.mean() < lengths.max() and lengths.mean() < 30


def test_beast_binning_error_bounded_by_half_a_bin_over_the_fit(fitted, panda):
    tok = fitted["beast"]
    _, test = panda
    rep = tok.encode_report(test)
    ok = np.flatnonzero(~rep.clipped)
    x = tok.normalize(test[ok])
    fit = x + tok.fit_error(test[ok])
    dec = np.asarray(tok.stats.normalize(tok.decode([rep.ids[i] for i in ok], 30)))
    half_bin = ((tok.hi - tok.lo) / 255 / 2).max()
    # B-spline bases are non-negative and sum to 1, so a per-control-point error of e moves the curve by <= e.
    assert np.abs(dec - fit).max() <= half_bin + 1e-5
    assert all(len(i) == 10 * 7 for i in rep.ids)


def test_beast_gripper_is_picked_by_index_not_position(panda):
    train, test = panda
    perm = [6, 0, 1, 2, 3, 4, 5]  # gripper first
    lay = ActionLayout(dim=7, position=(1, 2, 3), rotation=(4, 5, 6), gripper=(0,))
    moved = [e.with_(actions=e.actions[:, perm], layout=lay) for e in train]
    a = BEASTTokenizer.fit(train)
    b = BEASTTokenizer.fit(moved)
    np.testing.assert_allclose(
        b.decode(b.encode(test[:, :, perm], clip=True), 30),
        a.decode(a.encode(test, clip=True), 30)[:, :, perm],
        atol=1e-5,
    )
    # The gripper really is piecewise constant (degree 0): at most num_basis distinct values per chunk.
    g = b.decode(b.encode(test[:, :, perm], clip=True), 30)[:, :, 0]
    assert max(len(np.unique(row)) for row in g) <= 10


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_bad_inputs_raise_clear_errors(fitted, panda, kind):
    tok = fitted[kind]
    _, test = panda
    bad = test[:2].copy()
    bad[1, 4, 2] = np.nan
    with pytest.raises(TokenizerInputError, match=r"chunks\[1\]: non-finite value nan at step 4, dim 2"):
        tok.encode(bad)
    with pytest.raises(TokenizerInputError, match="D=6 action dims, the layout expects D=7"):
        tok.encode(test[:, :, :6])
    with pytest.raises(TokenizerInputError, match="T=1 steps"):
        tok.encode(test[:, :1])
    with pytest.raises(TokenizerInputError, match="empty input"):
        tok.encode([])
    with pytest.raises(TokenizerInputError, match="unknown embodiment 'aloha'"):
        tok.encode(test, embodiment="aloha")
    with pytest.raises(TokenizerInputError, match="horizon must be a positive integer"):
        tok.decode([[1, 2]], horizon=0)
    with pytest.raises(TokenizerInputError, match="non-empty list"):
        tok.decode([], horizon=30)
    with pytest.raises(TokenizerInputError, match="fit episodes"):
        type(tok).fit([test[0][:, :6]], ActionLayout.single_arm(7))
    # Beyond the fitted range: an error naming the chunk, or clipped and reported.
    inside = test[~tok.encode_report(test).clipped][:3]
    far = inside.copy()
    far[1] *= 8.0
    with pytest.raises(TokenizerInputError, match=r"1 of 3 chunks are outside the fitted range .*chunk 1"):
        tok.encode(far)
    rep = tok.encode_report(far)
    assert rep.clipped.tolist() == [False, True, False] and rep.reasons[1]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_strict_and_relaxed_decode_of_corrupted_ids(fitted, panda, kind):
    tok = fitted[kind]
    _, test = panda
    ids = tok.encode(test[:5], clip=True)
    corrupt = [list(s) for s in ids]
    corrupt[1] = corrupt[1][:-1]  # truncated
    corrupt[2] = [*corrupt[2], tok.vocab_size + 3]  # id out of range
    corrupt[3] = [*corrupt[3], *corrupt[3][:2]]  # too long
    corrupt[4] = [-1, *corrupt[4]]
    with pytest.raises(ValueError, match=r"ids\[1\] is malformed"):
        tok.decode(corrupt, 30)
    res = tok.decode(corrupt, 30, strict=False)
    assert isinstance(res, DecodeResult) and res.valid.tolist() == [True, False, False, False, False]
    assert res.repairs[0] == "" and all(res.repairs[1:]) and res.invalid_fraction == pytest.approx(0.8)
    # The valid row decodes as it does alone (up to float summation order, which the batch size can change).
    np.testing.assert_allclose(res.actions[0], tok.decode(ids[:1], 30)[0], rtol=0, atol=1e-6)
    # Repairs stay near the data: the range checks leave no garbage (the reference FAST can return |a| = 239).
    assert np.isfinite(res.actions).all()
    assert np.abs(np.asarray(tok.stats.normalize(res.actions))).max() < 10
    # An out-of-range id appended to a valid stream is dropped, so that chunk decodes to the original.
    if kind == "fast":
        np.testing.assert_allclose(res.actions[2], tok.decode(ids[2:3], 30)[0], atol=1e-6)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_save_load_gives_identical_ids(fitted, panda, kind, tmp_path):
    tok = fitted[kind]
    _, test = panda
    tok.save_pretrained(tmp_path / "tok")
    tok.save_pretrained(tmp_path / "tok")  # overwrite in place is atomic and allowed
    back = type(tok).from_pretrained(tmp_path / "tok")
    assert back.content_hash == tok.content_hash and back.vocab_size == tok.vocab_size
    assert back.encode(test, clip=True) == tok.encode(test, clip=True)
    assert sorted(p.name for p in (tmp_path / "tok").iterdir()) == [
        "README.md",  # the model card
        "state.safetensors",
        "tokenizer_config.json",
    ]
    cfg = json.loads((tmp_path / "tok" / "tokenizer_config.json").read_text())
    cfg["norm_stats"]["q99"][0] += 0.1
    (tmp_path / "tok" / "tokenizer_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="content hash mismatch"):
        type(tok).from_pretrained(tmp_path / "tok")
    other = next(c for k, (c, _) in KINDS.items() if k != kind)
    with pytest.raises(ValueError, match=f"a '{kind}' tokenizer"):
        other.from_pretrained(tmp_path / "tok")


def test_fast_refuses_a_vocab_smaller_than_its_alphabet(panda):
    train, _ = panda
    with pytest.raises(ValueError, match="raise vocab_size or lower scale"):
        FASTTokenizer.fit(train, config=FASTConfig(scale=200, vocab_size=1024))


def _reference_recipe_lengths(train: np.ndarray, test: np.ndarray, scale: float, vocab: int) -> np.ndarray:
    """Token counts of the reference FAST processor's recipe, rebuilt from its description (peer-tokenizers.md):
    DCT -> round(coef*scale) -> row-major -> chr(int - min_token) -> ByteLevel BPE (min_frequency 2)."""
    from tokenizers import ByteLevelBPETokenizer, trainers

    from omnisat_train.tokenizer.baselines.fast import dct_matrix

    def ints(x):
        return (
            np.rint(np.einsum("kt,btd->bkd", dct_matrix(x.shape[1]), x) * scale)
            .astype(int)
            .reshape(len(x), -1)
        )

    a = ints(train)
    lo, hi = a.min(), a.max()

    def strings(q):
        return ["".join(map(chr, np.maximum(r - lo, 0))) for r in q]

    bpe = ByteLevelBPETokenizer()
    trainer = trainers.BpeTrainer(vocab_size=vocab, min_frequency=2, special_tokens=[], show_progress=False,
                                  initial_alphabet=[chr(i) for i in range(hi - lo + 1)], max_token_length=10000)  # fmt: skip
    bpe._tokenizer.train_from_iterator(strings(a), trainer=trainer)
    return np.array([len(e.ids) for e in bpe._tokenizer.encode_batch(strings(ints(test)))])


def test_fast_matches_the_reference_on_the_synthetic_set():
    """On the notes' synthetic set (a 100-episode version: fast), the reference-compatible word split gives the
    reference recipe's token count within 5%, plain BPE never needs more, and the MAE is the reference's 1.03e-2."""
    from omnisat_train.tokenizer.baselines.synthetic import synthetic_split

    train, test = synthetic_split(num_episodes=100)
    lay = ActionLayout.single_arm(7)
    ref = _reference_recipe_lengths(train, test, 10, 2048).mean()
    split = FASTTokenizer.fit(train, lay, FASTConfig(scale=10, vocab_size=2048, word_split="reference"))
    plain = FASTTokenizer.fit(train, lay, FASTConfig(scale=10, vocab_size=2048))
    ids = split.encode(test)
    ours = np.mean([len(i) for i in ids])
    assert abs(ours / ref - 1) < 0.05
    assert np.mean([len(i) for i in plain.encode(test)]) <= ours
    assert np.abs(split.decode(ids, 30) - test).mean() == pytest.approx(1.03e-2, rel=0.05)


def _garbage(b: bytes) -> bytes:
    return np.random.default_rng(0).integers(0, 256, len(b), dtype=np.uint8).tobytes()


CORRUPTIONS = {
    "truncated": lambda b: b[: len(b) // 2],
    "garbage": _garbage,
    "invalid_utf8": lambda b: b[:20] + b"\xff\xfe" + b[20:],
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
@pytest.mark.parametrize("name", ["tokenizer_config.json", "state.safetensors"])
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_corrupt_artifact_file_is_named(fitted, kind, name, corruption, tmp_path):
    tok = fitted[kind]
    tok.save_pretrained(tmp_path / "tok")
    f = tmp_path / "tok" / name
    f.write_bytes(CORRUPTIONS[corruption](f.read_bytes()))
    with pytest.raises(TokenizerFileError) as e:
        type(tok).from_pretrained(tmp_path / "tok")
    assert str(e.value).startswith(f"{f}: ") and "corrupt" in str(e.value), e.value


@pytest.mark.parametrize(
    ("kind", "edit", "what"),
    [
        ("fast", lambda d: d.pop("extra"), "missing key 'extra'"),
        ("fast", lambda d: d["extra"].pop("min_token"), "missing key 'min_token'"),
        ("fast", lambda d: d["extra"].update(bpe={"model": 3}), "stored BPE model does not parse"),
        ("beast", lambda d: d["norm_stats"].pop("q01"), "missing key 'q01'"),
        ("binning", lambda d: d["config"].update(bins=3), "unexpected keyword argument 'bins'"),
        ("binning", lambda d: d.pop("layout"), "missing key 'layout'"),
    ],
)
def test_malformed_config_is_named(fitted, kind, edit, what, tmp_path):
    fitted[kind].save_pretrained(tmp_path / "tok")
    f = tmp_path / "tok" / "tokenizer_config.json"
    cfg = json.loads(f.read_text())
    edit(cfg)
    f.write_text(json.dumps(cfg))
    with pytest.raises(TokenizerFileError, match=what) as e:
        type(fitted[kind]).from_pretrained(tmp_path / "tok")
    assert str(e.value).startswith(f"{f}: malformed {kind} tokenizer config"), e.value


def test_beast_state_without_its_arrays_is_named(fitted, tmp_path):
    from safetensors.numpy import load_file, save_file

    fitted["beast"].save_pretrained(tmp_path / "tok")
    f = tmp_path / "tok" / "state.safetensors"
    save_file({"hi": load_file(f)["hi"]}, f)  # used to be a bare KeyError: 'lo'
    with pytest.raises(TokenizerFileError, match=rf"^{f}: lacks the arrays \['lo'\]"):
        BEASTTokenizer.from_pretrained(tmp_path / "tok")
    f.unlink()
    with pytest.raises(FileNotFoundError, match=rf"^{f}: missing"):
        BEASTTokenizer.from_pretrained(tmp_path / "tok")
    (tmp_path / "tok" / "tokenizer_config.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"no tokenizer_config\.json"):
        BEASTTokenizer.from_pretrained(tmp_path / "tok")
