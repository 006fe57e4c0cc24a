"""The AR-efficiency benchmark in its smallest mode (OmniSAT and FAST, 2 steps each): every tokenizer went through
the real training loop with one recipe, and the JSON / table / plots it promises are written."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from omnisat_train.training.checkpoint import read_manifest
from omnisat_train.training.metrics import read_metrics_jsonl

REPO = Path(__file__).resolve().parents[2]
EMBODIMENTS = ["robot", "human"]


def test_smoke_mode_runs_every_tokenizer_through_the_same_loop(tmp_path, tmp_path_factory):
    out = tmp_path / "results"
    # The smoke build test_loop.py makes, when it ran in this session (built here otherwise).
    smoke = tmp_path_factory.getbasetemp() / "omnisat_smoke"
    cmd = [sys.executable, "-m", "benchmarks.ar_efficiency", "--smoke-test", "--out", str(out),
           "--work-dir", str(tmp_path / "work"), "--smoke-dir", str(smoke), "--timing-rounds", "2"]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]

    result = json.loads((out / "ar_efficiency_smoke_test.json").read_text())
    assert result["benchmark"] == "ar_efficiency" and result["schema_version"] == 1
    assert result["embodiments"] == EMBODIMENTS and result["reference"] == "omnisat"
    assert result["params_non_embedding"] > 0
    assert result["code"].keys() == {"commit", "modified"} and result["timestamp"]
    assert result["machine"]["device"] and result["machine"]["torch_threads"] == 1  # the --threads default
    recs = result["records"]
    assert [r["tokenizer"] for r in recs] == ["omnisat", "fast"]

    # One loop, one recipe, one data split; only the tokenizer differs.
    assert {r["loop"] for r in recs} == {"omnisat_train.training.trainer.train"}
    assert len({r["recipe_hash"] for r in recs}) == 1
    assert len({r["content_hash"] for r in recs}) == 2
    held, train = result["held_episodes"], result["train_episodes"]
    assert all(len(held[e]) == 1 and not set(held[e]) & set(train[e]) for e in EMBODIMENTS)

    for r in recs:
        # The loop trained with this tokenizer's ids: its checkpoint carries the hash.
        assert read_manifest(Path(r["checkpoint"]))["action_tokenizer_content_hash"] == r["content_hash"]
        assert r["status"] == "completed" and [s["step"] for s in r["steps"]] == [1, 2]
        assert all(math.isfinite(s["loss"]) and s["seconds"] > 0 and s["tokens"] > 0 for s in r["steps"])
        # What the benchmark counted is what the loop logged for the same training episodes (the shards were
        # encoded 4 episodes per call, and OmniSAT's ids can depend on the batch by a token or so).
        for e in EMBODIMENTS:
            logged = r["loop_tokenizer_stats"][f"tokenizer/act_tokens_per_chunk/{e}"]
            assert np.isclose(r["tokenizer_stats"][e]["action_tokens_per_chunk"], logged, rtol=0.02)
        rows = read_metrics_jsonl(Path(r["run_dir"]) / "metrics.jsonl")
        assert (
            [row["step"] for row in rows if "eval/mae/robot" in row]
            == [ev["step"] for ev in r["evals"]]
            == [2]
        )
        (ev,) = r["evals"]
        for e in EMBODIMENTS:
            assert ev[f"mae/{e}"] > 0 and 0.0 <= ev[f"invalid_frac/{e}"] <= 1.0
            st = r["tokenizer_stats"][e]
            assert st["action_tokens_per_chunk"] > 0 and st["roundtrip_mae"] < st["constant_predictor_mae"]
            assert r["summary"][e]["mae_target"] > 0
        s = r["summary"]
        assert s["step_time_median_s"] > 0 and s["tokens_per_s"] > 0 and s["chunks_per_step"] > 0
        assert 0 < s["packing_efficiency"] <= 1.0
    assert recs[0]["summary"]["step_time_ratio"] == 1.0 and recs[0]["summary"]["s_per_chunk_ratio"] == 1.0
    # Round-robin timing: one loop step per tokenizer per round, through the same Trainer.step.
    timing = result["interleaved_timing"]
    assert timing["rounds"] == 2 and all(len(timing["step_s"][t]) == 2 for t in ("omnisat", "fast"))
    assert (
        recs[0]["summary"]["interleaved_step_ratio"] == 1.0 and recs[1]["summary"]["interleaved_step_s"] > 0
    )
    fast = recs[1]["tokenizer_stats"]
    # 1 s of hand keypoints (30 x 60 values): FAST needs hundreds of tokens, robot chunks (5 x 7) a few dozen.
    assert fast["human"]["action_tokens_per_chunk"] > fast["robot"]["action_tokens_per_chunk"]

    table = (out / "ar_efficiency_smoke_test.md").read_text()
    assert "| tokenizer | vocab |" in table and "| omnisat |" in table and "| fast |" in table
    for name in result["plots"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
