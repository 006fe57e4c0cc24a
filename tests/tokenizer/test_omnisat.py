"""OmniSATTokenizer end to end on real robosuite Panda teleop data (tiny preset for speed)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from omnisat_train.tokenizer.base import TokenizerInputError
from omnisat_train.tokenizer.config import GroupConfig, OmniSATConfig, preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer


def test_round_trip_error_and_lengths(panda_tok, panda_chunks):
    ids = panda_tok.encode(panda_chunks, embodiment="panda")
    assert all(0 <= i < panda_tok.vocab_size for row in ids for i in row)
    rec = panda_tok.decode(ids, horizon=30, embodiment="panda")
    assert rec.shape == panda_chunks.shape and rec.dtype == np.float32
    st = panda_tok.stats["panda"]
    mae_norm = np.abs(st.normalize(rec) - st.normalize(panda_chunks)).mean()
    fit_only = np.abs(
        st.normalize(np.stack(panda_tok.spline_roundtrip(panda_chunks, "panda"))) - st.normalize(panda_chunks)
    ).mean()
    # These chunks are from a training episode or not (split by seed); either way the quantizer adds little.
    assert fit_only < mae_norm < fit_only + 0.03
    assert mae_norm < 0.06
    # BPE shortens the 7 DoF x 4 level = 28 code stream.
    assert panda_tok.codes_per_chunk("panda") == 28
    assert np.mean([len(r) for r in ids]) < 28


def test_fit_report_and_inspect(panda_tok):
    rep = panda_tok.fit_report["embodiments"]["panda"]
    assert rep["train_episodes"] + rep["val_episodes"] == 5 and rep["val_episodes"] == 1
    for split in ("train", "val"):
        r = rep[split]
        assert r["mae_norm"] >= r["fit_mae_norm"] > 0
        assert r["tokens_mean"] <= r["codes_per_chunk"]
        assert set(r["group_mae_norm"]) == {"position", "rotation", "gripper"}
    assert 0.01 < rep["train_outside_fraction"] < 0.03  # 1st/99th percentiles: ~2% outside, not clipped
    usage = rep["codebook_usage"]
    assert len(usage["position"]) == 4 and all(0 < lvl["used"] <= 1 for lvl in usage["position"])
    info = panda_tok.inspect()
    assert (
        info["embodiments"]["panda"]["codes_per_chunk"] == 28
        and info["content_hash"] == panda_tok.content_hash
    )


def test_any_horizon_and_variable_length_chunks(panda_tok, panda_episodes):
    ep = panda_episodes[2]
    chunks = [ep[0:10], ep[100:130], ep[200:250], ep[300:302]]
    ids = panda_tok.encode(chunks, embodiment="panda")
    # Decode the 30-step chunk at 60 steps: the same motion sampled twice as finely.
    fine = panda_tok.decode([ids[1]], horizon=60, embodiment="panda")[0]
    coarse = panda_tok.decode([ids[1]], horizon=30, embodiment="panda")[0]
    np.testing.assert_allclose(fine[[0, -1]], coarse[[0, -1]], atol=1e-5)  # same curve: endpoints coincide
    assert fine.shape == (60, 7)


def test_save_load_identical_ids(panda_tok, panda_chunks, tmp_path):
    panda_tok.save_pretrained(tmp_path / "tok")
    assert {p.name for p in (tmp_path / "tok").iterdir()} >= {
        "tokenizer_config.json",
        "norm_stats.json",
        "codebooks.safetensors",
        "bpe.json",
    }
    loaded = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert loaded.content_hash == panda_tok.content_hash
    assert loaded.encode(panda_chunks, "panda") == panda_tok.encode(panda_chunks, "panda")
    # A tampered file is detected, not silently used.
    stats = (tmp_path / "tok" / "norm_stats.json").read_text().replace('"count": ', '"count": 1')
    (tmp_path / "tok" / "norm_stats.json").write_text(stats)
    with pytest.raises(ValueError, match="content hash mismatch"):
        OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    # A file from a version without some config field: named, not reported as corruption.
    cfg_file = tmp_path / "tok" / "tokenizer_config.json"
    cfg = json.loads(cfg_file.read_text())
    del cfg["config"]["residual_tol"]
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"lacks config fields \['residual_tol'\]"):
        OmniSATTokenizer.from_pretrained(tmp_path / "tok")


def test_fit_is_reproducible(panda_episodes, panda_tok):
    again = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), preset("tiny"), embodiment="panda", progress=False
    )
    assert again.content_hash == panda_tok.content_hash


def test_ids_do_not_depend_on_the_batch():
    """A chunk gets the same ids alone, in a batch, shuffled, and among chunks of other lengths.

    The case that found it: five-step Bridge chunks (the smoke robot data), N=6 > T (ridge), codebooks larger than
    the data (many near-tie codewords). Last-bit differences of torch's batched spline fit flipped codes: 26 of 75
    chunks got other ids alone than in their batch.
    """
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.smoke.build import SMOKE_SPECS

    spec = load_embodiment_specs(SMOKE_SPECS)["robot"]
    episodes = [e.actions for e in read_spec_episodes(spec) if isinstance(e, Episode)]
    cfg = preset(
        "tiny", num_ctrl=6, num_levels=4, chunk_len=5, steps=30, batch_size=1024, bpe_vocab_size=1024
    )
    tok = OmniSATTokenizer.fit(episodes, spec.layout, cfg, embodiment="robot", progress=False)
    chunks = np.stack([e[i : i + 5] for e in episodes for i in range(0, len(e) - 4, 2)])
    batch = tok.encode(chunks, "robot")
    alone = [tok.encode(c[None], "robot")[0] for c in chunks]
    assert sum(a != b for a, b in zip(alone, batch, strict=True)) == 0
    perm = np.random.default_rng(0).permutation(len(chunks))
    assert tok.encode(chunks[perm], "robot") == [batch[i] for i in perm]
    assert tok.encode([episodes[0][:17], *chunks, episodes[1][:9]], "robot")[1:-1] == batch


def test_a_batch_encoded_in_parts_gets_the_ids_of_one_call(monkeypatch, panda_tok, panda_chunks, panda_episodes):
    """A large encode goes in parts (the BPE of one in a worker thread while the next part's codes are computed):
    the same ids in the same order, for one length and for mixed lengths, and the same range errors."""
    import omnisat_train.tokenizer.omnisat as omnisat_module

    mixed = [panda_episodes[0][:17], *panda_chunks[:11], panda_episodes[1][:9], *panda_chunks[11:20]]
    whole, whole_mixed = panda_tok.encode(panda_chunks, "panda"), panda_tok.encode(mixed, "panda")
    report = panda_tok.encode_report(panda_chunks * 3, "panda")
    monkeypatch.setattr(omnisat_module, "ENCODE_PART_ROWS", 4)
    assert len(panda_chunks) > 8
    assert panda_tok.encode(panda_chunks, "panda") == whole
    assert panda_tok.encode(mixed, "panda") == whole_mixed
    parted = panda_tok.encode_report(panda_chunks * 3, "panda")
    assert parted.ids == report.ids and parted.reasons == report.reasons and report.clipped.any()
    np.testing.assert_array_equal(parted.clipped, report.clipped)
    bad = panda_chunks.copy()
    bad[6, 3, 2] = 1e3
    with pytest.raises(TokenizerInputError, match="chunk 6"):
        panda_tok.encode(bad, "panda")


def test_strict_and_relaxed_decode_of_corrupted_sequences(panda_tok, panda_chunks):
    ids = panda_tok.encode(panda_chunks[:4], "panda")
    corrupted = [ids[0][:-2], [*ids[1], panda_tok.vocab_size + 5], [], ids[3]]
    with pytest.raises(ValueError, match="chunk 0 is malformed"):
        panda_tok.decode(corrupted, horizon=30, embodiment="panda")
    res = panda_tok.decode(corrupted, horizon=30, embodiment="panda", strict=False)
    assert res.valid.tolist() == [False, False, False, True]
    assert "missing" in res.repairs[0] and "out-of-range" in res.repairs[1] and res.repairs[3] == ""
    assert res.actions.shape == (4, 30, 7) and np.isfinite(res.actions).all()
    # The id out of range was dropped, the rest decoded exactly as before.
    np.testing.assert_allclose(res.actions[1], panda_tok.decode([ids[1]], 30, "panda")[0], atol=1e-6)
    # The empty sequence decodes to the dataset's mid-range, *flagged* invalid (never a silent zero chunk).
    np.testing.assert_allclose(
        res.actions[2], np.broadcast_to(panda_tok.stats["panda"].center, (30, 7)), atol=1e-5
    )


def test_level_major_truncation_decodes_coarse(panda_episodes, panda_chunks):
    cfg = dataclasses.replace(preset("tiny"), order="level_major", end_of_dof=False, bpe_vocab_size=None)
    tok = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False
    )
    ids = tok.encode(panda_chunks, "panda")
    st = tok.stats["panda"]
    target = st.normalize(panda_chunks)
    errs = []
    for levels in (1, 2, 4):
        res = tok.decode([row[: 7 * levels] for row in ids], 30, "panda", strict=False)
        assert res.valid.all() == (levels == 4)
        errs.append(np.abs(st.normalize(res.actions) - target).mean())
    assert errs[0] > errs[1] > errs[2]


@pytest.mark.parametrize(
    ("bad", "msg"),
    [
        (lambda c: np.where(np.arange(30)[None, :, None] == 3, np.nan, c), "non-finite"),
        (lambda c: np.where(c > 0, np.inf, c), "non-finite"),
        (lambda c: c[:, :, :6], "D=6"),
        (lambda c: (c * 100).astype(np.int64), "not floating point"),
        (lambda c: c[:, :1], "T=1"),
        (lambda c: c[:0], "empty"),
        (lambda c: c[0], "2-D"),
        (lambda c: torch.from_numpy(c).int(), "not floating point"),
    ],
)
def test_bad_input_is_a_clear_error(panda_tok, panda_chunks, bad, msg):
    with pytest.raises(ValueError, match=msg):
        panda_tok.encode(bad(panda_chunks[:3].copy()), "panda")


def test_bad_fit_input_raises_before_training(panda_episodes, panda_tok):
    lay = ActionLayout.single_arm(7)
    poisoned = [e.copy() for e in panda_episodes]
    poisoned[-1][10, 2] = np.nan  # the last episode: everything before it would already be "seen"
    with pytest.raises(ValueError, match="episode 4: non-finite value at step 10, dim 2"):
        OmniSATTokenizer.fit(poisoned, lay, preset("tiny"), progress=False)
    with pytest.raises(ValueError, match=r"shape \(261, 6\)"):
        OmniSATTokenizer.fit([panda_episodes[0][:, :6]], lay, preset("tiny"), progress=False)
    with pytest.raises(ValueError, match="no episodes"):
        OmniSATTokenizer.fit([], lay, preset("tiny"), progress=False)
    with pytest.raises(ValueError, match="unknown embodiment"):
        panda_tok.encode(panda_episodes[0][None, :30], "b")
    with pytest.raises(ValueError, match="smaller than the base alphabet"):
        OmniSATTokenizer.fit(
            panda_episodes, lay, dataclasses.replace(preset("tiny"), bpe_vocab_size=300), progress=False
        )


def test_one_token_space_for_several_embodiments(panda_episodes, handover_episodes, hand_episodes):
    """Single arm (7-D), dual arm (14-D) and a human hand (fingers group) share group codebooks."""
    handover, hand = handover_episodes, hand_episodes
    dual = ActionLayout(dim=14, position=(0, 1, 2, 7, 8, 9), rotation=(3, 4, 5, 10, 11, 12), gripper=(6, 13))
    tok = OmniSATTokenizer.fit(
        [
            EmbodimentData("panda", panda_episodes, ActionLayout.single_arm(7)),
            EmbodimentData("handover", handover, dual),
            EmbodimentData("hand", hand, ActionLayout(dim=9, extra={"fingers": tuple(range(9))})),
        ],
        config=preset("tiny"),
        progress=False,
    )
    assert tok.embodiments == ["hand", "handover", "panda"]
    assert tok.group_names == ["position", "rotation", "gripper", "fingers"]
    assert tok.codes_per_chunk("handover") == 2 * tok.codes_per_chunk("panda") == 56
    for name, eps in (("panda", panda_episodes), ("handover", handover), ("hand", hand)):
        chunk = eps[0][None, 20:50]
        rec = tok.decode(tok.encode(chunk, name), 30, name)
        st = tok.stats[name]
        assert np.abs(st.normalize(rec) - st.normalize(chunk)).mean() < 0.15, name
    # Same group, same codebook: position codes of the single arm are valid codes for the dual arm.
    with pytest.raises(ValueError, match="several embodiments"):
        tok.encode(panda_episodes[0][None, :30])


def test_learned_encoder_trains(panda_episodes, panda_chunks):
    cfg = dataclasses.replace(preset("tiny"), encoder="mlp", steps=10)
    tok = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False
    )
    hist = tok.fit_report["loss_history"]
    assert all(np.isfinite(h["loss"]) for h in hist)
    # Starts at the identity (zero-initialized last layer), so it is never much worse than quantizing directly.
    assert max(h["recon"] for h in hist) < 2 * hist[0]["recon"]
    assert any(
        p.abs().sum() > 0 for p in tok.encoders["position"].net[2].parameters()
    )  # it moved from identity
    rec = tok.decode(tok.encode(panda_chunks, "panda"), 30, "panda")
    assert np.isfinite(rec).all()
    # The learned encoder's initial weights come from the fit's seed, not from whatever the caller's RNG holds.
    torch.manual_seed(12345)
    again = OmniSATTokenizer.fit(panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False)
    assert again.content_hash == tok.content_hash
    assert again.encode(panda_chunks, "panda") == tok.encode(panda_chunks, "panda")


def test_config_round_trip():
    cfg = preset("paper")
    assert OmniSATConfig.from_dict(cfg.to_dict()) == cfg
    assert OmniSATConfig.from_dict(OmniSATConfig().to_dict()) == OmniSATConfig() == preset("default")
    # The paper preset stays literal whatever the defaults are: N=8, L=8 everywhere, 256/256/64, no tolerance.
    grip = cfg.group("gripper")
    assert (cfg.num_ctrl, cfg.num_levels, cfg.residual_tol, cfg.encoder) == (8, 8, None, "mlp")
    assert (grip.num_ctrl, grip.num_levels, grip.codebook_size, grip.degree) == (8, 8, 64, 0)
    # The defaults picked from the benchmark (docs/tokenizer.md): position / rotation (and unlisted groups) KLT +
    # scalar quantization with one control point per fitted step (N = T, ridge 1e-6), step 0.1, 512 symbols;
    # gripper unchanged (one segment per step, one level, RVQ); the fit budget in epochs.
    d = OmniSATConfig()
    for g in ("position", "rotation", "fingers"):
        gc = d.group(g)
        assert (gc.num_ctrl, gc.num_levels, gc.codebook_size, gc.scalar_step, gc.degree) == (30, 30, 512, 0.1, 3)
    assert d.ridge == 1e-6 and cfg.ridge == preset("tiny").ridge == 1e-3
    # N follows the fitted chunk length, but a cubic spline needs at least 4 control points.
    assert preset("default", chunk_len=16).group("position").num_ctrl == 16
    assert preset("default", chunk_len=3).group("position").num_ctrl == 4
    assert (d.group("gripper").num_ctrl, d.group("gripper").num_levels) == (d.chunk_len, 1)
    assert (d.group("gripper").scalar_step, d.group("gripper").codebook_size, d.residual_tol) == (None, 64, 0.04)
    assert (d.steps, d.epochs) == (None, 2.0)
    assert cfg.group("fingers").scalar_step is None and preset("tiny").group("fingers").scalar_step is None
    with pytest.raises(ValueError, match="unknown fields"):
        OmniSATConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="unknown OmniSAT preset"):
        preset("nope")


def _switch_chunks(episodes: list[np.ndarray]) -> np.ndarray:
    """30-step Panda windows (stride 3) in which the gripper command flips."""
    chunks = np.concatenate([np.stack([e[i : i + 30] for i in range(0, len(e) - 30, 3)]) for e in episodes])
    return chunks[(np.abs(np.diff(chunks[:, :, 6], axis=1)) > 0.5).any(1)]


def test_gripper_segments_and_levels_per_group(panda_episodes, panda_tok, tmp_path):
    """A degree-0 gripper with one segment per step (N = T) and one level: every switch time is representable."""
    base = preset("tiny")
    cfg = dataclasses.replace(
        base, groups={**base.groups, "gripper": GroupConfig(64, 0, num_ctrl="chunk_len", num_levels=1)}
    )
    tok = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False
    )
    assert tok.codes_per_chunk("panda") == 6 * 4 + 1
    sw = _switch_chunks(panda_episodes)
    assert len(sw) > 50
    errs = {}
    for name, t in (("base", panda_tok), ("switch", tok)):
        e = np.abs(t.decode(t.encode(sw, "panda"), 30, "panda")[:, :, 6] - sw[:, :, 6])
        errs[name] = (e.mean(), (e.max(1) > 1).mean())  # gripper MAE, share of chunks with a flipped step
    # Measured: MAE 0.12 -> 0.018, flipped chunks 84% -> 12% (the tiny preset's 6 segments of 5 steps).
    assert errs["switch"][0] < 0.3 * errs["base"][0], errs
    assert errs["switch"][1] < 0.3 < errs["base"][1], errs
    assert [len(v) for v in tok.codebook_usage(sw, "panda").values()] == [4, 4, 1]
    tok.save_pretrained(tmp_path / "tok")
    again = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert again.encode(sw[:20], "panda") == tok.encode(sw[:20], "panda")
    assert cfg.group("gripper").num_ctrl == 30 and cfg.group("position").num_ctrl == 6
    with pytest.raises(ValueError, match="num_levels must be >= 1"):
        OmniSATConfig(groups={"gripper": GroupConfig(64, 0, num_levels=0)})
    with pytest.raises(ValueError, match="num_ctrl must be an int, 'chunk_len' or None"):
        OmniSATConfig(groups={"gripper": GroupConfig(64, 0, num_ctrl="steps")})


def test_residual_tolerance_shortens_streams(panda_episodes, panda_tok, panda_chunks):
    cfg = dataclasses.replace(preset("tiny"), residual_tol=0.05)
    tok = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False
    )
    assert tok.codes_per_chunk("panda") == panda_tok.codes_per_chunk("panda")  # fixed stream, cheaper symbols
    n_tol = np.mean([len(r) for r in tok.encode(panda_chunks, "panda")])
    n_full = np.mean([len(r) for r in panda_tok.encode(panda_chunks, "panda")])
    assert n_tol < 0.9 * n_full, (n_tol, n_full)
    st = tok.stats["panda"]
    rec = tok.decode(tok.encode(panda_chunks, "panda"), 30, "panda")
    assert np.abs(st.normalize(rec) - st.normalize(panda_chunks)).mean() < 0.06


@pytest.fixture(scope="module")
def default_gripper_tok(panda_episodes) -> OmniSATTokenizer:
    """The tiny preset with the default gripper (30 segments at chunk_len=30, one level) and the default residual
    tolerance: the combination whose short chunks used to quantize to the zero code."""
    base = preset("tiny")
    cfg = dataclasses.replace(
        base,
        residual_tol=OmniSATConfig().residual_tol,
        steps=10,
        groups={**base.groups, "gripper": OmniSATConfig().groups["gripper"]},
    )
    return OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False
    )


def test_default_gripper_decodes_every_chunk_length(default_gripper_tok, panda_episodes):
    """Every T from 2 to 90, encoded and decoded at T: the gripper command (robosuite, -1 open / +1 closed) comes back
    with the right sign on (nearly) every step. Short chunks go through the 30-step grid (``bspline.py``)."""
    tok = default_gripper_tok
    assert tok.config.group("gripper").num_ctrl == 30 and tok.config.resample_short
    wrong = {}
    for t in range(2, 91):
        chunks = np.concatenate(
            [np.stack([e[i : i + t] for i in range(0, len(e) - t, 9)]) for e in panda_episodes]
        )
        rec = tok.decode(tok.encode(chunks, "panda"), t, "panda")
        wrong[t] = float((np.sign(rec[:, :, 6]) != chunks[:, :, 6]).mean())
    # Measured: no wrong step for T <= 8, at most 0.4% (T = 90; 0.1% at the fitted T = 30, 2 steps at T = 10): the
    # one-level 64-code gripper codebook's own limit on chunks with switches. Before: 100% wrong for T <= 12.
    assert max(wrong.values()) < 0.01, {t: w for t, w in wrong.items() if w >= 0.01}
    assert max(wrong[t] for t in range(2, 9)) == 0.0 and np.mean(list(wrong.values())) < 0.003
    # The chunk length the tokenizer was fitted at keeps exactly the plain spline fit (same ids as before the fix).
    plain = OmniSATTokenizer(
        dataclasses.replace(tok.config, resample_short=False), tok.layouts, tok.stats, tok.bpe, tok.fit_report
    )
    plain.modules.load_state_dict(tok.modules.state_dict())
    chunks = np.stack([panda_episodes[3][i : i + 30] for i in range(0, 1400, 10)])
    assert plain.encode(chunks, "panda") == tok.encode(chunks, "panda")
    # Without the grid, the failure this guards against: a 10-step chunk's 20 empty segments pull the gripper to the
    # zero code, decoded as 0.0 (the mid-range) on every step.
    short = chunks[:, :10]
    assert (np.abs(plain.decode(plain.encode(short, "panda"), 10, "panda")[:, :, 6]) < 0.01).all()
    assert (np.sign(tok.decode(tok.encode(short, "panda"), 10, "panda")[:, :, 6]) == short[:, :, 6]).all()
