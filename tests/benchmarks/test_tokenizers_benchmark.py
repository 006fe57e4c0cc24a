"""The tokenizer benchmark's --quick mode on the bundled robosuite slice: one command, the promised outputs, and
records whose numbers agree with each other."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
REQUIRED = {"dataset", "method", "config", "tokens_mean", "tokens_p99", "values_per_token", "steps_per_token",
            "mae_norm", "mae_orig", "max_err", "encode_chunks_per_s", "decode_chunks_per_s"}  # fmt: skip


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tokenizer_bench")
    cmd = [sys.executable, "-m", "benchmarks.tokenizers", "--quick", "--root", str(REPO / "tests" / "data"),
           "--datasets", "robosuite", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_quick_mode_writes_json_table_and_plot(quick_run):
    assert {p.name for p in quick_run.iterdir()} >= {
        "tokenizers_quick.json",
        "tokenizers_quick.md",
        "tokenizers_quick_robosuite.png",
    }
    records = json.loads((quick_run / "tokenizers_quick.json").read_text())
    robo = [r for r in records if r["dataset"] == "robosuite"]
    methods = {r["method"] for r in robo}
    assert {"OmniSAT default", "OmniSAT paper", "FAST s10 v2048", "BEAST N5", "Binning 256"} <= methods
    for r in robo:
        assert r.keys() >= REQUIRED, r["method"]
        dc, T = 7, r["horizon"]
        assert r["values_per_token"] == pytest.approx(T * dc / r["tokens_mean"])
        assert r["steps_per_token"] == pytest.approx(T / r["tokens_mean"])
        assert r["tokens_mean"] <= r["tokens_p99"] <= r["tokens_max"]
        assert 0 < r["mae_norm"] <= r["max_err"] and r["encode_chunks_per_s"] > 0
    by = {r["method"]: r for r in robo}
    # Binning is one token per value; FAST and OmniSAT compress (the default by far the most of the two presets).
    assert by["Binning 256"]["values_per_token"] == pytest.approx(1.0)
    assert by["OmniSAT default"]["values_per_token"] > by["OmniSAT paper"]["values_per_token"] > 2
    assert by["FAST s10 v2048"]["values_per_token"] > 2
    table = (quick_run / "tokenizers_quick.md").read_text()
    assert "OmniSAT default" in table and "FAST s10 v2048" in table


def test_consistency_sweep_measures_shorter_chunks_and_a_finer_horizon(tmp_path):
    """``--sweeps consistency``: the default fitted at T = 30 on held-out chunks of fewer steps and decoded at 59
    steps, next to round 6's uniform knots, whose amplified near-null mode shows at the 59 steps."""
    cmd = [sys.executable, "-m", "benchmarks.tokenizers", "--root", str(REPO / "tests" / "data"), "--datasets",
           "robosuite", "--methods", "omnisat", "--sweeps", "consistency", "--omnisat-steps", "10", "--out",
           str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = {r["method"]: r for r in json.loads((tmp_path / "tokenizers.json").read_text())}
    assert set(records) == {"OmniSAT default (consistency)", "OmniSAT default knots-uniform (consistency)"}
    rows = {m: {row["case"]: row for row in r["rows"]} for m, r in records.items()}
    ours, uniform = rows["OmniSAT default (consistency)"], rows["OmniSAT default knots-uniform (consistency)"]
    assert list(ours) == ["5 of 30 steps", "10 of 30 steps", "20 of 30 steps", "25 of 30 steps",
                          "30 steps decoded at 59"]  # fmt: skip
    for case, row in ours.items():
        assert row["tokens_mean"] > 0 and 0 < row["mae_norm"] <= row["max_err"], case
    assert ours["30 steps decoded at 59"]["decoded_steps"] == 59
    assert ours["30 steps decoded at 59"]["mae_norm"] < 0.7 * uniform["30 steps decoded at 59"]["mae_norm"]
    table = (tmp_path / "tokenizers.md").read_text()
    assert "## Consistency encoding" in table and "| robosuite | OmniSAT default knots-uniform |" in table
