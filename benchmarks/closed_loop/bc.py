"""The calibration baseline: an MLP behaviour-cloning policy on the same observations and chunks.

Input: the state (normalized by the train split's mean / std), the instruction as a one-hot over the training
instructions (the token policies read it too; without it one network averages the tasks, whose states look
alike: measured 0.34 / 0.88 / 0.00 on reach / push / pick-place), and the camera frame average-pooled to 16x16
RGB; output: the whole ``T x 4`` chunk, trained with MSE. It runs through the same closed loop (``infer_batch``) as
the token policies, so the comparison is the policy class, not the harness.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from omnisat_train.policy import PolicyOutput


@dataclass
class _IO:
    camera_views: tuple[str, ...]
    state_dim: int


def _pool(images: np.ndarray) -> np.ndarray:
    """``[N, H, W, 3]`` uint8 -> ``[N, 768]`` float in [0, 1] (16x16 average pool)."""
    x = torch.as_tensor(images).permute(0, 3, 1, 2).float() / 255.0
    return nn.functional.adaptive_avg_pool2d(x, 16).flatten(1).numpy()


class BCPolicy:
    def __init__(self, episodes: list[Any], *, horizon: int, stride: int, view: str, embodiment: str,
                 use_images: bool = True, hidden: int = 512, epochs: int = 60, seed: int = 0) -> None:  # fmt: skip
        torch.manual_seed(seed)
        self.horizon, self.view, self.use_images = horizon, view, use_images
        self.embodiments = {embodiment: _IO((view,) if use_images else (), episodes[0].state.shape[1])}
        self.instructions = sorted({ep.instruction or "" for ep in episodes})
        xs, ys = [], []
        for ep in episodes:
            for t in range(0, len(ep) - horizon + 1, stride):
                xs.append((ep.state[t], ep.frames[t, 0] if use_images else None, ep.instruction or ""))
                ys.append(ep.actions[t : t + horizon].reshape(-1))
        state = np.stack([x[0] for x in xs])
        self.mu, self.sd = state.mean(0), state.std(0) + 1e-6
        feats = self._features(state, np.stack([x[1] for x in xs]) if use_images else None, [x[2] for x in xs])
        y = torch.as_tensor(np.stack(ys))
        x = torch.as_tensor(feats)
        self.net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, y.shape[1]))  # fmt: skip
        opt = torch.optim.AdamW(self.net.parameters(), lr=1e-3, weight_decay=1e-4)
        t0 = time.perf_counter()
        for _ in range(epochs):
            perm = torch.randperm(len(x))
            for i in range(0, len(x), 256):
                b = perm[i : i + 256]
                loss = nn.functional.mse_loss(self.net(x[b]), y[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.train_seconds = time.perf_counter() - t0
        self.final_loss = loss.item()
        self.net.eval()

    def _features(self, state: np.ndarray, images: np.ndarray | None, instructions: list[str]) -> np.ndarray:
        unknown = sorted(set(instructions) - set(self.instructions))
        if unknown:
            raise ValueError(f"instructions {unknown} were not in the training data ({self.instructions})")
        task = np.eye(len(self.instructions))[[self.instructions.index(i) for i in instructions]]
        s = (state - self.mu) / self.sd
        parts = [s, task] if images is None else [s, task, _pool(images)]
        return np.concatenate(parts, axis=1).astype(np.float32)

    @torch.no_grad()
    def infer_batch(self, observations: list[dict[str, Any]]) -> list[PolicyOutput]:
        t0 = time.perf_counter()
        state = np.stack([o["state"] for o in observations])
        images = np.stack([o["images"][self.view] for o in observations]) if self.use_images else None
        feats = self._features(state, images, [o["instruction"] for o in observations])
        out = self.net(torch.as_tensor(feats)).numpy().reshape(len(observations), self.horizon, -1)
        dt = (time.perf_counter() - t0) / len(observations)
        # A chunk is not a token packet: always valid, 0 tokens; latency is the per-observation share of the call.
        return [PolicyOutput(actions=a, valid=True, num_tokens=0, latency_s=dt) for a in out]
