"""Shared test setup: offline, quiet, and no 5-second `datasets` shutdown sleeps."""

import os

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _no_datasets_shutdown_sleep(monkeypatch):
    try:
        import datasets.config
    except ImportError:
        return
    monkeypatch.setattr(datasets.config, "SLEEP_TIME_ON_THREADS_SHUTDOWN", 0, raising=False)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module: tiny models gain nothing from intra-op threads, and on a busy
    2-core machine their spin-waiting makes generation ~10x slower; restored afterwards for the other modules."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- a tiny trained checkpoint, shared by the policy and serving tests (trained once per session) ----------


def train_tiny_run(base: Path) -> Path:
    """The run directory of a 2-step cpu_smoke run under ``base`` (built once per session, then reused)."""
    from omnisat_train.smoke.build import build_smoke_shards
    from omnisat_train.smoke.prepare import with_smoke_data
    from omnisat_train.training import trainer
    from omnisat_train.training.checkpoint import find_latest_checkpoint
    from omnisat_train.training.registry import parse_cli

    smoke, out = base / "omnisat_smoke", base / "policy_out"
    run = out / "tiny"
    if find_latest_checkpoint(run) is not None:
        return run
    build_smoke_shards(smoke)
    cfg = with_smoke_data(parse_cli([
        "--output_dir", str(out), "--run_name", "tiny", "--data.shard_dir", str(smoke), "--train.max_steps", "2",
        "--train.micro_batch_size", "2", "--train.global_batch_size", "4", "--train.warmup_steps", "1",
        "--eval.every_steps", "0", "--eval.holdout_episodes", "1", "--checkpoint.every_steps", "2",
        "--logging.every_steps", "1", "--logging.wandb_mode", "offline", "--data.seq_len", "512",
    ]))  # fmt: skip
    result = trainer.train(cfg)
    assert result.status == "completed" and result.checkpoint is not None
    return run


@pytest.fixture(scope="session")
def policy_run(tmp_path_factory) -> Path:
    return train_tiny_run(tmp_path_factory.getbasetemp())
