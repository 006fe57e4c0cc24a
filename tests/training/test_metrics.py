"""MetricsLogger: JSONL values, an offline wandb run on disk, resume, figures, metric-name sections."""

import json
import math

import numpy as np
import pytest
import torch

from omnisat_train.training.metrics import (
    MetricsLogger,
    check_metric_name,
    codebook_usage_metrics,
    histogram_bins,
    per_embodiment,
    perf_metrics,
    read_metrics_jsonl,
    resolve_wandb_mode,
    trajectory_figure,
)


@pytest.fixture
def wandb_env(tmp_path, monkeypatch):
    # Keep wandb's settings and caches out of $HOME, and never let it reach for the network.
    for var in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "wandb-cache"))
    monkeypatch.setenv("WANDB_SILENT", "true")


def test_offline_run_writes_its_files_and_the_jsonl_has_the_values(tmp_path, wandb_env):
    run_dir = tmp_path / "run"
    config = {"train": {"lr": 5e-5}, "name": "test"}
    with MetricsLogger(run_dir, config=config, run_name="t") as logger:
        assert logger.mode == "offline"  # no key, no WANDB_MODE
        run_id = logger.run_id
        logger.log_run_start(
            tokenizer_stats={"vocab_size": 2048, "tokens_per_chunk": 11.5},
            codebook_counts={"position": [5, 0, 3, 2], "gripper": [1, 1]},
        )
        for step in (1, 2):
            logger.log(
                {
                    "loss/total": torch.tensor(2.0 / step),
                    **per_embodiment("loss/act", {"robosuite": 1.5 / step, "puma": 1.0}),
                    "optim/lr": 1e-5 * step,
                    "optim/grad_norm": np.float32(0.25),
                    "health/nonfinite_steps": 0,
                },
                step=step,
            )
        logger.log({"loss/total": float("nan"), "health/nonfinite_steps": 1}, step=3)

    records = read_metrics_jsonl(run_dir / "metrics.jsonl")
    assert [r["step"] for r in records] == [0, 1, 2, 3]
    start = records[0]
    assert start["tokenizer/vocab_size"] == 2048 and start["tokenizer/tokens_per_chunk"] == 11.5
    assert start["codebook/usage/position"] == 0.75 and start["codebook/usage/gripper"] == 1.0
    assert start["codebook/perplexity/gripper"] == pytest.approx(2.0)
    assert records[2]["loss/total"] == 1.0 and records[2]["loss/act/robosuite"] == 0.75
    assert records[2]["optim/lr"] == pytest.approx(2e-5) and records[2]["optim/grad_norm"] == 0.25
    assert records[3]["loss/total"] is None and records[3]["health/nonfinite_steps"] == 1  # strict JSON
    assert set(records[1]) == {
        "step", "time", "loss/total", "loss/act/robosuite", "loss/act/puma", "optim/lr", "optim/grad_norm",
        "health/nonfinite_steps",
    }  # fmt: skip

    # wandb wrote its offline run under the run dir (not ./wandb), with the config.
    (offline,) = (run_dir / "wandb").glob(f"offline-run-*-{run_id}")
    assert (offline / f"run-{run_id}.wandb").stat().st_size > 0
    assert (offline / "files").is_dir()


def test_an_exported_empty_wandb_mode_means_unset(tmp_path, wandb_env, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "")  # as `WANDB_MODE= accelerate launch ...` leaves it: wandb itself rejects ""
    with MetricsLogger(tmp_path / "run") as logger:
        assert logger.mode == "offline"
        logger.log({"loss/total": 1.0}, step=1)
    assert list((tmp_path / "run" / "wandb").glob(f"offline-run-*-{logger.run_id}"))


def test_resume_keeps_the_run_id_and_drops_records_after_the_checkpoint(tmp_path, wandb_env):
    run_dir = tmp_path / "run"
    with MetricsLogger(run_dir) as first:
        run_id = first.run_id
        for step in range(1, 6):
            first.log({"loss/total": float(step)}, step=step)
    # The run was checkpointed at step 3, then crashed at 5: the resumed run re-logs 4 and 5.
    with MetricsLogger(run_dir, run_id=run_id, resume_step=3) as second:
        assert second.run_id == run_id
        second.log({"loss/total": 40.0}, step=4)
    records = read_metrics_jsonl(run_dir / "metrics.jsonl")
    assert [(r["step"], r["loss/total"]) for r in records] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]
    assert len(list((run_dir / "wandb").glob(f"offline-run-*-{run_id}"))) >= 1


def test_disabled_mode_writes_only_jsonl_and_disabled_ranks_write_nothing(tmp_path, wandb_env):
    with MetricsLogger(tmp_path / "a", mode="disabled") as logger:
        logger.log({"perf/tokens_per_s": 10}, step=1)
        assert logger.run_id and len(logger.run_id) == 8
    assert read_metrics_jsonl(tmp_path / "a" / "metrics.jsonl")[0]["perf/tokens_per_s"] == 10
    assert not (tmp_path / "a" / "wandb").exists()
    with MetricsLogger(tmp_path / "b", enabled=False) as rank1:
        rank1.log({"loss/total": 1.0}, step=1)
    assert not (tmp_path / "b").exists()


def test_trajectory_figure_is_logged_as_png(tmp_path, wandb_env):
    t = np.linspace(0, 1, 20)
    true = np.stack([np.sin(6 * t), np.cos(6 * t), t], axis=1)
    fig = trajectory_figure(true + 0.05, true, dim_names=["x", "y", "grip"], title="robosuite ep 3", fps=20)
    assert len(fig.axes) == 3
    with MetricsLogger(tmp_path / "run") as logger:
        path = logger.log_figure("eval/trajectory/robosuite", fig, step=7)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (record,) = read_metrics_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert record["eval/trajectory/robosuite"] == "media/eval__trajectory__robosuite/000007.png"
    with pytest.raises(ValueError, match=r"two \[T, D\] arrays of one shape"):
        trajectory_figure(true[:, :2], true)


def test_metric_names_must_have_a_known_section(tmp_path):
    assert check_metric_name("eval/mae/puma") == "eval/mae/puma"
    for bad in ("loss", "lr", "misc/x", "loss/act/two words", "loss//x"):
        with pytest.raises(ValueError, match="must look like"):
            check_metric_name(bad)
    logger = MetricsLogger(tmp_path, mode="disabled")
    with pytest.raises(TypeError, match="expected a number"):
        logger.log({"loss/total": "high"}, step=0)
    with pytest.raises(TypeError, match="expected one number"):
        logger.log({"loss/total": torch.ones(2)}, step=0)
    logger.finish()


def test_wandb_mode_resolution():
    assert resolve_wandb_mode("auto", {}) == "offline"
    assert resolve_wandb_mode("auto", {"WANDB_API_KEY": "k"}) == "online"
    assert resolve_wandb_mode("auto", {"WANDB_API_KEY": "k", "WANDB_MODE": "offline"}) == "offline"
    assert resolve_wandb_mode("auto", {"WANDB_MODE": "dryrun"}) == "offline"
    assert resolve_wandb_mode("disabled", {"WANDB_API_KEY": "k"}) == "disabled"
    with pytest.raises(ValueError, match="wandb mode"):
        resolve_wandb_mode("cloud", {})


def test_perf_and_codebook_metrics_by_hand():
    perf = perf_metrics(
        step_seconds=2.0, tokens=6000, samples=12, capacity_tokens=8192, flops=4e12, n_devices=2,
        peak_flops=1e12, gpu_mem_bytes=3_500_000_000,
    )  # fmt: skip
    assert perf["perf/tokens_per_s"] == 3000 and perf["perf/samples_per_s"] == 6
    assert perf["perf/packing_efficiency"] == pytest.approx(6000 / 8192)
    assert (
        perf["perf/tflops_per_device"] == 1.0 and perf["perf/mfu"] == 1.0 and perf["perf/gpu_mem_gb"] == 3.5
    )
    cpu = perf_metrics(step_seconds=1.0, tokens=10, samples=1, capacity_tokens=10, flops=1e9, peak_flops=None)
    assert "perf/mfu" not in cpu and cpu["perf/tflops_per_device"] == 1e-3
    cb = codebook_usage_metrics({"rot": [10, 10, 0, 0]})
    assert cb == {"codebook/usage/rot": 0.5, "codebook/perplexity/rot": pytest.approx(2.0)}
    assert math.isclose(codebook_usage_metrics({"u": np.ones(256)})["codebook/perplexity/u"], 256)
    json.dumps(cb)


@pytest.mark.parametrize("n", [1, 7, 512, 513, 2048, 184_622])
def test_codebook_histograms_of_any_vocab_size_fit_wandb(n):
    counts = np.arange(n, dtype=np.float64) % 5
    bins, edges = histogram_bins(counts)
    assert len(bins) <= 512 and len(edges) == len(bins) + 1
    assert bins.sum() == counts.sum() and edges[0] == 0 and edges[-1] == n and np.all(np.diff(edges) > 0)
    if n <= 512:
        assert np.array_equal(bins, counts)  # one bin per code while it fits


def test_run_start_logs_a_2048_code_histogram_offline(tmp_path, wandb_env):
    """wandb refuses histograms of more than 512 bins: the default OmniSAT vocab (2048) crashed run start."""
    with MetricsLogger(tmp_path, mode="offline") as logger:
        logger.log_run_start(codebook_counts={"action/robot": np.ones(2048), "action/human": np.ones(513)})
        assert logger.wandb_error is None
    record = read_metrics_jsonl(tmp_path / "metrics.jsonl")[0]
    assert record["codebook/usage/action/robot"] == 1.0


def test_a_dead_wandb_service_does_not_stop_the_run(tmp_path, wandb_env):
    """What accelerate launch does on SIGTERM: the wandb service dies first; logging must go on (JSONL)."""
    with MetricsLogger(tmp_path, mode="offline") as logger:
        logger.log({"loss/total": 1.0}, step=1)

        def dead(*args, **kwargs):
            raise ConnectionResetError(104, "Connection reset by peer")

        run, real_log = logger._run, logger._run.log
        run.log = dead
        logger.log({"loss/total": 0.5}, step=2)  # no exception
        assert "ConnectionResetError" in logger.wandb_error and logger._run is None
        logger.log({"loss/total": 0.25}, step=3)
        run.log = real_log
        run.finish()
    assert [r["loss/total"] for r in read_metrics_jsonl(tmp_path / "metrics.jsonl")] == [1.0, 0.5, 0.25]
