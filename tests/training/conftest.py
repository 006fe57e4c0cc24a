"""Fixtures shared by the training tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def smoke_dir(tmp_path_factory) -> Path:
    """The smoke build (tokenizers + shards), shared by every training test file of the session."""
    from omnisat_train.smoke.build import build_smoke_shards

    root = tmp_path_factory.getbasetemp() / "omnisat_smoke"
    build_smoke_shards(root)
    return root
