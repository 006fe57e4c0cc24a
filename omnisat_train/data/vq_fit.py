"""Fit a small Emu3 VQ-VAE (``transformers.Emu3VQVAE``) on camera frames, so image tokens carry information.

The smoke build's VQ model is random: its codes are noise. :func:`fit_vqvae` trains a small ``Emu3VQVAE`` on
``[N, H, W, 3]`` uint8 frames with the standard VQ-VAE objective (pixel MSE + ``beta`` x commitment) and an
EMA codebook: Emu3's quantizer is a bare nearest-code lookup with no loss of its own, so each code moves to
the moving average of the encodings assigned to it, and codes unused for a while are re-seeded from the
batch's encodings. Frames go through the model exactly as :class:`~omnisat_train.core.vision.VQImageEncoder`
feeds them (same normalization, the image repeated ``temporal_downsample_factor`` times, ``quant_conv``,
nearest code) and are decoded as ``Emu3VQVAE.decode`` does, so the fitted and the used paths are one
computation. The output is a plain ``save_pretrained`` folder (``load_tokenizers(..., vqvae=out_dir)`` loads
it) plus ``vq_fit_report.json``: held-out error against the random-init model of the same config and the mean
training frame, codebook usage, perplexity, file checksums and the VQ fingerprint (:func:`load_fitted_vqvae`
checks both).

Measurement (the defaults come from it): 2100 Meta-World v3 ``corner`` frames (64x64, scripted experts with
30% noisy actions on reach / push / pick-place), 210 held out, batch 16, lr 2e-3, one torch thread under
``nice`` on a shared 2-core CPU. Held-out PSNR vs the random-init model / the mean train frame:

- factor 8, 512 codes, 0.22M params, 6 epochs = 714 steps, 9.3 min (the default): 8x8 grid, 28.7 dB vs
  7.7 / 24.7 dB; all 512 codes used, perplexity 453. At 4 epochs 27.6 dB; with 1024 codes 26.9 dB (4 epochs).
- factor 4, 512 codes, 0.19M params, 4 epochs: 16x16 grid, 26.2 dB vs 7.4 / 24.7 dB; perplexity 384.

After 1 epoch both were below the mean frame (22.9 / 22.3 dB: the arm pose is in the codes, the static scene
still blurred), so give a few epochs. 8x8 grids are also 79 tokens per view instead of 279.

CLI: ``python -m omnisat_train.data.vq_fit --frames frames.npz --out DIR --epochs N`` (npz with ``frames``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from omnisat_train.atomic import atomic_directory, atomic_write_json
from omnisat_train.core.vision import VQImageEncoder
from omnisat_train.data.tokenization import vq_fingerprint

REPORT = "vq_fit_report.json"


def vq_fit_config(
    *,
    codebook_size: int = 512,
    spatial_factor: int = 8,
    embed_dim: int = 4,
    base_channels: int = 32,
    num_res_blocks: int = 0,
    top_multiplier: int = 1,
):
    """A small ``Emu3VQVAEConfig`` with every size set (the class defaults are the 8.5B model's VQ).

    ``spatial_factor`` (a power of two) sets the grid: 64x64 frames give 8x8 codes at 8, 16x16 at 4.
    Channels are multiples of 32 (Emu3 uses 32-group GroupNorm); ``embed_dim`` equals ``latent_channels``
    (Emu3's decoder concatenates the two along the batch axis); ``temporal_downsample_factor`` is 1: a still
    image is one frame, not a repeated clip, which halves the encoder's and decoder's work.
    """
    from transformers import Emu3VQVAEConfig

    levels = round(math.log2(spatial_factor))
    if spatial_factor < 2 or 2**levels != spatial_factor:
        raise ValueError(f"spatial_factor must be a power of two >= 2, got {spatial_factor}")
    if base_channels % 32 or base_channels <= 0:
        raise ValueError(
            f"base_channels must be a positive multiple of 32 (GroupNorm groups), got {base_channels}"
        )
    multiplier = [1] * levels + [top_multiplier]
    return Emu3VQVAEConfig(
        codebook_size=codebook_size, embed_dim=embed_dim, latent_channels=embed_dim, double_latent=False,
        in_channels=3, out_channels=3, temporal_downsample_factor=1, base_channels=base_channels,
        channel_multiplier=multiplier, num_res_blocks=num_res_blocks, attn_resolutions=[],
        hidden_size=base_channels * top_multiplier, num_attention_heads=1, attention_dropout=0.0,
    )  # fmt: skip


@dataclass
class VQFitReport:
    """What a fit did and how well the result reconstructs (pixel errors on the ``[0, 1]`` scale)."""

    steps: int
    epochs: float
    batch_size: int
    lr: float
    seed: int
    seconds: float
    frame_shape: list[int]
    grid_shape: list[int]
    num_train: int
    num_val: int
    codebook_size: int
    train_mse: float
    val_mse: float
    train_psnr: float
    val_psnr: float
    random_init_val_mse: float
    random_init_val_psnr: float
    mean_frame_val_mse: float
    mean_frame_val_psnr: float
    codebook_used: int
    """Distinct codes over the evaluated frames' grids (train subset and val)."""
    codebook_usage: float
    """``codebook_used / codebook_size``."""
    perplexity: float
    """``exp`` of the entropy of the evaluated frames' code histogram: the effective number of codes."""
    dead_code_restarts: int
    final_loss: float
    fingerprint: str = ""
    """:func:`~omnisat_train.data.tokenization.vq_fingerprint` of the saved model (same after loading)."""
    files: dict[str, str] = field(default_factory=dict)
    """sha256 of every saved model file."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def psnr(mse: float) -> float:
    """PSNR in dB of an MSE on ``[0, 1]`` pixels."""
    return float(10 * math.log10(1.0 / max(mse, 1e-12)))


def _check_frames(frames: Any, spatial_factor: int) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [N, H, W, 3] RGB, got shape {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (0-255), got {frames.dtype}")
    if len(frames) < 2:
        raise ValueError(f"need at least 2 frames (train + val), got {len(frames)}")
    h, w = frames.shape[1:3]
    if h % spatial_factor or w % spatial_factor:
        raise ValueError(f"frame size {h}x{w} is not a multiple of the VQ spatial factor {spatial_factor}")
    return frames


# ------------------------------------------------------------------------------------------ the model's paths
def _pixels(encoder: VQImageEncoder, frames: np.ndarray) -> torch.Tensor:
    """uint8 ``[B, H, W, 3]`` -> normalized ``[B, 3, H, W]``, as :meth:`VQImageEncoder.encode` does."""
    return (torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0 - encoder.mean) / encoder.std


def _latents(model: torch.nn.Module, px: torch.Tensor) -> torch.Tensor:
    """``Emu3VQVAE.encode`` up to the code lookup: ``[B, T', D, h, w]`` pre-quantization latents."""
    video = px.unsqueeze(1).repeat(1, model.config.temporal_downsample_factor, 1, 1, 1)
    hidden = model.encoder(video)
    return model.quant_conv(hidden.permute(0, 2, 1, 3, 4)).permute(0, 2, 1, 3, 4)


def _nearest(codebook: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Code index of each row of ``z`` with Emu3's distance (``Emu3VQVAEVectorQuantizer.forward``)."""
    d = z.pow(2).sum(1, keepdim=True) + codebook.pow(2).sum(1) - 2 * z @ codebook.t()
    return d.argmin(1)


def _decode(model: torch.nn.Module, quant: torch.Tensor) -> torch.Tensor:
    """``Emu3VQVAE.decode`` from latents ``[B, T', D, h, w]`` (gradients reach them): ``[B, T, 3, H, W]``."""
    b, t, _, h, w = quant.shape
    q = quant.permute(0, 2, 1, 3, 4)
    post = model.post_quant_conv(q)
    video = model.decoder(post.permute(0, 2, 1, 3, 4), q.permute(0, 2, 1, 3, 4))
    f = model.spatial_scale_factor
    return video.reshape(
        b, t * model.config.temporal_downsample_factor, model.config.out_channels, h * f, w * f
    )


@torch.no_grad()
def _evaluate(
    model: torch.nn.Module, frames: np.ndarray, batch_size: int
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-frame MSE on ``[0, 1]`` pixels through the used path (``VQImageEncoder.encode``, ``decode``)."""
    encoder = VQImageEncoder(model.eval(), batch_size=batch_size)
    errors, grids = [], []
    for i in range(0, len(frames), batch_size):
        chunk = frames[i : i + batch_size]
        g = encoder.encode(chunk)
        out = model.decode(torch.from_numpy(np.stack(g)).long())
        rec = (out * encoder.std + encoder.mean).clamp(0, 1)
        target = torch.from_numpy(chunk).permute(0, 3, 1, 2).float() / 255.0
        errors.append((rec - target).pow(2).mean(dim=(1, 2, 3)).numpy())
        grids.extend(g)
    return np.concatenate(errors), grids


class _EMACodebook:
    """EMA updates and dead-code restarts of ``model.quantize.embedding`` (Emu3 defines no VQ loss)."""

    def __init__(
        self, weight: torch.Tensor, decay: float, dead_threshold: float, gen: torch.Generator
    ) -> None:
        self.weight, self.decay, self.dead_threshold, self.gen = weight, decay, dead_threshold, gen
        k = weight.shape[0]
        self.cluster_size = torch.zeros(k)
        self.embed_sum = torch.zeros_like(weight)
        self.initialized = False
        self.restarts = 0

    def _sample(self, z: torch.Tensor, n: int) -> torch.Tensor:
        idx = torch.randint(len(z), (n,), generator=self.gen)
        return z[idx] + 1e-3 * z.std() * torch.randn(n, z.shape[1], generator=self.gen)

    @torch.no_grad()
    def update(self, z: torch.Tensor, idx: torch.Tensor) -> None:
        k = self.weight.shape[0]
        if not self.initialized:  # data-dependent init: codes start on the first batch's encodings
            self.weight.copy_(self._sample(z, k))
            self.embed_sum.copy_(self.weight)
            self.cluster_size.fill_(1.0)
            self.initialized = True
            return
        counts = torch.bincount(idx, minlength=k).float()
        sums = torch.zeros_like(self.embed_sum).index_add_(0, idx, z)
        self.cluster_size.mul_(self.decay).add_(counts, alpha=1 - self.decay)
        self.embed_sum.mul_(self.decay).add_(sums, alpha=1 - self.decay)
        n = self.cluster_size.sum()
        smoothed = (self.cluster_size + 1e-5) / (n + k * 1e-5) * n
        self.weight.copy_(self.embed_sum / smoothed[:, None])
        dead = torch.nonzero(self.cluster_size < self.dead_threshold).flatten()
        if len(dead):
            fresh = self._sample(z, len(dead))
            self.weight[dead] = fresh
            self.embed_sum[dead] = fresh
            self.cluster_size[dead] = 1.0
            self.restarts += len(dead)


@torch.no_grad()
def _recalibrate_batchnorm(model: torch.nn.Module, px: torch.Tensor, batch_size: int) -> None:
    """Recompute the temporal blocks' BatchNorm running stats with the final weights (cumulative average)."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    codebook = model.quantize.embedding.weight
    for i in range(0, len(px), batch_size):
        z = _latents(model, px[i : i + batch_size])
        b, t, d, h, w = z.shape
        flat = z.permute(0, 1, 3, 4, 2).reshape(-1, d)
        q = codebook[_nearest(codebook, flat)].view(b, t, h, w, d).permute(0, 1, 4, 2, 3)
        _decode(model, q)
    for m in norms:
        m.momentum = 0.1
    model.eval()


# ------------------------------------------------------------------------------------------------- fitting
def fit_vqvae(
    frames: np.ndarray,
    out_dir: str | os.PathLike,
    *,
    config: Any = None,
    epochs: float | None = None,
    steps: int | None = None,
    batch_size: int = 16,
    lr: float = 2e-3,
    seed: int = 0,
    val_fraction: float = 0.1,
    beta: float = 0.25,
    ema_decay: float = 0.95,
    dead_threshold: float = 0.5,
    num_threads: int | None = None,
    max_eval_frames: int = 512,
    progress: bool = True,
) -> VQFitReport:
    """Train an ``Emu3VQVAE`` on ``frames`` (``[N, H, W, 3]`` uint8) and save it atomically into ``out_dir``.

    Give ``epochs`` or ``steps`` (default: 6 epochs, as measured). A seeded ``val_fraction`` of the frames is
    held out; the train error and codebook statistics use ``max_eval_frames`` (shuffled) training frames and
    the held-out ones. ``num_threads`` sets torch's threads for the fit. Returns the report (also saved).
    """
    from tqdm.auto import tqdm
    from transformers import Emu3VQVAE

    config = config if config is not None else vq_fit_config()
    frames = _check_frames(frames, 2 ** (len(config.channel_multiplier) - 1))
    if epochs is not None and steps is not None:
        raise ValueError("give epochs or steps, not both")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(frames))
    n_val = min(len(frames) - 1, max(1, round(len(frames) * val_fraction)))
    val, train = frames[order[:n_val]], frames[order[n_val:]]
    per_epoch = math.ceil(len(train) / batch_size)
    total = int(steps) if steps is not None else max(1, round((6 if epochs is None else epochs) * per_epoch))
    if total < 1:
        raise ValueError(f"steps must be >= 1, got {total}")

    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    t0 = time.perf_counter()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = Emu3VQVAE(config)
            baseline_err, _ = _evaluate(model, val, batch_size)
            with torch.no_grad():  # Emu3's init makes outputs of std ~4 on [-1, 1] pixels: start near gray
                model.decoder.conv_out.weight.mul_(0.1)
                model.decoder.conv_out.bias.zero_()
            loss, restarts = _train(
                model, train, total, batch_size, lr, beta, ema_decay, dead_threshold, seed, progress, tqdm
            )
            px_train = _pixels(VQImageEncoder(model), train[:1024])
            _recalibrate_batchnorm(model, px_train, batch_size)
        train_err, train_grids = _evaluate(model, train[:max_eval_frames], batch_size)
        val_err, val_grids = _evaluate(model, val, batch_size)
    finally:
        torch.set_num_threads(old_threads)
    seconds = time.perf_counter() - t0

    mean_frame = train.astype(np.float64).mean(0) / 255.0
    mean_mse = float(((val / 255.0 - mean_frame) ** 2).mean())
    codes = np.concatenate([g.reshape(-1) for g in train_grids + val_grids])
    hist = np.bincount(codes, minlength=config.codebook_size) / len(codes)
    nz = hist[hist > 0]
    report = VQFitReport(
        steps=total, epochs=total / per_epoch, batch_size=batch_size, lr=lr, seed=seed,
        seconds=round(seconds, 2), frame_shape=list(frames.shape[1:]), grid_shape=list(train_grids[0].shape),
        num_train=len(train), num_val=len(val), codebook_size=int(config.codebook_size),
        train_mse=float(train_err.mean()), val_mse=float(val_err.mean()),
        train_psnr=psnr(float(train_err.mean())), val_psnr=psnr(float(val_err.mean())),
        random_init_val_mse=float(baseline_err.mean()), random_init_val_psnr=psnr(float(baseline_err.mean())),
        mean_frame_val_mse=mean_mse, mean_frame_val_psnr=psnr(mean_mse),
        codebook_used=len(nz), codebook_usage=len(nz) / config.codebook_size,
        perplexity=float(np.exp(-(nz * np.log(nz)).sum())), dead_code_restarts=restarts, final_loss=loss,
    )  # fmt: skip
    save_fitted_vqvae(model, out_dir, report)
    return report


def _train(
    model, train, total, batch_size, lr, beta, ema_decay, dead_threshold, seed, progress, tqdm
) -> tuple:
    """The optimization loop: Adam on the encoder/decoder (cosine decay), EMA on the codebook."""
    encoder = VQImageEncoder(model)
    weight = model.quantize.embedding.weight
    weight.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    warm = min(20, max(1, total // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * s / total)))
    )
    gen = torch.Generator().manual_seed(seed)
    ema = _EMACodebook(weight.data, ema_decay, dead_threshold, gen)
    rng = np.random.default_rng(seed + 1)
    model.train()
    order, pos, loss_value = rng.permutation(len(train)), 0, float("nan")
    bar = tqdm(range(total), desc="fit VQ-VAE", unit="step", disable=not progress)
    for step in bar:
        if pos + batch_size > len(order) and pos > 0:
            order, pos = rng.permutation(len(train)), 0
        batch = train[np.sort(order[pos : pos + batch_size])]
        pos += batch_size
        px = _pixels(encoder, batch)
        z = _latents(model, px)
        b, t, d, h, w = z.shape
        flat = z.permute(0, 1, 3, 4, 2).reshape(-1, d)
        idx = _nearest(weight, flat.detach())
        ema.update(flat.detach(), idx)
        if step == 0:
            idx = _nearest(weight, flat.detach())  # the codebook was just initialized from this batch
        q = weight[idx]
        commit = F.mse_loss(flat, q)
        q = flat + (q - flat).detach()  # straight-through estimator
        quant = q.view(b, t, h, w, d).permute(0, 1, 4, 2, 3)
        recon = _decode(model, quant)
        target = px.unsqueeze(1).expand_as(recon)
        rec_loss = F.mse_loss(recon, target)
        loss = rec_loss + beta * commit
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        loss_value = float(loss.detach())
        # rec_loss is on [-1, 1] pixels: /4 puts it on the [0, 1] scale of the report's PSNR.
        bar.set_postfix(
            loss=f"{loss_value:.4f}", psnr=f"{psnr(float(rec_loss.detach()) / 4):.1f}", refresh=False
        )
    bar.close()
    model.eval()
    return loss_value, ema.restarts


# --------------------------------------------------------------------------------------------- save / load
def _file_hashes(folder: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.iterdir())
        if p.is_file() and p.name != REPORT
    }


def save_fitted_vqvae(model: torch.nn.Module, out_dir: str | os.PathLike, report: VQFitReport) -> Path:
    """``save_pretrained`` + the report, atomically; a folder that does not load back to the same fingerprint
    is never published."""
    from transformers import Emu3VQVAE

    out = Path(out_dir)
    report.fingerprint = vq_fingerprint(VQImageEncoder(model.eval()))
    with atomic_directory(out) as tmp:
        model.save_pretrained(tmp)
        report.files = _file_hashes(tmp)
        loaded = vq_fingerprint(VQImageEncoder(Emu3VQVAE.from_pretrained(tmp).eval()))
        if loaded != report.fingerprint:
            raise RuntimeError(
                f"the saved VQ model fingerprints {loaded}, the fitted one {report.fingerprint}: not saved"
            )
        atomic_write_json(tmp / REPORT, report.to_dict())
    return out


def load_fitted_vqvae(path: str | os.PathLike, *, device: str = "cpu"):
    """Load a :func:`fit_vqvae` folder after checking its files' checksums and the model's fingerprint against
    ``vq_fit_report.json`` (a flipped byte in the weights loads silently otherwise)."""
    from transformers import Emu3VQVAE

    path = Path(path)
    report_path = path / REPORT
    if not report_path.is_file():
        raise FileNotFoundError(f"{path}: no {REPORT}; not a fit_vqvae output folder")
    try:
        report = json.loads(report_path.read_text())
        files, expected = dict(report["files"]), str(report["fingerprint"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{report_path}: unreadable report ({e})") from e
    for name, digest in files.items():
        f = path / name
        if not f.is_file():
            raise FileNotFoundError(f"{path}: {name} is missing (listed in {REPORT})")
        if hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            raise ValueError(f"{f}: checksum mismatch with {REPORT}; the file is corrupted or was replaced")
    model = Emu3VQVAE.from_pretrained(path).eval()
    got = vq_fingerprint(VQImageEncoder(model))
    if got != expected:
        raise ValueError(f"{path}: the model fingerprints {got}, {REPORT} records {expected}")
    return model.to(device)


# ------------------------------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m omnisat_train.data.vq_fit --frames frames.npz --out DIR --epochs N``."""
    p = argparse.ArgumentParser(
        prog="python -m omnisat_train.data.vq_fit", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--frames", required=True, type=Path, help="npz file with a 'frames' [N, H, W, 3] uint8 array"
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced atomically)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--epochs", type=float, default=None)
    group.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--codebook-size", type=int, default=512)
    p.add_argument("--spatial-factor", type=int, default=8, help="64x64 frames: 8 -> 8x8 codes, 4 -> 16x16")
    p.add_argument("--embed-dim", type=int, default=4)
    p.add_argument("--num-res-blocks", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not args.frames.is_file():
        p.error(f"--frames {args.frames}: no such file")
    with np.load(args.frames) as npz:
        if "frames" not in npz.files:
            p.error(f"--frames {args.frames}: no 'frames' array (has {npz.files})")
        frames = npz["frames"]
    config = vq_fit_config(
        codebook_size=args.codebook_size, spatial_factor=args.spatial_factor, embed_dim=args.embed_dim,
        num_res_blocks=args.num_res_blocks,
    )  # fmt: skip
    report = fit_vqvae(
        frames, args.out, config=config, epochs=args.epochs, steps=args.steps, batch_size=args.batch_size,
        lr=args.lr, seed=args.seed, val_fraction=args.val_fraction, num_threads=args.threads,
        progress=not args.no_progress,
    )  # fmt: skip
    print(json.dumps(report.to_dict(), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
