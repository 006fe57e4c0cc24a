"""The KLT + scalar-quantization group quantizer, the epoch fit budget and loading files of the earlier format."""

import dataclasses

import numpy as np
import pytest
import torch

from omnisat_train.tokenizer import fit as fit_module
from omnisat_train.tokenizer.config import GroupConfig, OmniSATConfig, preset
from omnisat_train.tokenizer.fit import MIN_EPOCH_STEPS, fit_budget
from omnisat_train.tokenizer.klt import ScalarKLT
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer


def _klt_cfg(step: float, **kw) -> OmniSATConfig:
    tiny = preset("tiny")
    groups = {
        "position": GroupConfig(512, 3, num_ctrl=10, scalar_step=step),
        "rotation": GroupConfig(512, 3, num_ctrl=10, scalar_step=step),
        "gripper": tiny.groups["gripper"],
    }
    return dataclasses.replace(tiny, groups=groups, bpe_vocab_size=2048, **kw)


@pytest.fixture(scope="module")
def klt_tok(panda_episodes):
    return OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), _klt_cfg(0.05), embodiment="panda", progress=False
    )


def test_scalar_klt_roundtrip_error_is_bounded_by_the_step():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(500, 8)) @ rng.normal(size=(8, 8))).float()
    q = ScalarKLT(8, 4096, 0.01)
    q.fit(x)
    basis = q.basis.numpy()
    np.testing.assert_allclose(basis.T @ basis, np.eye(8), atol=1e-10)
    var = ((x.double().numpy() - q.mean.numpy()) @ basis).var(0)
    assert (np.diff(var) <= 1e-9).all(), "components by descending variance"
    codes = q.encode(x)
    assert codes.shape == (500, 8) and int(codes.min()) >= 0 and int(codes.max()) < 4096
    # Orthonormal basis: the error of each item is at most half a step per component.
    err = torch.linalg.vector_norm(q.decode(codes) - x, dim=1)
    assert float(err.max()) <= 0.5 * 0.01 * np.sqrt(8) + 1e-5
    # A missing code decodes its component to the mean (contributes nothing).
    partial = q.decode(codes[:, :3])
    full_3 = q.decode(torch.cat([codes[:, :3], torch.full((500, 5), 4096 // 2)], 1))
    torch.testing.assert_close(partial, full_3)
    with pytest.raises(ValueError, match="non-finite"):
        q.encode(torch.full((1, 8), float("nan")))


@pytest.mark.parametrize("horizon", [30, 12, 45])
def test_decode_folds_the_klt_and_the_spline_into_one_map(klt_tok, panda_chunks, horizon):
    """The CPU decode's single product per group equals the quantizer's decode followed by the spline's, for a
    missing code (-1) too, at the fitted horizon and at others; and the tokenizer's decode reads it."""
    q, spline = klt_tok.quantizers["position"], klt_tok.splines["position"]
    codes = klt_tok.encode_codes(panda_chunks, "panda")[:, :10]  # the first DoF's components
    codes[::3, 7:] = -1
    fused = q.decode_np(codes, then=spline.basis_np(horizon).T)
    two_step = spline.evaluate_np(q.decode_np(codes)[:, None], horizon)[:, :, 0]
    np.testing.assert_allclose(fused, two_step, atol=2e-6)
    ids = klt_tok.encode(panda_chunks, "panda")
    x = klt_tok.stats["panda"].normalize(klt_tok.decode(ids, horizon, "panda"))
    full = klt_tok.encode_codes(panda_chunks, "panda")
    ref = spline.evaluate_np(q.decode_np(full[:, :30].reshape(-1, 10)).reshape(len(full), 3, 10), horizon)
    np.testing.assert_allclose(x[:, :, :3], ref, atol=1e-5)


def test_trajectory_metric_makes_components_orthonormal_in_the_decoded_chunk():
    from omnisat_train.tokenizer.bspline import BSpline

    spline, horizon = BSpline(10, 3), 30
    gram = spline.gram(horizon)
    rng = np.random.default_rng(1)
    curves = np.cumsum(rng.normal(size=(400, horizon)), axis=1) * 0.05  # smooth-ish random walks
    ctrl = spline.fit(torch.from_numpy(curves[:, :, None]).float())[:, 0]  # [400, 10]
    q = ScalarKLT(10, 4096, 0.02, metric=gram)
    q.fit(ctrl)
    a, s = q.basis.numpy(), q.synthesis.numpy()
    np.testing.assert_allclose(a @ s, np.eye(10), atol=1e-9)  # synthesis inverts analysis
    # Each component's synthesis row, decoded to the trajectory, is a unit vector, orthogonal to the others.
    np.testing.assert_allclose(s @ gram @ s.T, np.eye(10), atol=1e-9)
    decoded = s @ spline._basis(horizon).T  # [10 components, 30 steps]
    np.testing.assert_allclose(decoded @ decoded.T, np.eye(10), atol=5e-3)  # up to the ridge the gram carries
    codes = q.encode(ctrl)
    traj_err = (q.decode(codes).double().numpy() - ctrl.double().numpy()) @ spline._basis(horizon).T
    assert np.linalg.norm(traj_err, axis=1).max() <= 0.5 * 0.02 * np.sqrt(10) + 1e-4
    with pytest.raises(ValueError, match="positive definite"):
        ScalarKLT(10, 4096, 0.02, metric=-gram)


def test_dead_zone_rounds_more_components_to_zero_within_its_error_bound():
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.laplace(size=(2000, 8)) * np.linspace(1.0, 0.05, 8)).float()
    plain, dead = ScalarKLT(8, 4096, 0.1), ScalarKLT(8, 4096, 0.1, rounding=0.3)
    plain.fit(x)
    dead.fit(x)
    half = 4096 // 2
    cp, cd = plain.encode(x), dead.encode(x)
    assert int((cd == half).sum()) > int((cp == half).sum())  # a wider zero bin
    assert (cd - half).abs().le((cp - half).abs()).all()  # never a larger integer than rounding gives
    coef_err = ((dead.decode(cd).double() - x.double()).numpy()) @ dead.basis.numpy()  # per component
    assert np.abs(coef_err).max() <= 0.7 * 0.1 + 1e-5  # (1 - f) step
    with pytest.raises(ValueError, match="rounding"):
        ScalarKLT(8, 512, 0.1, rounding=0.6)
    with pytest.raises(ValueError, match="scalar_rounding"):
        OmniSATConfig(groups={"position": GroupConfig(512, 3, scalar_step=0.1, scalar_rounding=0.0)})


def test_scalar_rounding_is_written_only_when_it_is_not_the_earlier_rounding(klt_tok):
    """Files saved before ``scalar_rounding`` rounded to the nearest step: the field is left out of their dict (and
    hash) at 0.5, and the default's dead zone is written and loads back."""
    assert "scalar_rounding" not in klt_tok.config.to_dict()["groups"]["position"]
    d = preset("default").to_dict()
    assert d["groups"]["position"]["scalar_rounding"] == 0.4
    assert OmniSATConfig.from_dict(d).groups["position"].scalar_rounding == 0.4


def test_trajectory_klt_saves_loads_and_keeps_the_earlier_dict(panda_episodes, panda_chunks, klt_tok, tmp_path):
    """``klt_space="trajectory"`` is written to the config (and the hash) and its synthesis matrix to the file; a
    control-space config keeps the dict it had before the field existed."""
    cfg = _klt_cfg(0.05)
    traj = dataclasses.replace(cfg, groups={
        g: dataclasses.replace(c, klt_space="trajectory") if c.scalar_step else c for g, c in cfg.groups.items()})  # fmt: skip
    tok = OmniSATTokenizer.fit(panda_episodes, ActionLayout.single_arm(7), traj, embodiment="panda", progress=False)
    assert "klt_space" not in klt_tok.config.to_dict()["groups"]["position"]
    assert tok.config.to_dict()["groups"]["position"]["klt_space"] == "trajectory"
    assert tok.content_hash != klt_tok.content_hash
    ids = tok.encode(panda_chunks, "panda")
    assert ids != klt_tok.encode(panda_chunks, "panda")
    tok.save_pretrained(tmp_path / "tok")
    loaded = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert loaded.content_hash == tok.content_hash and loaded.encode(panda_chunks, "panda") == ids
    np.testing.assert_array_equal(loaded.decode(ids, 30, "panda"), tok.decode(ids, 30, "panda"))
    assert preset("default").groups["position"].klt_space == "trajectory"


def test_klt_tokenizer_round_trips_and_its_rate_follows_the_step(panda_episodes, panda_chunks, klt_tok):
    ids = klt_tok.encode(panda_chunks, "panda")
    assert klt_tok.codes_per_chunk("panda") == 6 * 10 + 4  # 6 DoFs x 10 components + the tiny gripper's 4 levels
    x = klt_tok.decode(ids, 30, "panda")
    rng = np.percentile(np.concatenate(panda_episodes), 99, 0) - np.percentile(np.concatenate(panda_episodes), 1, 0)
    rel = np.abs(x - panda_chunks)[..., :6].mean() / rng[:6].mean()
    assert rel < 0.05, rel
    # Each chunk alone encodes like in the batch.
    assert [klt_tok.encode(c[None], "panda")[0] for c in panda_chunks[:5]] == ids[:5]
    # A coarser step: fewer tokens, larger error.
    coarse = OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), _klt_cfg(0.2), embodiment="panda", progress=False
    )
    ids_c = coarse.encode(panda_chunks, "panda")
    assert np.mean([len(i) for i in ids_c]) < np.mean([len(i) for i in ids])
    assert np.abs(coarse.decode(ids_c, 30, "panda") - panda_chunks).mean() > np.abs(x - panda_chunks).mean()


def test_klt_grammar_allows_only_valid_packets(klt_tok, panda_chunks):
    """Constrained sampling from the grammar: every packet decodes strictly, with the group's symbols in place."""
    g = klt_tok.packet_grammar("panda")
    for ids in klt_tok.encode(panda_chunks[:5], "panda"):
        assert g.check(ids)
    rng = np.random.default_rng(0)
    for _ in range(20):
        pos, ids = 0, []
        while pos < g.length:
            tok = int(rng.choice(np.flatnonzero(g.allowed[pos])))
            ids.append(tok)
            pos = int(g.next_position[pos, tok])
        assert g.check(ids)
        klt_tok.decode([ids], 30, "panda")  # strict: raises on any malformed packet


def test_klt_tokenizer_saves_and_loads(klt_tok, panda_chunks, tmp_path):
    klt_tok.save_pretrained(tmp_path / "tok")
    loaded = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert loaded.content_hash == klt_tok.content_hash
    assert loaded.encode(panda_chunks, "panda") == klt_tok.encode(panda_chunks, "panda")


def test_configs_keep_the_dict_and_hash_of_the_earlier_format(panda_tok, panda_chunks, tmp_path):
    """``scalar_step`` (added later) is left out of a saved group while None, and explicit ``steps`` drop ``epochs``,
    so an RVQ config with steps has the dict, hence the content hash, it had before they existed."""
    d = panda_tok.config.to_dict()
    assert all("scalar_step" not in g for g in d["groups"].values()) and "scalar_step" not in d["default_group"]
    assert d["steps"] == 30 and d["epochs"] is None
    panda_tok.save_pretrained(tmp_path / "tok")
    loaded = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert loaded.content_hash == panda_tok.content_hash
    assert loaded.config.groups["position"].scalar_step is None
    assert loaded.encode(panda_chunks, "panda") == panda_tok.encode(panda_chunks, "panda")


def test_fit_budget_scales_with_the_data():
    cfg = OmniSATConfig(batch_size=1000, epochs=2.0)
    assert fit_budget(cfg, 1_000_000) == (2000, 2.0, 1_000_000)
    assert fit_budget(cfg, 1_000)[0] == MIN_EPOCH_STEPS  # the floor
    explicit = dataclasses.replace(cfg, steps=7)
    assert explicit.epochs is None and fit_budget(explicit, 100_000)[0] == 7  # explicit steps win
    both = OmniSATConfig(steps=7, epochs=3.0)  # e.g. a file of the earlier version: kept as written, steps win
    assert both.epochs == 3.0 and fit_budget(both, 100_000)[0] == 7
    with pytest.raises(ValueError, match="set steps or epochs"):
        OmniSATConfig(steps=None, epochs=None)
    with pytest.raises(ValueError, match="scalar_step"):
        OmniSATConfig(groups={"position": GroupConfig(scalar_step=0.0)})


def test_fit_report_records_the_budget(panda_episodes, monkeypatch):
    monkeypatch.setattr(fit_module, "MIN_EPOCH_STEPS", 3)  # a short fit; the floor itself is tested above
    cfg = dataclasses.replace(preset("tiny"), steps=None, epochs=0.5)
    tok = OmniSATTokenizer.fit(panda_episodes, ActionLayout.single_arm(7), cfg, embodiment="panda", progress=False)
    rep = tok.fit_report
    assert rep["steps"] == fit_budget(cfg, rep["fit_windows"])[0] >= 3
    assert rep["budget"].startswith("0.5 epochs") and rep["epochs"] > 0
    assert len(rep["loss_history"]) >= 1


def test_default_spline_is_n_equals_t_and_fits_short_chunks_smoothly(panda_episodes, panda_chunks):
    """The default (round 6): one control point per fitted step and ridge 1e-6, so a 30-step chunk has no fit floor;
    a 10-step chunk is fitted with the least bending (``short_fit="curvature"``), which codes it in fewer tokens and
    at a lower error than letting the tiny ridge choose the control points between its steps. Files saved before
    the field keep their dict and load with the earlier fit."""
    cfg = dataclasses.replace(preset("default"), steps=50, batch_size=1024, bpe_train_chunks=4000, val_fraction=0.0)
    lay = ActionLayout.single_arm(7)
    tok = OmniSATTokenizer.fit(panda_episodes, lay, cfg, embodiment="panda", progress=False)
    ridge = OmniSATTokenizer.fit(panda_episodes, lay, dataclasses.replace(cfg, short_fit="ridge"), embodiment="panda",
                                 progress=False)  # fmt: skip
    assert tok.splines["position"].num_ctrl == 30 and tok.config.ridge == 1e-6
    scale = np.abs(panda_chunks).mean()
    out = {}
    for name, t in (("curvature", tok), ("ridge", ridge)):
        for steps in (10, 30):
            x = panda_chunks[:, :steps]
            ids = t.encode(x, "panda")
            mae = float(np.abs(t.decode(ids, steps, "panda") - x)[..., :6].mean() / scale)
            out[name, steps] = (np.mean([len(i) for i in ids]), mae)
    assert out["curvature", 30] == out["ridge", 30]  # T = N: the same fit
    (tok_c, mae_c), (tok_r, mae_r) = out["curvature", 10], out["ridge", 10]
    assert tok_c < 0.8 * tok_r and mae_c < mae_r, out
    assert "short_fit" not in ridge.config.to_dict() and tok.config.to_dict()["short_fit"] == "curvature"
    legacy = {k: v for k, v in tok.config.to_dict().items() if k != "short_fit"}
    assert OmniSATConfig.from_dict(legacy).short_fit == "ridge"
    with pytest.raises(ValueError, match="short_fit"):
        dataclasses.replace(cfg, short_fit="spline")


def test_default_knots_decode_shorter_chunks_and_other_horizons(panda_episodes, panda_chunks):
    """The default's averaged knots (round 7) against uniform ones: the same 30-step chunks cost the same, but the
    uniform N = T spline's near-invisible mode, which the trajectory-space KLT amplifies, shows up wherever the chunk
    is read at other times than the fitted 30: 20-step chunks and a 30-step chunk decoded at 59 steps (every other
    step of a real 59-step window) come back with a far larger error. Files saved before the field load uniform."""
    cfg = dataclasses.replace(preset("default"), steps=50, batch_size=1024, bpe_train_chunks=4000, val_fraction=0.0)
    lay = ActionLayout.single_arm(7)
    toks = {k: OmniSATTokenizer.fit(panda_episodes, lay, dataclasses.replace(cfg, knots=k), embodiment="panda",
                                    progress=False) for k in ("averaged", "uniform")}  # fmt: skip
    assert cfg.knots == "averaged" and toks["averaged"].splines["position"].knots == "averaged"
    ep = panda_episodes[3]
    long = np.stack([ep[i : i + 59] for i in range(0, len(ep) - 59, 7)])
    scale = np.abs(panda_chunks).mean()
    out = {}
    for k, t in toks.items():
        cases = [("30", panda_chunks, panda_chunks, 30), ("30 at 59", long[:, ::2], long, 59)]
        cases += [(str(k), panda_chunks[:, :k], panda_chunks[:, :k], k) for k in (20, 25)]
        for label, x, truth, h in cases:
            ids = t.encode(x, "panda")
            mae = float(np.abs(t.decode(ids, h, "panda") - truth)[..., :6].mean() / scale)
            out[k, label] = (float(np.mean([len(i) for i in ids])), mae)
    (ta, ma), (tu, mu) = out["averaged", "30"], out["uniform", "30"]
    assert abs(ta - tu) < 0.05 * tu and abs(ma - mu) < 0.1 * mu, out
    # Robosuite held out (benchmark, 200 fit steps): 20 steps 2.3e-2 -> 1.35e-2, 59 steps 8.6e-2 -> 2.4e-2; on this
    # one training episode: 20 / 25 steps 2.22e-2 / 2.41e-2 -> 2.16e-2 / 2.30e-2, 59 steps 5.7e-2 -> 3.1e-2.
    for k in ("20", "25"):
        assert out["averaged", k][1] < min(out["uniform", k][1], ma), (k, out)
        assert out["averaged", k][0] < 1.02 * out["uniform", k][0], (k, out)
    assert out["averaged", "30 at 59"][1] < 0.7 * out["uniform", "30 at 59"][1], out
    assert "knots" not in toks["uniform"].config.to_dict() and cfg.to_dict()["knots"] == "averaged"
    legacy = {k: v for k, v in cfg.to_dict().items() if k != "knots"}
    assert OmniSATConfig.from_dict(legacy).knots == "uniform"
    assert preset("paper").knots == preset("tiny").knots == "uniform"
    with pytest.raises(ValueError, match="knots"):
        dataclasses.replace(cfg, knots="chebyshev")
