"""Fixtures on the bundled real smoke data (omnisat_train/smoke/data): the pretokenized smoke build, once per session."""

import dataclasses
import hashlib

import numpy as np
import pytest

from omnisat_train.data.embodiment import load_embodiment_specs
from omnisat_train.data.spec_episodes import read_spec_episodes
from omnisat_train.data.tokenization import Tokenizers, load_tokenizers
from omnisat_train.smoke.build import SMOKE_SPECS, build_smoke_shards


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """The smoke dataset built from the bundled Bridge + MediaPipe episodes (tokenizers fitted on them)."""
    return build_smoke_shards(tmp_path_factory.mktemp("smoke"))


class MemoVQ:
    """The smoke VQ encoder, remembering each frame's grid: it is deterministic, and the tests pretokenize the same
    real Bridge frames many times (the VQ forward is most of their time on 2 cores). Same model, same fingerprint."""

    def __init__(self, inner):
        self.inner, self.grids = inner, {}

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def encode(self, images):
        images = np.asarray(images)
        keys = [hashlib.sha1(im.tobytes()).digest() for im in images]
        new = [i for i, k in enumerate(keys) if k not in self.grids]
        if new:
            for i, grid in zip(new, self.inner.encode(images[new])):
                self.grids[keys[i]] = grid
        return [self.grids[k] for k in keys]


@pytest.fixture(scope="session")
def smoke_tokenizers(smoke) -> Tokenizers:
    tok = load_tokenizers(smoke.action_tokenizer, smoke.text_tokenizer, smoke.vqvae, device="cpu")
    return dataclasses.replace(tok, frames=MemoVQ(tok.frames))


@pytest.fixture(scope="session")
def smoke_specs():
    """The bundled specs with the norm-stats path cleared (tests never write into the repo)."""
    return {n: dataclasses.replace(s, norm_stats=None) for n, s in load_embodiment_specs(SMOKE_SPECS).items()}


@pytest.fixture(scope="session")
def smoke_episodes(smoke_specs):
    return {n: read_spec_episodes(s) for n, s in smoke_specs.items()}
