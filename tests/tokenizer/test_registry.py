"""The tokenizer registry: every kind fits on real data (robosuite Panda teleop + a MediaPipe human hand), saves, and
loads back by its kind with the same content hash and the same ids; bad kinds, options and files are named."""

import json
import re

import numpy as np
import pytest

from omnisat_train.tokenizer.artifacts import TokenizerFileError
from omnisat_train.tokenizer.baselines import (
    BEASTConfig,
    BEASTTokenizer,
    BinningTokenizer,
    FASTTokenizer,
    PerEmbodimentTokenizer,
)
from omnisat_train.tokenizer.config import preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer
from omnisat_train.tokenizer.registry import (
    FIT_KINDS,
    fit_action_tokenizer,
    load_action_tokenizer,
    saved_kind,
)

HAND = ActionLayout(dim=9, extra={"fingers": tuple(range(9))})
BASELINES = {"fast": FASTTokenizer, "beast": BEASTTokenizer, "binning": BinningTokenizer}


def _config(kind: str):
    return preset("tiny") if kind == "omnisat" else None  # None: the baseline's defaults


@pytest.fixture(scope="module")
def datasets(panda_episodes, hand_episodes) -> list[EmbodimentData]:
    return [
        EmbodimentData("panda", panda_episodes, ActionLayout.single_arm(7)),
        EmbodimentData("hand", hand_episodes, HAND),
    ]


@pytest.fixture(scope="module")
def fitted(datasets):
    return {kind: fit_action_tokenizer(kind, datasets, _config(kind), progress=False) for kind in FIT_KINDS}


@pytest.fixture(scope="module")
def chunks(datasets) -> dict[str, np.ndarray]:
    """Real 30-step chunks of each embodiment: the first 150 steps of its first episode."""
    return {d.name: np.stack([d.episodes[0][s : s + 30] for s in range(0, 150, 30)]) for d in datasets}


@pytest.fixture(scope="module")
def spread(datasets) -> dict[str, np.ndarray]:
    """Per embodiment and DoF, the 1st-99th percentile span of every step: the unit of the round-trip error."""
    steps = {d.name: np.concatenate(d.episodes) for d in datasets}
    return {n: np.percentile(x, 99, axis=0) - np.percentile(x, 1, axis=0) for n, x in steps.items()}


@pytest.mark.parametrize("kind", FIT_KINDS)
def test_every_kind_fits_saves_and_loads_with_the_same_hash_and_ids(fitted, chunks, spread, kind, tmp_path):
    tok = fitted[kind]
    assert sorted(tok.embodiments) == ["hand", "panda"]
    ids = {name: tok.encode(c, name, clip=True) for name, c in chunks.items()}
    for name, c in chunks.items():
        assert all(0 <= i < tok.vocab_size for seq in ids[name] for i in seq)
        rec = tok.decode(ids[name], 30, name)
        assert rec.shape == c.shape
        assert (np.abs(rec - c) / spread[name]).mean() < 0.05, (kind, name)

    tok.save_pretrained(tmp_path / "tok")
    assert saved_kind(tmp_path / "tok") == ("omnisat" if kind == "omnisat" else "per_embodiment")
    back = load_action_tokenizer(tmp_path / "tok")
    assert type(back) is type(tok) and back.content_hash == tok.content_hash
    assert back.vocab_size == tok.vocab_size
    for name, c in chunks.items():
        assert back.encode(c, name, clip=True) == ids[name]
        np.testing.assert_array_equal(back.decode(ids[name], 30, name), tok.decode(ids[name], 30, name))


def test_baselines_fit_one_member_per_embodiment_in_one_id_space(fitted, datasets):
    for kind, cls in BASELINES.items():
        tok = fitted[kind]
        assert isinstance(tok, PerEmbodimentTokenizer) and tok.member_kind == kind
        for d in datasets:  # each member is exactly the baseline fit on its embodiment alone
            alone = cls.fit(d.episodes, d.layout, embodiment=d.name)
            assert tok.members[d.name].content_hash == alone.content_hash, (kind, d.name)
    # FAST's BPE merges mean different things per member: disjoint ranges; bins are shared.
    fast = fitted["fast"]
    assert fast.offsets == {"panda": 0, "hand": fast.members["panda"].vocab_size}
    assert fast.vocab_size == sum(m.vocab_size for m in fast.members.values())
    for kind in ("beast", "binning"):
        assert fitted[kind].offsets == {"panda": 0, "hand": 0} and fitted[kind].vocab_size == 256


def test_omnisat_fits_jointly_like_the_class_method(fitted, datasets, panda_tok, panda_chunks):
    joint = fitted["omnisat"]
    assert isinstance(joint, OmniSATTokenizer) and joint.embodiments == ["hand", "panda"]
    # One dataset through the registry is the class method's fit, id for id (panda_tok: the same data and preset).
    alone = fit_action_tokenizer("omnisat", datasets[:1], preset("tiny"), progress=False)
    assert alone.content_hash == panda_tok.content_hash
    assert alone.encode(panda_chunks, "panda") == panda_tok.encode(panda_chunks, "panda")


def test_baseline_windows_per_embodiment(datasets):
    tok = fit_action_tokenizer(
        "beast", datasets, chunk_len={"panda": 30, "hand": 20}, stride={"panda": 5, "hand": 4}
    )
    hand = BEASTTokenizer.fit(datasets[1].episodes, HAND, embodiment="hand", chunk_len=20, stride=4)
    assert tok.members["hand"].content_hash == hand.content_hash
    with pytest.raises(ValueError, match="chunk_len has no entry for embodiment 'hand'"):
        fit_action_tokenizer("binning", datasets, chunk_len={"panda": 30})


@pytest.mark.parametrize(
    ("kind", "config", "options", "error", "match"),
    [
        ("vqvae", None, {}, ValueError, r"kind 'vqvae' to fit \(known: omnisat, fast, beast"),
        ("per_embodiment", None, {}, ValueError, "what fitting a baseline kind returns"),
        ("fast", None, {"chunk_size": 30}, TypeError, r"unknown options \['chunk_size'\]; fast takes"),
        ("omnisat", None, {"chunk_len": 30}, TypeError, "config.chunk_len"),
        ("fast", BEASTConfig(), {}, TypeError, "config must be a FASTConfig, got BEASTConfig"),
    ],
)
def test_fit_errors_name_the_kind_option_or_config(datasets, kind, config, options, error, match):
    with pytest.raises(error, match=match):
        fit_action_tokenizer(kind, datasets, config, **options)


def test_fit_rejects_bad_datasets(datasets):
    with pytest.raises(ValueError, match="non-empty list of EmbodimentData"):
        fit_action_tokenizer("binning", [])
    with pytest.raises(ValueError, match="names must be unique"):
        fit_action_tokenizer("binning", [datasets[0], datasets[0]])


@pytest.mark.parametrize("kind", FIT_KINDS)
def test_a_corrupt_config_names_the_file(fitted, kind, tmp_path):
    fitted[kind].save_pretrained(tmp_path / "tok")
    config = tmp_path / "tok" / "tokenizer_config.json"
    config.write_text(config.read_text()[:40])  # truncated
    with pytest.raises(TokenizerFileError, match=f"^{re.escape(str(config))}: invalid JSON"):
        load_action_tokenizer(tmp_path / "tok")


def test_an_unknown_saved_kind_or_a_missing_config_is_named(fitted, tmp_path):
    fitted["binning"].save_pretrained(tmp_path / "tok")
    config = tmp_path / "tok" / "tokenizer_config.json"
    cfg = json.loads(config.read_text())
    config.write_text(json.dumps({**cfg, "kind": "vqvae"}))
    with pytest.raises(
        TokenizerFileError, match=f"^{re.escape(str(config))}: unknown action tokenizer kind 'vqvae'"
    ):
        load_action_tokenizer(tmp_path / "tok")
    with pytest.raises(FileNotFoundError, match=r"nowhere: no tokenizer_config\.json"):
        load_action_tokenizer(tmp_path / "nowhere")
