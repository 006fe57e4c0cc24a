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
    from omnisat_train.training.registry import get_config

    out = tmp_path / "results"
    result = main(["--quick", "--tokenizers", "omnisat,fast", "--tasks", "reach-v3", "--work", str(tmp_path / "w"),
                   "--out", str(out)])  # fmt: skip
    # The recipe's state jitter moved the training inputs' state tokens (evaluation reads the true state).
    assert result["state_jitter"] == get_config("metaworld_cpu").data.state_jitter == 6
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
    assert set(mae) == {"omnisat s0", "fast s0", "MLP BC", "constant (median action)", "omnisat s0 (train)",
                        "fast s0 (train)", "MLP BC (train)"}  # fmt: skip
    assert all(0.0 <= m["reach-v3"] < 2.0 for m in mae.values())
    tails = result["open_loop_tails"]
    assert set(tails) == {"omnisat s0", "fast s0", "MLP BC"}
    for t in tails.values():
        assert 0.0 <= t["reach-v3"]["p90"] <= t["reach-v3"]["p99"] < 2.0 and 0.0 <= t["reach-v3"]["gross"] <= 1.0
    md = (out / "closed_loop_quick.md").read_text()
    assert "share of chunks with error > 0.2" in md and "Failed episodes of the last checkpoint" in md
    for c in cells.values():  # every episode's closest approach and final success distance, in metres
        (task,) = c["details"][0]["tasks"].values()
        assert len(task["closest"]) == len(task["final"]) == 2
        assert all(0.0 <= m <= f < 1.0 for m, f in zip(task["closest"], task["final"]))
    # The hook logged the closed-loop metrics and the video into the run's metrics (the dashboard path).
    run = tmp_path / "w" / "runs" / cells["omnisat"]["run_name"]
    assert cells["omnisat"]["run_name"].startswith("omnisat_seed0_2_every2_")  # the cell key names the run
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").open()]
    at2 = {k: v for m in metrics if m["step"] == 2 for k, v in m.items()}
    assert "eval/success/reach-v3" in at2 and at2["eval/video/reach-v3"].endswith(".gif")
    # The demos are a LeRobot dataset; the work folder is reused (the second tokenizer did not re-record).
    assert (tmp_path / "w" / "demos" / "meta" / "info.json").is_file()

    # Both final policies decode the same observations, in turn: the side-by-side latency benchmark.
    from benchmarks.closed_loop.latency import main as latency

    lat = latency(["--work", str(tmp_path / "w"), "--tasks", "reach-v3", "--episodes", "1", "--stride", "8",
                   "--batch-sizes", "1,2", "--rounds", "2", "--out", str(out)])  # fmt: skip
    assert sorted((r["tokenizer"], r["batch"]) for r in lat["rows"]) == [("fast", 1), ("fast", 2), ("omnisat", 1),
                                                                        ("omnisat", 2)]  # fmt: skip
    for r in lat["rows"]:
        assert r["ms_per_chunk"] > 0 and len(r["ms_per_chunk_rounds"]) == 2 and r["tokens_per_chunk"] > 0
        assert r["step"] == 2 and 0.0 <= r["valid"] <= 1.0
    assert lat["observations"] >= 2 and "| omnisat | 0 | 2 | 1 |" in (out / "closed_loop_latency.md").read_text()

    # The same checkpoint through the CLI: closed-loop eval (one short episode) writes its metrics next to it.
    from omnisat_train.cli import main as cli

    assert cli(["eval", str(run), "--mode", "sim", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "16",
                "--videos", str(tmp_path / "gifs")]) == 0  # fmt: skip
    written = json.loads((run / "checkpoints" / "000002" / "eval_sim.json").read_text())
    assert written["mode"] == "sim" and 0.0 <= written["metrics"]["eval/success/reach-v3"] <= 1.0
    assert list((tmp_path / "gifs").glob("reach-v3_ep000_*.gif"))


def test_cli_records_demos_as_a_lerobot_dataset(tmp_path, capsys):
    from omnisat_train.cli import main as cli
    from omnisat_train.episodes.lerobot import read_lerobot
    from omnisat_train.sim.pipeline import _layout

    out = tmp_path / "demos"
    assert cli(["sim", "demos", "--tasks", "reach-v3", "--episodes", "1", "--out", str(out)]) == 0
    assert "next: omnisat-train tokenizer fit" in capsys.readouterr().out
    (ep,) = read_lerobot(out, embodiment="metaworld", layout=_layout(), image_keys=["observation.images.corner"],
                         state_keys=["observation.state"])  # fmt: skip
    assert ep.instruction == "reach the red goal position" and ep.frames.shape[1:] == (1, 64, 64, 3)
    assert ep.state.shape == (len(ep), 10) and ep.fps == 80.0
    assert cli(["sim", "demos", "--tasks", "reach-v9", "--episodes", "1", "--out", str(tmp_path / "x")]) == 2



def test_state_only_demos_record_no_frames_and_an_image_run_refuses_them(tmp_path):
    from omnisat_train.cli import main as cli
    from omnisat_train.episodes.lerobot import read_lerobot
    from omnisat_train.sim.demos import record_demos
    from omnisat_train.sim.pipeline import SimDataConfig, _check_demos, _layout

    out = tmp_path / "demos"
    record_demos(["reach-v3"], 1, out, frames=False, progress=False)
    assert cli(["sim", "demos", "--tasks", "reach-v3", "--episodes", "1", "--no-frames", "--out", str(tmp_path / "c")]) == 0
    assert not json.loads((tmp_path / "c" / "meta" / "omnisat_demos.json").read_text())["frames"]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert "observation.images.corner" not in info["features"] and not list(out.rglob("*.mp4"))
    (ep,) = read_lerobot(out, embodiment="metaworld", layout=_layout(), state_keys=["observation.state"])
    assert ep.frames is None and ep.state.shape == (len(ep), 10) and len(ep) > 16
    state_only = SimDataConfig(tasks=("reach-v3",), episodes_per_task=1, use_images=False)
    _check_demos(out, state_only)  # what they were recorded for
    with pytest.raises(ValueError, match="without camera frames"):
        _check_demos(out, SimDataConfig(tasks=("reach-v3",), episodes_per_task=1))


def test_demos_recorded_by_two_workers_are_the_ones_one_process_records(tmp_path):
    import numpy as np

    from omnisat_train.episodes.lerobot import read_lerobot
    from omnisat_train.sim.demos import record_demos
    from omnisat_train.sim.pipeline import _layout

    read = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        report = record_demos(["reach-v3", "push-v3"], 3, out, image_size=16, workers=workers, progress=False)
        assert [t["kept"] for t in report.tasks.values()] == [3, 3]
        read[workers] = read_lerobot(out, embodiment="metaworld", layout=_layout(),
                                     image_keys=["observation.images.corner"], state_keys=["observation.state"])  # fmt: skip
    assert len(read[1]) == len(read[2]) == 6
    for a, b in zip(read[1], read[2]):  # the same layouts in the same order, frame for frame
        assert a.instruction == b.instruction
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.frames, b.frames)
    with pytest.raises(ValueError, match="workers"):
        record_demos(["reach-v3"], 1, tmp_path / "x", workers=0)


def test_headroom_screen_writes_expert_and_mlp_success_per_task(tmp_path):
    from benchmarks.closed_loop.headroom import main as headroom

    result = headroom(["--tasks", "reach-v3,push-v3", "--demos", "3", "--episodes", "2", "--out", str(tmp_path)])
    assert [r["task"] for r in result["rows"]] == ["reach-v3", "push-v3"]
    for r in result["rows"]:
        assert 0.0 < r["expert_success"] <= 1.0 and r["expert_steps"] > 16 and 0.0 <= r["mlp_success"] <= 1.0
    md = (tmp_path / "closed_loop_headroom.md").read_text()
    assert "3 expert demonstrations per task" in md and "| reach-v3 |" in md
    assert json.loads((tmp_path / "closed_loop_headroom.json").read_text())["demos"] == 3

def test_error_tails_show_what_a_mean_hides():
    import numpy as np

    from benchmarks.closed_loop.diagnose import error_tails

    # Two policies with the same mean chunk error: one a little off everywhere, one right but badly off 1 in 10.
    even, rare = np.full(100, 0.05), np.r_[np.zeros(90), np.full(10, 0.5)]
    assert even.mean() == pytest.approx(rare.mean())
    tails = error_tails({"even": even, "rare": rare})
    assert tails["even"] == {"p90": pytest.approx(0.05), "p99": pytest.approx(0.05), "gross": 0.0}
    assert tails["rare"]["gross"] == pytest.approx(0.1) and tails["rare"]["p99"] == pytest.approx(0.5)


def test_seed_summary_averages_the_checkpoints_seeds_share():
    from benchmarks.closed_loop.__main__ import _seed_table, seed_summary
    from benchmarks.closed_loop.run import CellResult

    def cell(tok, seed, steps, reach):
        return CellResult(tokenizer=tok, seed=seed, steps=steps, train_seconds=[100.0 * s for s in steps],
                          success=[{"reach-v3": r} for r in reach])  # fmt: skip

    cells = [cell("omnisat", 0, [800, 1600], [0.5, 1.0]), cell("omnisat", 1, [800, 1600], [0.7, 0.9]),
             cell("omnisat", 2, [800], [0.6]), cell("fast", 0, [800], [0.2])]  # fmt: skip
    summary = seed_summary(cells, ["reach-v3"])
    # One row per step all three omnisat seeds reached (seed 2 stopped at 800); a single-seed tokenizer gets none.
    assert [(r["tokenizer"], r["step"], r["seeds"]) for r in summary] == [("omnisat", 800, [0, 1, 2])]
    (row,) = summary
    assert row["mean"]["reach-v3"] == pytest.approx(0.6) and (row["min"]["reach-v3"], row["max"]["reach-v3"]) == (0.5, 0.7)
    assert row["train_seconds"] == pytest.approx(80000.0)
    assert "| omnisat | 3 | 800 | 80000 | 0.60 (0.50-0.70) | 0.60 |" in _seed_table(summary, ["reach-v3"])
    assert _seed_table([], ["reach-v3"]) == ""
