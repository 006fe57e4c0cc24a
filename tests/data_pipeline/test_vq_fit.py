"""Fitting the Emu3 VQ-VAE on real camera frames (the bundled Bridge WidowX views) gives image tokens that
carry information: after a few steps it reconstructs held-out frames far better than the random-init model the
smoke build uses, the training path computes the same codes and pixels as ``VQImageEncoder.encode`` and
``Emu3VQVAE.decode``, the saved folder loads through ``load_tokenizers`` unchanged (same fingerprint) and
encodes frames to the expected grid, and a corrupted file is refused with an error naming it.

The frames are mean-pooled to 32x32 so the fit and its evaluations stay a few seconds on 2 shared cores.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from omnisat_train.core.vision import VQImageEncoder
from omnisat_train.data.tokenization import load_tokenizers, vq_fingerprint
from omnisat_train.data.vq_fit import (
    REPORT,
    VQFitReport,
    _decode,
    _latents,
    _nearest,
    _pixels,
    fit_vqvae,
    load_fitted_vqvae,
    main,
    vq_fit_config,
)
from omnisat_train.smoke.build import SMOKE_DATA_DIR


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """200 real Bridge camera frames (padding rows dropped), 64x64 mean-pooled to 32x32."""
    d = np.load(SMOKE_DATA_DIR / "bridge_widowx_images.npz")
    f = d["image_0"][~d["image_is_padding"][:, 0]][:200]
    assert len(f) == 200
    pooled = f.reshape(len(f), 32, 2, 32, 2, 3).astype(np.float32).mean(axis=(2, 4))
    return np.round(pooled).astype(np.uint8)


@pytest.fixture(scope="module")
def fitted(frames, tmp_path_factory):
    out = tmp_path_factory.mktemp("vq") / "vqvae"
    config = vq_fit_config(codebook_size=128, spatial_factor=4)
    report = fit_vqvae(
        frames, out, config=config, steps=3, batch_size=8, seed=0, val_fraction=0.1, max_eval_frames=16,
        progress=False,
    )  # fmt: skip
    return out, report


def test_fit_beats_random_init_and_reports(fitted, frames):
    out, report = fitted
    assert report.val_mse < 0.5 * report.random_init_val_mse, report
    assert report.val_psnr > report.random_init_val_psnr + 3
    assert report.steps == 3 and report.num_val == 20 and report.num_train == 180
    assert report.frame_shape == [32, 32, 3] and report.grid_shape == [8, 8]
    assert 0 < report.codebook_used <= 128 and 1 <= report.perplexity <= 128
    saved = json.loads((out / REPORT).read_text())
    assert set(saved) == {f.name for f in dataclasses.fields(VQFitReport)}
    assert saved["seed"] == 0 and saved["mean_frame_val_mse"] > 0 and saved["seconds"] > 0
    assert {"config.json", "model.safetensors"} <= set(saved["files"])


@pytest.mark.parametrize("name", ["vq_fit_config", "smoke tiny (temporal factor 2, BatchNorm blocks)"])
def test_training_path_is_the_encode_decode_path(name, frames):
    """What the fit optimizes is what encoding and decoding compute (same codes, same pixels)."""
    import torch
    from transformers import Emu3VQVAE

    from omnisat_train.smoke.build import tiny_vqvae_config

    torch.manual_seed(0)
    model = Emu3VQVAE(vq_fit_config(codebook_size=128, spatial_factor=4) if name == "vq_fit_config" else
                      tiny_vqvae_config()).eval()  # fmt: skip
    encoder = VQImageEncoder(model)
    with torch.no_grad():
        z = _latents(model, _pixels(encoder, frames[:4]))
        b, t, d, h, w = z.shape
        idx = _nearest(model.quantize.embedding.weight, z.permute(0, 1, 3, 4, 2).reshape(-1, d))
        grids = np.stack(encoder.encode(frames[:4]))
        np.testing.assert_array_equal(idx.view(b, h, w).numpy(), grids)
        quant = model.quantize.embedding.weight[idx].view(b, t, h, w, d).permute(0, 1, 4, 2, 3)
        # The same codes through two call paths: equal up to float summation order (it differs by CPU / BLAS kernel).
        torch.testing.assert_close(_decode(model, quant)[:, 0], model.decode(torch.from_numpy(grids).long()),
                                   rtol=1e-4, atol=1e-4)  # fmt: skip


def test_saved_folder_loads_through_load_tokenizers(fitted, frames, smoke):
    out, report = fitted
    tok = load_tokenizers(smoke.action_tokenizer, smoke.text_tokenizer, out, device="cpu")
    assert vq_fingerprint(tok.frames) == report.fingerprint  # stable across save/load
    grids = tok.frames.encode(frames[:5])
    assert len(grids) == 5 and all(g.shape == (8, 8) for g in grids)
    assert all(g.min() >= 0 and g.max() < 128 for g in grids)
    checked = load_fitted_vqvae(out)
    assert vq_fingerprint(type(tok.frames)(checked)) == report.fingerprint


def test_corrupted_file_is_refused(fitted, tmp_path):
    import shutil

    out, _ = fitted
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    weights = bad / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF  # one flipped byte in the tensor data: safetensors itself would load it silently
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"model\.safetensors: checksum mismatch"):
        load_fitted_vqvae(bad)
    (bad / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"config\.json is missing"):
        load_fitted_vqvae(bad)
    (bad / REPORT).unlink()
    with pytest.raises(FileNotFoundError, match="not a fit_vqvae output folder"):
        load_fitted_vqvae(bad)


def test_bad_input_is_rejected(frames, tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        fit_vqvae(frames.astype(np.float32), tmp_path / "x", steps=1, progress=False)
    with pytest.raises(ValueError, match=r"\[N, H, W, 3\]"):
        fit_vqvae(frames[..., :2], tmp_path / "x", steps=1, progress=False)
    with pytest.raises(ValueError, match="multiple of the VQ spatial factor"):
        fit_vqvae(frames[:, :30, :30], tmp_path / "x", steps=1, progress=False)
    with pytest.raises(ValueError, match="epochs or steps"):
        fit_vqvae(frames, tmp_path / "x", steps=1, epochs=1, progress=False)
    with pytest.raises(ValueError, match="power of two"):
        vq_fit_config(spatial_factor=6)
    assert not (tmp_path / "x").exists()


def test_cli_rejects_npz_without_frames(tmp_path):
    np.savez(tmp_path / "f.npz", images=np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(SystemExit):
        main(["--frames", str(tmp_path / "f.npz"), "--out", str(tmp_path / "o"), "--steps", "1"])
    assert not (tmp_path / "o").exists()
