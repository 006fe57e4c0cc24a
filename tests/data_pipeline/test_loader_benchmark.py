"""The loader benchmark runs (briefly) on the smoke shards and writes the JSON and table it promises."""

import json
import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "loader.py"


def test_loader_benchmark_json(smoke, tmp_path):
    run = runpy.run_path(str(BENCH))["run"]
    report = run(tmp_path, seconds=0.5, workers=(0,), warmup=1, data=smoke.root)
    on_disk = json.loads((tmp_path / "loader.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    arith = on_disk["arithmetic"]
    assert arith["flops_per_token"] == pytest.approx(6 * 8.5e9)
    assert arith["h100_peak_bf16_flops"] == pytest.approx(989e12)
    assert arith["h100_tokens_per_s_consumed"]["50%"] == pytest.approx(0.5 * 989e12 / 5.1e10)
    assert arith["target_tokens_per_s"] == pytest.approx(10 * 0.5 * 989e12 / 5.1e10)
    (r,) = on_disk["runs"]
    assert r["workers"] == 0 and r["batches"] > 0 and r["tokens_per_s"] > 0 and r["samples_per_s"] > 0
    assert 0.5 < r["packing_efficiency"] <= 1.0
    assert set(r["realized_ratios"]) == {"robot", "human"}
    assert on_disk["meets_target"] == (on_disk["best_tokens_per_s"] >= arith["target_tokens_per_s"])
    assert "| workers | samples/s | tokens/s |" in (tmp_path / "loader.md").read_text()
