"""The policy tests share the session's tiny 2-step smoke checkpoint (``policy_run`` in tests/conftest.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (``one_torch_thread`` in tests/conftest.py)."""
