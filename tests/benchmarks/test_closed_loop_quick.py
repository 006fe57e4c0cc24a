"""``python -m benchmarks.closed_loop --quick``: demos -> VQ fit -> tokenizer -> shards -> 2 training steps with the
closed-loop checkpoint hook -> results files (plumbing only: the numbers of 2 steps mean nothing)."""

from __future__ import annotations

import json

import pytest

import omnisat_train.sim  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)

pytest.importorskip("metaworld")


@pytest.mark.slow
def test_quick_benchmark_writes_results_and_logs_success(tmp_path):
    from benchmarks.closed_loop.__main__ import main

    out = tmp_path / "results"
    result = main(["--quick", "--tokenizers", "omnisat,fast", "--tasks", "reach-v3", "--work", str(tmp_path / "w"),
                   "--out", str(out)])  # fmt: skip
    assert (out / "closed_loop_quick.json").is_file() and (out / "closed_loop_quick.md").is_file()
    assert (out / "closed_loop_quick_success.png").stat().st_size > 1000
    cells = {c["tokenizer"]: c for c in result["cells"]}
    assert set(cells) == {"omnisat", "fast"}
    for c in cells.values():
        assert c["steps"] == [2]  # the checkpoint at the last step went through the hook
        (task,) = c["details"][0]["tasks"].values()
        assert task["episodes"] == 2 and 0.0 <= task["success_rate"] <= 1.0 and task["tokens_per_chunk"] > 0
    assert result["bc"] is not None and set(result["bc"]) == {"reach-v3"}
    mae = result["open_loop_mae"]
    assert set(mae) == {"omnisat s0", "fast s0", "MLP BC", "constant (median action)"}
    assert all(0.0 <= m["reach-v3"] < 2.0 for m in mae.values())
    # The hook logged the closed-loop metrics and the video into the run's metrics (the dashboard path).
    metrics = [json.loads(line) for line in (tmp_path / "w" / "runs" / "omnisat_seed0" / "metrics.jsonl").open()]
    at2 = {k: v for m in metrics if m["step"] == 2 for k, v in m.items()}
    assert "eval/success/reach-v3" in at2 and at2["eval/video/reach-v3"].endswith(".gif")
    # The demos are a LeRobot dataset; the work folder is reused (the second tokenizer did not re-record).
    assert (tmp_path / "w" / "demos" / "meta" / "info.json").is_file()
