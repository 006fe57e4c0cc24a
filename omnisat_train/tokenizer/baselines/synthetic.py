"""A synthetic calibration set on which the reference FAST processor (``UniversalActionProcessor``, fit on the
train chunks, evaluated on the test chunks; CPU, seed 0) measured 19.5 tokens per 30x7 chunk at scale 10 / vocab
2048, MAE 1.03e-2 in normalized units.

The set: 500 episodes x 300 steps at 15 Hz; DoFs 0-5 each a sum of 3 low-frequency sinusoids plus drift plus noise
of 1e-3; DoF 6 a 0/1 gripper with 1-3 switches, each a 3-step ramp; per-DoF 1st/99th percentiles of the train split
mapped to [-1, 1] and clipped; chunks T=30 with stride 5 (22,000 train chunks from 400 episodes, 5,500 test chunks
from 100). The measurement does not record the frequency / amplitude / drift distributions; the ones below were
chosen so that FAST's *rounding* error (which does not depend on BPE) matches the reference's measured MAE at every
scale (5 / 10 / 20 / 50 / 100: 1.85e-2 / 1.03e-2 / 6.1e-3 / 2.8e-3 / 1.7e-3), which pins the coefficient spectrum.
"""

from __future__ import annotations

import numpy as np

FPS = 15.0
STEPS = 300
#: Upper end of the sinusoid frequencies (Hz), tuned as described above.
FMAX_HZ = 0.25


def synthetic_episodes(num_episodes: int = 500, seed: int = 0) -> list[np.ndarray]:
    """``num_episodes`` arrays ``[300, 7]`` float32 (raw, not normalized)."""
    rng = np.random.default_rng(seed)
    t = np.arange(STEPS) / FPS
    out = []
    for _ in range(num_episodes):
        ep = np.empty((STEPS, 7))
        for d in range(6):
            f = rng.uniform(0.05, FMAX_HZ, size=3)
            amp = rng.uniform(0.2, 1.0, size=3)
            phase = rng.uniform(0, 2 * np.pi, size=3)
            drift = rng.normal(0, 0.05)  # units / s
            ep[:, d] = (amp[:, None] * np.sin(2 * np.pi * f[:, None] * t + phase[:, None])).sum(0)
            ep[:, d] += drift * t + rng.normal(0, 1e-3, size=STEPS)
        switches = np.sort(rng.choice(np.arange(10, STEPS - 10), size=rng.integers(1, 4), replace=False))
        g = np.zeros(STEPS)
        state = float(rng.integers(0, 2))
        g[:] = state
        for s in switches:
            new = 1.0 - state
            g[s:] = new
            g[s : s + 3] = state + (new - state) * np.arange(1, 4) / 3  # 3-step ramp
            state = new
        ep[:, 6] = g
        out.append(ep.astype(np.float32))
    return out


def normalize_clipped(train: list[np.ndarray], episodes: list[np.ndarray]) -> list[np.ndarray]:
    """The calibration set's normalization: train 1st/99th percentiles -> [-1, 1], then clipped (as the reference
    run did)."""
    steps = np.concatenate(train)
    q01, q99 = np.percentile(steps, [1, 99], axis=0)
    half = np.maximum((q99 - q01) / 2, 1e-6)
    return [np.clip((e - (q01 + q99) / 2) / half, -1, 1).astype(np.float32) for e in episodes]


def synthetic_split(seed: int = 0, num_episodes: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """``(train [22000, 30, 7], test [5500, 30, 7])`` normalized chunks, stride 5, split 400 / 100 episodes."""
    eps = synthetic_episodes(num_episodes, seed)
    n_train = num_episodes * 4 // 5
    norm = normalize_clipped(eps[:n_train], eps)
    idx = np.arange(0, STEPS - 30 + 1, 5)[:, None] + np.arange(30)[None, :]
    chunks = np.stack([e[idx] for e in norm])  # [E, 55, 30, 7]
    return chunks[:n_train].reshape(-1, 30, 7), chunks[n_train:].reshape(-1, 30, 7)
