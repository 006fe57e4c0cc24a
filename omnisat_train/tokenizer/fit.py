"""Fitting an OmniSAT tokenizer: streaming stats, on-the-fly chunk sampling, RVQ training, BPE, fit report.

Episodes are stored once, normalized, in one contiguous float32 buffer per dataset (DROID: ~20M steps x 7 DoF
= 0.56 GB); chunks are gathered from it by index arithmetic at each step, never materialized as a chunk tensor.

The entry point is :meth:`OmniSATTokenizer.fit <omnisat_train.tokenizer.omnisat.OmniSATTokenizer.fit>` (or
:func:`omnisat_train.tokenizer.registry.fit_action_tokenizer`). This module never imports ``omnisat.py``, which
imports it: the tokenizer class to build is passed in, and the fitting below only calls its methods.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from tqdm.auto import tqdm

from .bpe import CodeBPE
from .config import OmniSATConfig
from .layout import ActionLayout
from .normalize import NormStats, RunningStats
from .place_coder import PlaceDictionary
from .rvq import ResidualVQ
from .threads import one_blas_thread

#: Floor of an epoch budget in EMA steps: a small dataset (robosuite: 7k windows, one step per epoch at batch
#: 8192) still gets enough updates for the codebooks to settle after the k-means init.
MIN_EPOCH_STEPS = 50

#: Chunks used per embodiment for the train/val numbers of the fit report.
REPORT_CHUNKS = 20_000

#: The quantizer that learns from the EMA steps (a KLT is fitted once, from the init sample).
_TRAINED = ResidualVQ

Tok = TypeVar("Tok")
"""The tokenizer being fitted (an ``OmniSATTokenizer``)."""


@dataclass
class EmbodimentData:
    """One named dataset for fitting: episodes ``[T_i, D]`` (list or iterable) in original units + its layout."""

    name: str
    episodes: Iterable[np.ndarray]
    layout: ActionLayout


class ChunkSampler:
    """Windows of T consecutive steps from a set of episodes (one contiguous buffer + offsets)."""

    def __init__(self, episodes: Sequence[np.ndarray]) -> None:
        self.lengths = np.array([len(e) for e in episodes], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.buffer = (
            np.concatenate(episodes).astype(np.float32) if episodes else np.zeros((0, 0), np.float32)
        )

    def num_windows(self, t: int, stride: int = 1) -> int:
        return int(np.maximum(0, (self.lengths - t) // stride + 1).sum())

    def sample(self, n: int, t: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` windows of length ``t``, uniform over all valid (episode, start) pairs."""
        starts_per_ep = np.maximum(0, self.lengths - t + 1)
        cum = np.cumsum(starts_per_ep)
        if cum[-1] == 0:
            raise ValueError(f"no episode has >= {t} steps")
        u = rng.integers(0, cum[-1], size=n)
        ep = np.searchsorted(cum, u, side="right")
        start = u - (cum[ep] - starts_per_ep[ep])
        return self.buffer[(self.offsets[ep] + start)[:, None] + np.arange(t)[None]]

    def windows(self, t: int, stride: int, limit: int | None = None) -> np.ndarray:
        """All windows at a fixed stride (deterministic), at most ``limit`` evenly spread ones."""
        idx = [
            o + s
            for o, n in zip(self.offsets, self.lengths, strict=True)
            for s in range(0, int(n) - t + 1, stride)
        ]
        idx = np.array(idx, dtype=np.int64)
        if limit is not None and len(idx) > limit:
            idx = idx[np.linspace(0, len(idx) - 1, limit).astype(np.int64)]
        return (
            self.buffer[idx[:, None] + np.arange(t)[None]]
            if len(idx)
            else np.zeros((0, t, self.buffer.shape[1]), np.float32)
        )


def _load_dataset(d: EmbodimentData) -> list[np.ndarray]:
    """Materialize and validate every episode (raises before any training happens)."""
    out = []
    for i, ep in enumerate(d.episodes):
        ep = ep.detach().cpu().numpy() if isinstance(ep, torch.Tensor) else np.asarray(ep)
        where = f"dataset {d.name!r}, episode {i}"
        if not np.issubdtype(ep.dtype, np.floating):
            raise ValueError(f"{where}: dtype {ep.dtype} is not floating point")
        if ep.ndim != 2 or ep.shape[1] != d.layout.dim:
            raise ValueError(f"{where}: shape {ep.shape}, the layout expects [T, {d.layout.dim}]")
        if len(ep) < 2:
            raise ValueError(f"{where}: T={len(ep)} steps; at least 2 are needed")
        if not np.isfinite(ep).all():
            bad = np.argwhere(~np.isfinite(ep))[0]
            raise ValueError(f"{where}: non-finite value at step {bad[0]}, dim {bad[1]}")
        out.append(ep.astype(np.float32))
    if not out:
        raise ValueError(f"dataset {d.name!r}: no episodes")
    return out


def _split(n: int, frac: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    perm = rng.permutation(n)
    if n < 2 or frac <= 0:
        return np.sort(perm), perm[:0]
    n_val = min(max(round(frac * n), 1), n - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _group_items(tok: Any, batch: dict[str, torch.Tensor]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per group: control points ``[M, N]`` and the normalized trajectories ``[M, T]`` they were fitted to."""
    ctrl, traj = defaultdict(list), defaultdict(list)
    for name, x in batch.items():
        for g, c in tok.control_points(x, name).items():
            dims = list(tok.layouts[name].groups[g])
            ctrl[g].append(c.reshape(-1, c.shape[-1]))
            traj[g].append(x[:, :, dims].permute(0, 2, 1).reshape(-1, x.shape[1]))
    return {g: (torch.cat(ctrl[g]), torch.cat(traj[g])) for g in ctrl}


def _step_losses(
    tok: Any, batch: dict[str, torch.Tensor], cfg: OmniSATConfig, with_dropped: bool = True
) -> dict[str, torch.Tensor]:
    """L_recon + λ1·L_com + λ2·L_drop, averaged over groups; L_recon/L_drop include the trajectory term.

    ``with_dropped=False`` skips the layer-dropout path (L_drop then equals L_recon): with the identity encoder
    nothing learns from it, so fitting computes it on logging steps only.
    """
    terms = defaultdict(list)
    for g, (ctrl, traj) in _group_items(tok, batch).items():
        spline = tok.splines[g]
        out = tok.quantizers[g](tok.encoders[g](ctrl), with_dropped=with_dropped)
        ctrl_hat, ctrl_drop = tok.decoders[g](out["quantized"]), tok.decoders[g](out["dropped"])
        t = traj.shape[1]
        traj_hat = spline.evaluate(ctrl_hat[:, None], t)[:, :, 0]
        traj_drop = spline.evaluate(ctrl_drop[:, None], t)[:, :, 0]
        rec = torch.mean((ctrl_hat - ctrl) ** 2) + torch.mean((traj_hat - traj) ** 2)
        drop = torch.mean((ctrl_drop - ctrl) ** 2) + torch.mean((traj_drop - traj) ** 2)
        terms["recon"].append(rec)
        terms["commit"].append(out["commit_loss"])
        terms["drop"].append(drop)
    mean = {k: torch.stack(v).mean() for k, v in terms.items()}
    mean["loss"] = mean["recon"] + cfg.commitment_weight * mean["commit"] + cfg.drop_weight * mean["drop"]
    return mean


def _draw(
    samplers: dict[str, ChunkSampler], weights: dict[str, float], n: int, t: int, rng, device
) -> dict[str, torch.Tensor]:
    names = [k for k in samplers if samplers[k].num_windows(t) > 0]
    if not names:
        raise ValueError(f"no episode of any dataset has >= {t} steps; lower chunk_len")
    w = np.array([weights[k] for k in names])
    counts = rng.multinomial(n, w / w.sum())
    return {
        k: torch.from_numpy(samplers[k].sample(int(c), t, rng)).to(device)
        for k, c in zip(names, counts, strict=True)
        if c
    }


@one_blas_thread()
def fit_tokenizer(
    datasets: Sequence[EmbodimentData],
    cfg: OmniSATConfig,
    build: Callable[[OmniSATConfig, dict[str, ActionLayout], dict[str, NormStats]], Tok],
    progress: bool = True,
) -> Tok:
    """Fit one tokenizer on every dataset jointly; ``build(config, layouts, stats)`` makes the untrained one."""
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise ValueError(f"fit: embodiment names must be unique, got {names}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    # 1. Validate everything, split by episode, compute stats on the train split.
    raw = {d.name: _load_dataset(d) for d in datasets}
    layouts = {d.name: d.layout for d in datasets}
    splits, stats = {}, {}
    for name, eps in raw.items():
        train_idx, val_idx = _split(len(eps), cfg.val_fraction, rng)
        splits[name] = (train_idx, val_idx)
        rs = RunningStats(layouts[name].dim, seed=cfg.seed)
        for i in train_idx:
            rs.update(eps[i])
        stats[name] = rs.finalize()
    with torch.random.fork_rng(devices=[]):  # a learned encoder's init is part of the seeded fit
        torch.manual_seed(cfg.seed)
        tok = build(cfg, layouts, stats).to(cfg.device)
    if cfg.coder == "bpe" and cfg.bpe_vocab_size is not None and cfg.bpe_vocab_size < tok.alphabet_size:
        raise ValueError(
            f"BPE vocab_size={cfg.bpe_vocab_size} is smaller than the base alphabet ({tok.alphabet_size} symbols); "
            "raise bpe_vocab_size or use symbol_map='group'"
        )
    norm = {n: [stats[n].normalize(raw[n][i]) for i in splits[n][0]] for n in names}
    train = {n: ChunkSampler(norm[n]) for n in names}
    val = {n: ChunkSampler([stats[n].normalize(raw[n][i]) for i in splits[n][1]]) for n in names}
    lens = (cfg.chunk_len, *cfg.extra_chunk_lens)
    weights = {n: float(max(train[n].num_windows(cfg.chunk_len), 1)) for n in names}
    if all(train[n].num_windows(cfg.chunk_len) == 0 for n in names):
        raise ValueError(f"fit: no training episode has >= chunk_len={cfg.chunk_len} steps")

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        # 2. Residual k-means init of every codebook.
        init = _draw(train, weights, cfg.kmeans_init_chunks, cfg.chunk_len, rng, cfg.device)
        items = _group_items(tok, init)
        batch_share = cfg.batch_size / cfg.kmeans_init_chunks
        with torch.no_grad():
            for g, (ctrl, _) in items.items():
                z = tok.encoders[g](ctrl)
                if isinstance(tok.quantizers[g], _TRAINED):
                    tok.quantizers[g].kmeans_init(
                        z, cfg.kmeans_iters, batch_items=max(1, int(len(z) * batch_share))
                    )
                else:  # the KLT: mean and components of the sampled control points
                    tok.quantizers[g].fit(z)

        # 3. EMA codebook updates (+ AdamW on the encoder/decoder when learned).
        steps, epochs, windows = fit_budget(cfg, sum(s.num_windows(cfg.chunk_len) for s in train.values()))
        if not any(isinstance(q, _TRAINED) for q in tok.quantizers.values()) and not opt_params(tok):
            steps = 0  # nothing learns from steps: scalar (KLT) quantizers with the identity encoder
        params = opt_params(tok)
        opt = (
            torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
            if params
            else None
        )
        tok.modules.train()
        history = []
        # disable=None: off when stderr is not a terminal (logs, CI); the bar shows the ETA of the step budget.
        bar = tqdm(range(steps), desc="fit OmniSAT", disable=None if progress else True, dynamic_ncols=True)
        for step in bar:
            t = lens[step % len(lens)]
            log_step = step % 10 == 0 or step == steps - 1
            batch = _draw(train, weights, cfg.batch_size, t, rng, cfg.device)
            losses = _step_losses(tok, batch, cfg, with_dropped=opt is not None or log_step)
            if opt is not None:
                opt.zero_grad(set_to_none=True)
                losses["loss"].backward()
                opt.step()
            if log_step:
                rec = {k: float(v.detach()) for k, v in losses.items()}
                history.append({"step": step, **rec})
                bar.set_postfix(loss=f"{rec['loss']:.2e}")
        tok.modules.eval()

        # 4. BPE over the code streams of training chunks.
        n_bpe = {
            n: int(c)
            for n, c in zip(
                names,
                rng.multinomial(
                    cfg.bpe_train_chunks, np.array([weights[n] for n in names]) / sum(weights.values())
                ),
                strict=True,
            )
        }
        streams = {}
        for n in names:
            if n_bpe[n] and train[n].num_windows(cfg.chunk_len):
                chunks = train[n].sample(n_bpe[n], cfg.chunk_len, rng)
                streams[n] = tok._codes(torch.from_numpy(chunks).to(tok.device), n)
        if cfg.coder == "place":  # one dictionary per embodiment: its stream's places
            tok.place = {}
            for n in names:
                stream = tok._streams[n]
                sym, place = stream.symbols_and_places(streams.get(n, np.zeros((0, stream.length), np.int64)))
                tok.place[n] = PlaceDictionary.fit(sym, place, stream.next_place(tok.alphabet_size), cfg.bpe_vocab_size)
        else:
            symbols = [tok.codes_to_symbols(c, n) for n, c in streams.items()]
            tok.bpe = CodeBPE.train(symbols, tok.alphabet_size, cfg.bpe_vocab_size, cfg.bpe_min_frequency)

    # 5. The fit report: held-out numbers per embodiment, codebook usage, timings.
    budget = {"steps": steps, "epochs": round(steps * cfg.batch_size / max(windows, 1), 3), "fit_windows": windows,
              "budget": "steps" if cfg.steps is not None else f"{epochs:g} epochs, at least {MIN_EPOCH_STEPS} steps"}
    tok.fit_report = _report(tok, raw, splits, train, val, cfg, budget, history, time.perf_counter() - t0)
    return tok


def fit_budget(cfg: OmniSATConfig, windows: int) -> tuple[int, float, int]:
    """``(steps, epochs asked, windows)``: ``cfg.steps`` when set, else ``cfg.epochs`` passes over the ``windows``
    stride-1 training windows at ``cfg.batch_size`` per step, at least :data:`MIN_EPOCH_STEPS`."""
    if cfg.steps is not None:
        return cfg.steps, cfg.steps * cfg.batch_size / max(windows, 1), windows
    return max(MIN_EPOCH_STEPS, math.ceil(cfg.epochs * windows / cfg.batch_size)), cfg.epochs, windows


def opt_params(tok: Any) -> list[torch.nn.Parameter]:
    """The parameters AdamW trains (learned encoders / decoders; none with the identity encoder)."""
    return [p for m in (tok.encoders, tok.decoders) for p in m.parameters()]


def _report(tok, raw, splits, train, val, cfg, budget, history, seconds) -> dict[str, Any]:
    t = cfg.chunk_len
    report: dict[str, Any] = {
        "fit_seconds": round(seconds, 2),
        **budget,
        "loss_history": history,
        "embodiments": {},
    }
    for name in tok.embodiments:
        st = tok.stats[name]
        entry: dict[str, Any] = {
            "train_episodes": len(splits[name][0]),
            "val_episodes": len(splits[name][1]),
            "train_outside_fraction": float(
                np.mean([st.outside_fraction(raw[name][i]) for i in splits[name][0]])
            ),
        }
        for split, sampler in (("train", train[name]), ("val", val[name])):
            if sampler.num_windows(t) == 0:
                continue
            chunks = st.denormalize(sampler.windows(t, max(1, t // 2), REPORT_CHUNKS))
            entry[split] = tok.evaluate(chunks, name)
            if split == "train":
                entry["codebook_usage"] = tok.codebook_usage(chunks, name)
        if "val" not in entry:
            entry["note"] = "no held-out episode long enough for a validation chunk"
        report["embodiments"][name] = entry
    return report
