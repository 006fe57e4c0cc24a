"""The entropy bound's model: held-out cross-entropy per stream position, and matched-error interpolation."""

from __future__ import annotations

import numpy as np

from benchmarks.tokenizers.entropy_bound import _at, cross_entropy_bits


def test_cross_entropy_of_known_sources():
    rng = np.random.default_rng(0)
    uniform = rng.integers(0, 4, size=(20_000, 3))  # three positions, 2 bits each
    assert abs(cross_entropy_bits(uniform[:10_000], uniform[10_000:], context=False) - 6.0) < 0.01
    constant = np.zeros((1000, 5), np.int64)
    constant[:, 2] = 7  # one symbol per position: nearly free (add-1/2 smoothing leaves a little)
    assert cross_entropy_bits(constant, constant, context=False) < 5 * 0.01
    # Runs: position 1 copies position 0. Alone each costs 1 bit; the previous-symbol context makes it free.
    a = rng.integers(0, 2, size=(20_000, 1))
    runs = np.concatenate([a, a], axis=1)
    assert abs(cross_entropy_bits(runs[:10_000], runs[10_000:], context=False) - 2.0) < 0.01
    assert abs(cross_entropy_bits(runs[:10_000], runs[10_000:], context=True) - 1.0) < 0.01


def test_matched_error_interpolates_the_front_log_log_inside_its_range_only():
    pts = [(1e-2, 40.0), (4e-2, 10.0)]
    assert abs(_at(pts, 2e-2) - 20.0) < 1e-9  # a power law through both points
    assert _at(pts, 5e-3) is None and _at(pts, 5e-2) is None
    # A dominated point (more tokens at a higher error) is not on the front and does not bend the line.
    assert abs(_at([*pts, (1.2e-2, 50.0)], 2e-2) - 20.0) < 1e-9
