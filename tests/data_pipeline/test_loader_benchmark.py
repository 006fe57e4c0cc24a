"""The loader benchmark runs (briefly) on the smoke shards and writes the JSON and table it promises."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_loader_benchmark_json(smoke, tmp_path):
    cmd = [sys.executable, "-m", "benchmarks.loader", "--seconds", "0.5", "--workers", "0", "--warmup", "1",
           "--data", str(smoke.root), "--out", str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    on_disk = json.loads((tmp_path / "loader.json").read_text())
    arith = on_disk["arithmetic"]
    assert arith["flops_per_token"] == pytest.approx(6 * 8.5e9)
    assert arith["h100_peak_bf16_flops"] == pytest.approx(989e12)
    assert arith["h100_tokens_per_s_consumed"]["50%"] == pytest.approx(0.5 * 989e12 / 5.1e10)
    assert arith["target_tokens_per_s"] == pytest.approx(10 * 0.5 * 989e12 / 5.1e10)
    (r,) = on_disk["runs"]
    assert r["workers"] == 0 and r["batches"] > 0 and r["tokens_per_s"] > 0 and r["samples_per_s"] > 0
    assert 0.5 < r["packing_efficiency"] <= 1.0
    assert set(r["realized_ratios"]) == {"robot", "human"}
    assert on_disk["best_tokens_per_s"] == r["tokens_per_s"]
    assert on_disk["meets_target"] == (on_disk["best_tokens_per_s"] >= arith["target_tokens_per_s"])
    # The metadata every benchmark records (benchmarks/common.py): the commit measured and the machine.
    assert re.fullmatch("[0-9a-f]{40}|", on_disk["code"]["commit"])  # empty outside a git checkout
    assert isinstance(on_disk["code"]["modified"], list)
    assert on_disk["machine"]["cpus"] >= 1 and on_disk["machine"]["torch"] and on_disk["timestamp"]
    table = (tmp_path / "loader.md").read_text()
    assert "| workers | samples/s | tokens/s |" in table and table.count("\n| 0 |") == 1
    assert proc.stdout.strip().endswith(table.strip().splitlines()[-1])
