"""The server tests use the session's tiny 2-step smoke checkpoint (``policy_run`` in tests/conftest.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """The tiny model gains nothing from intra-op threads, and on a busy 2-core machine their spin-waiting makes
    generation ~10x slower; restored afterwards for the other test folders."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
