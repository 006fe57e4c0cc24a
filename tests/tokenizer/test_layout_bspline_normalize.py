import numpy as np
import pytest
import torch

from omnisat_train.tokenizer.bspline import BSpline, basis_matrix
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.normalize import NormStats, RunningStats, compute_norm_stats


# --- ActionLayout -------------------------------------------------------------------------------------------
def test_layout_groups_and_dual_arm():
    lay = ActionLayout(dim=14, position=(0, 1, 2, 7, 8, 9), rotation=(3, 4, 5, 10, 11, 12), gripper=(6, 13))
    assert list(lay.groups) == ["position", "rotation", "gripper"]
    assert lay.coded_dims == (0, 1, 2, 7, 8, 9, 3, 4, 5, 10, 11, 12, 6, 13)
    hand = ActionLayout(dim=5, position=(0,), extra={"fingers": (1, 2, 3)}, ignored=(4,))
    assert list(hand.groups) == ["position", "fingers"]
    assert ActionLayout.from_dict(hand.to_dict()) == hand


@pytest.mark.parametrize(
    ("kwargs", "msg"),
    [
        ({"dim": 3, "position": (0, 0, 1)}, "both"),
        ({"dim": 3, "position": (0, 1, 3)}, "out of range"),
        ({"dim": 4, "position": (0, 1, 2)}, "belong to no group"),
        ({"dim": 2, "ignored": (0, 1)}, "at least one group"),
        ({"dim": 2, "position": (0,), "extra": {"gripper": (1,)}}, "invalid group name"),
        ({"dim": 0}, "positive"),
    ],
)
def test_layout_validation(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        ActionLayout(**kwargs)


# --- B-spline consistency encoding --------------------------------------------------------------------------
@pytest.mark.parametrize("knots", ["uniform", "averaged"])
@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_bspline_partition_of_unity(degree, knots):
    b = basis_matrix(37, 9, degree, knots)
    np.testing.assert_allclose(b.sum(1), 1.0, atol=1e-12)
    assert (b >= -1e-15).all()


@pytest.mark.parametrize("knots", ["uniform", "averaged"])
@pytest.mark.parametrize("degree", [1, 2, 3, 4])
@pytest.mark.parametrize("num_steps", [7, 30, 64])
def test_bspline_fits_polynomials_up_to_degree_exactly(degree, num_steps, knots):
    t = torch.linspace(0, 1, num_steps, dtype=torch.float64)
    coeffs = torch.tensor([0.3, -1.2, 2.0, -0.7, 0.4], dtype=torch.float64)[: degree + 1]
    y = sum(c * t**k for k, c in enumerate(coeffs))[None, :, None].repeat(2, 1, 3)
    exact = BSpline(num_ctrl=7, degree=degree, ridge=0.0, knots=knots)
    ctrl = exact.fit(y)
    assert ctrl.shape == (2, 3, 7)
    assert (exact.evaluate(ctrl, num_steps) - y).abs().max() < 1e-9
    # Other horizons: the same curve sampled more finely / coarsely.
    for h in (5, 2 * num_steps + 1):
        th = torch.linspace(0, 1, h, dtype=torch.float64)
        yh = sum(c * th**k for k, c in enumerate(coeffs))
        assert (exact.evaluate(ctrl, h)[0, :, 0] - yh).abs().max() < 1e-9
    # The default ridge λ=1e-3 only shrinks slightly.
    ridge = BSpline(7, degree)
    assert (ridge.evaluate(ridge.fit(y), num_steps) - y).abs().max() < 5e-3


def test_bspline_degree0_fits_piecewise_constant():
    y = torch.tensor([[-1.0] * 10 + [1.0] * 10])[:, :, None]  # gripper closes at the middle
    s = BSpline(num_ctrl=4, degree=0, ridge=0.0)
    np.testing.assert_allclose(s.evaluate(s.fit(y), 20), y, atol=1e-12)


def test_bspline_any_length_and_device_dtype():
    s = BSpline(8, 3)
    for t in (2, 3, 8, 30, 101):
        ctrl = s.fit(torch.randn(4, t, 7))
        assert ctrl.shape == (4, 7, 8) and ctrl.dtype == torch.float32
    with pytest.raises(ValueError, match="at least 4 control points"):
        BSpline(3, 3)
    with pytest.raises(ValueError, match="ridge > 0"):
        BSpline(8, 3, ridge=0.0).fit(torch.randn(1, 5, 1))


# --- Normalization ------------------------------------------------------------------------------------------
def test_streaming_stats_match_batch(panda_episodes):
    all_steps = np.concatenate(panda_episodes).astype(np.float64)
    st = compute_norm_stats(panda_episodes, dim=7)
    assert st.count == len(all_steps)
    np.testing.assert_allclose(st.mean, all_steps.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st.std, all_steps.std(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st.q01, np.percentile(all_steps, 1, axis=0), atol=1e-6)
    np.testing.assert_allclose(st.q99, np.percentile(all_steps, 99, axis=0), atol=1e-6)
    # 1st -> -1, 99th -> +1, and no clipping: about 2% of the values fall outside.
    n = st.normalize(all_steps.astype(np.float32))
    np.testing.assert_allclose(st.normalize(st.q01.astype(np.float32)[None])[0, :6], -1, atol=1e-5)
    assert n.max() > 1.0 and n.min() < -1.0
    assert 0.005 < st.outside_fraction(all_steps) < 0.03
    np.testing.assert_allclose(st.denormalize(n), all_steps, atol=1e-5)
    assert NormStats.from_dict(st.to_dict()).to_dict() == st.to_dict()


def test_reservoir_percentiles_close_when_subsampled(panda_episodes):
    all_steps = np.concatenate(panda_episodes)
    rs = RunningStats(7, reservoir_size=2500, seed=0)
    for ep in panda_episodes:
        rs.update(ep)
    st = rs.finalize()
    exact = np.percentile(all_steps, [1, 99], axis=0)
    spread = exact[1] - exact[0]
    assert (np.abs(st.q01 - exact[0]) / spread).max() < 0.05


def test_constant_dof_is_shifted_not_blown_up():
    st = compute_norm_stats([np.tile(np.array([0.0, 3.0], np.float32), (50, 1))], dim=2)
    np.testing.assert_allclose(st.normalize(np.array([[0.5, 3.5]], np.float32)), [[0.5, 0.5]])
    with pytest.raises(ValueError, match="non-finite"):
        RunningStats(2).update(np.array([[np.nan, 0.0]]))


def test_bspline_degree0_short_chunks_go_through_the_grid():
    """T < N steps: resampled onto the N-step grid, so every segment holds a step and T comes back exactly."""
    s, plain = BSpline(30, 0, ridge=0.0, resample_short=True), BSpline(30, 0)
    rng = np.random.default_rng(0)
    for t in (2, 3, 7, 10, 15, 29):
        y = torch.from_numpy(np.sign(rng.standard_normal((4, t, 2))))
        ctrl = s.fit(y)
        assert (ctrl.abs() == 1).all()  # no empty segment left at 0
        np.testing.assert_array_equal(s.evaluate(ctrl, t), y)
        assert (plain.fit(y) == 0).any()  # the plain ridge fit leaves empty segments at 0
    y = torch.from_numpy(np.sign(rng.standard_normal((2, 45, 1))))
    np.testing.assert_array_equal(s.fit(y), BSpline(30, 0, ridge=0.0).fit(y))  # T >= N: the plain fit
    assert not BSpline(8, 3, resample_short=True).resample_short  # only a piecewise-constant spline resamples


def test_averaged_knots_keep_an_interpolating_spline_well_conditioned():
    """N = T (the default's spline): with uniform knots the samples drift against the knots and an alternating
    control-point pattern all but vanishes from them (smallest eigenvalue of BᵀB 3.6e-5 at T = 30, ~1e-14 at 100);
    knot averaging keeps it at ~7e-2 at every T, so a 100-step chunk of noise is interpolated through the default's
    1e-6 ridge, where the uniform spline's fit leaves a floor."""
    from omnisat_train.tokenizer.bspline import clamped_knots

    n = 12  # cubic, averaged: the interior knots are the parameters but the second and second to last (not-a-knot)
    np.testing.assert_allclose(clamped_knots(n, 3, "averaged")[4:-4], np.linspace(0, 1, n)[2:-2], atol=1e-15)
    np.testing.assert_array_equal(clamped_knots(n, 0, "averaged"), clamped_knots(n, 0))  # a step function: uniform
    np.testing.assert_allclose(clamped_knots(n, 1, "averaged"), clamped_knots(n, 1), atol=1e-15)
    for t in (10, 30, 50, 100):
        lam = {k: np.linalg.eigvalsh(basis_matrix(t, t, 3, k).T @ basis_matrix(t, t, 3, k))[0] for k in ("uniform", "averaged")}
        assert lam["averaged"] > 0.05, (t, lam)
    assert lam["uniform"] < 1e-12, lam  # T = 100
    y = torch.from_numpy(np.random.default_rng(0).standard_normal((4, 100, 2)))
    for knots, tol in (("averaged", 1e-4), ("uniform", None)):
        s = BSpline(100, 3, ridge=1e-6, knots=knots)
        err = float((s.evaluate(s.fit(y), 100) - y).abs().mean())
        assert err < tol if tol else err > 1e-2, (knots, err)
    with pytest.raises(ValueError, match="knot placement"):
        BSpline(8, 3, knots="chebyshev")


def test_bspline_smooth_short_passes_through_the_steps_and_bends_least(panda_chunks):
    """T < N steps of a cubic spline: the bending-penalized fit still passes through every step (normalized robosuite
    chunks of 5-25 of 30 steps), and its control points bend far less than the free (tiny-ridge) fit's."""
    y = (panda_chunks - panda_chunks.mean((0, 1))) / panda_chunks.std((0, 1))
    smooth, free = BSpline(30, 3, ridge=1e-6, smooth_short=True), BSpline(30, 3, ridge=1e-6)
    for t in (5, 10, 20, 25):
        part = torch.from_numpy(y[:, :t].astype(np.float32))
        c_s, c_f = smooth.fit(part), free.fit(part)
        assert (smooth.evaluate(c_s, t) - part).abs().mean() < 1e-3
        bend = lambda c: float((c[..., 2:] - 2 * c[..., 1:-1] + c[..., :-2]).pow(2).sum())  # noqa: E731
        assert bend(c_s) < 0.5 * bend(c_f), t
    full = torch.from_numpy(y.astype(np.float32))
    np.testing.assert_array_equal(smooth.fit(full), free.fit(full))  # T >= N: the plain ridge fit
    assert not BSpline(8, 0, smooth_short=True).smooth_short  # a step function resamples instead
