"""The VQ fingerprint in every shard journal is the model (weights + code-changing config), not where it was loaded.

Same weights under ``vqvae``, ``vqvae/``, a copied folder, a relative path or freshly built in memory (what the
first smoke build hashes) fingerprint equal, so a resumed pretokenization is not refused as "a different setup";
a changed weight, dtype, code-changing config value or pixel normalization fingerprints differently.
"""

import shutil

import pytest
import torch
from transformers import Emu3VQVAE

from omnisat_train.core.vision import VQImageEncoder
from omnisat_train.data.tokenization import vq_fingerprint, vq_semantic_config
from omnisat_train.smoke.build import SEED, tiny_vqvae_config


def fingerprint(model, **kw) -> str:
    return vq_fingerprint(VQImageEncoder(model.eval(), **kw))


def test_same_weights_at_any_path_fingerprint_equal(smoke, tmp_path, monkeypatch):
    shutil.copytree(smoke.vqvae, tmp_path / "copied")
    monkeypatch.chdir(smoke.vqvae.parent)
    spellings = [str(smoke.vqvae), f"{smoke.vqvae}/", str(tmp_path / "copied"), "vqvae", "./vqvae/"]
    models = [Emu3VQVAE.from_pretrained(p) for p in spellings]
    assert len({m.config._name_or_path for m in models}) == len(spellings)  # what the old fingerprint hashed
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(SEED)
        built = Emu3VQVAE(tiny_vqvae_config())  # the first smoke build's in-memory model (no _name_or_path)
    prints = {fingerprint(m) for m in [*models, built]}
    assert len(prints) == 1
    # Generic config keys never reach the fingerprint.
    semantic = vq_semantic_config(models[0].config)
    assert semantic["codebook_size"] == 64 and semantic["model_type"] == "emu3_vqgan"
    assert not {"_name_or_path", "transformers_version", "architectures", "dtype", "return_dict"} & set(
        semantic
    )
    models[0].config.output_hidden_states = True
    models[0].config.transformers_version = "0.0.1"
    assert fingerprint(models[0]) in prints


@pytest.mark.parametrize(
    "change",
    ["weight", "dtype", "codebook_size", "temporal_downsample_factor", "normalization"],
)
def test_what_changes_the_codes_changes_the_fingerprint(smoke, change):
    model = Emu3VQVAE.from_pretrained(smoke.vqvae)
    before = fingerprint(model)
    kw = {}
    if change == "weight":
        with torch.no_grad():
            next(model.parameters()).view(-1)[0] += 1e-3
    elif change == "dtype":
        model = model.to(torch.bfloat16)
    elif change == "normalization":
        kw = {"image_mean": (0.48, 0.46, 0.41), "image_std": (0.27, 0.26, 0.28)}
    else:
        setattr(model.config, change, getattr(model.config, change) * 2)
    assert fingerprint(model, **kw) != before
