"""Shared by the benchmark tests: run a study's ``--quick`` mode on the bundled data, as a user would."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def quick_study(tmp_path: Path) -> Callable[[str, str], dict[str, Any]]:
    """``run(module, name)``: ``python -m <module> --quick --root tests/data --out <tmp>``; checks it exits 0 and
    writes exactly ``<name>.json`` and ``<name>.md``, and returns the json."""

    def run(module: str, name: str) -> dict[str, Any]:
        cmd = [sys.executable, "-m", module, "--quick", "--root", str(REPO / "tests" / "data"), "--out", str(tmp_path)]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert {p.name for p in tmp_path.iterdir()} == {f"{name}.json", f"{name}.md"}
        return json.loads((tmp_path / f"{name}.json").read_text())

    return run
