"""A run under hostile conditions: a second run on the same directory, settings changed on resume, a 2048-id
action vocabulary with wandb on, and SIGTERM to the whole process tree under ``accelerate launch``."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from omnisat_train.smoke.prepare import with_smoke_data
from omnisat_train.training import trainer
from omnisat_train.training.config import TrainConfig
from omnisat_train.training.metrics import read_metrics_jsonl
from omnisat_train.training.registry import parse_cli
from omnisat_train.training.run_lock import RunDirectoryInUse, RunLock

# The shrunk smoke config of the trainer tests (the smoke build itself is conftest's session fixture).
from tests.training.test_trainer import ROOT, STEPS, sigterm_at, smoke_cfg

# ---- one run per run directory --------------------------------------------------------------------------------


def test_a_second_run_on_a_live_run_directory_is_refused(smoke_dir, tmp_path):
    run_dir = tmp_path / "cpu_smoke"
    with RunLock(run_dir):  # a first run, alive: this process holds the lock through another open file
        with pytest.raises(RunDirectoryInUse, match=rf"in use by another run \(pid {os.getpid()} on host "):
            trainer.train(smoke_cfg(smoke_dir, tmp_path))
        with pytest.raises(RunDirectoryInUse):  # --resume is refused just the same
            trainer.train(smoke_cfg(smoke_dir, tmp_path, "--resume"))
    assert not (run_dir / "metrics.jsonl").exists() and not (run_dir / "checkpoints").exists()
    # Released: the run now starts (and releases the lock again when it ends).
    result = trainer.train(smoke_cfg(smoke_dir, tmp_path, "--train.max_steps", "1"))
    assert result.status == "completed"
    assert RunLock(run_dir).acquire().held


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    code = "import sys, time; from omnisat_train.training.run_lock import RunLock; lock = RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)"
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirectoryInUse, match=rf"pid {holder.pid} on host"):
            RunLock(tmp_path).acquire()
    finally:
        holder.kill()  # kill -9: the kernel drops the flock with the process
        holder.wait()
    lock = RunLock(tmp_path).acquire()
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    lock.release()


# ---- settings changed on resume -------------------------------------------------------------------------------


def test_resume_applies_safe_changes_and_refuses_breaking_ones(smoke_dir, tmp_path):
    first = trainer.train(smoke_cfg(smoke_dir, tmp_path), on_step=sigterm_at(2))
    assert first.status == "preempted" and first.step == 2

    for args, key in ((("--data.seq_len", "256"), "data.seq_len"), (("--train.seed", "7"), "train.seed"),
                      (("--model.hidden_size", "64"), "model.hidden_size"),
                      (("--train.micro_batch_size", "1", "--train.global_batch_size", "2"), "train.micro_batch_size"),
                      (("--data.num_workers", "1"), "data.num_workers")):  # fmt: skip
        with pytest.raises(ValueError, match=rf"break an exact resume: .*{key}"):
            trainer.train(smoke_cfg(smoke_dir, tmp_path, "--resume", *args))

    # A new peak lr (and weight decay) on resume is applied from the first resumed step on (the restored
    # optimizer and scheduler would otherwise keep the old one).
    second = trainer.train(
        smoke_cfg(smoke_dir, tmp_path, "--resume", "--train.lr", "0.01", "--train.weight_decay", "0")
    )
    assert second.status == "completed" and second.step == STEPS
    lrs = {r["step"]: r["optim/lr"] for r in read_metrics_jsonl(tmp_path / "cpu_smoke" / "metrics.jsonl")
           if "optim/lr" in r}  # fmt: skip
    schedule = TrainConfig(warmup_steps=1, max_steps=STEPS)
    assert lrs[2] == pytest.approx(1e-3 * schedule.lr_multiplier(2, 1, STEPS))  # cpu_smoke's lr, before
    assert lrs[3] == pytest.approx(1e-2 * schedule.lr_multiplier(3, 1, STEPS))  # the new one, after
    saved = json.loads((second.checkpoint / "pretrained_model" / "train_config.json").read_text())
    assert saved["train"]["lr"] == 0.01


# ---- a real-size action vocabulary with wandb on --------------------------------------------------------------


def test_a_2048_id_action_vocabulary_starts_with_wandb_offline(smoke_dir, tmp_path):
    """The default OmniSAT vocabulary (2048) is over wandb's 512-bin histogram limit; the run-start logging
    bins it instead of crashing before step 1."""
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.smoke.build import SMOKE_SPECS, smoke_omnisat_config
    from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer

    specs = load_embodiment_specs(SMOKE_SPECS)
    data = [EmbodimentData(n, [e.actions for e in read_spec_episodes(s)], s.layout) for n, s in specs.items()]
    config = dataclasses.replace(smoke_omnisat_config(), bpe_vocab_size=2048, bpe_train_chunks=4000)
    tok = OmniSATTokenizer.fit(data, config=config, progress=False)
    assert tok.vocab_size == 2048

    cfg = smoke_cfg(smoke_dir, tmp_path, "--train.max_steps", "1", action_tokenizer=tok)
    result = trainer.train(cfg, action_tokenizer=tok)
    assert result.status == "completed" and math.isfinite(result.losses[0])
    start = next(r for r in read_metrics_jsonl(tmp_path / "cpu_smoke" / "metrics.jsonl") if r["step"] == 0)
    assert start["tokenizer/vocab_size"] == 2048 and 0 < start["codebook/usage/action/robot"] <= 1
    assert list((tmp_path / "cpu_smoke" / "wandb").glob("offline-run-*/run-*.wandb"))


# ---- SIGTERM to the process tree under accelerate launch ------------------------------------------------------


def _launch_args(tmp_path: Path, smoke_dir: Path) -> list[str]:
    return ["--output_dir", str(tmp_path), "--data.shard_dir", str(smoke_dir), "--train.max_steps", "500",
            "--train.micro_batch_size", "2", "--train.global_batch_size", "2", "--data.seq_len", "512",
            "--eval.every_steps", "0", "--checkpoint.every_steps", "1000", "--logging.every_steps", "1",
            "--logging.wandb_mode", "offline"]  # fmt: skip


def _launch(tmp_path: Path, smoke_dir: Path, launcher: list[str]) -> subprocess.Popen:
    args = _launch_args(tmp_path, smoke_dir)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ACCELERATE_USE_CPU": "true"}
    cmd = [*launcher, "--num_processes", "1", "--num_machines", "1", "--mixed_precision", "no",
           "--dynamo_backend", "no", str(ROOT / "recipes" / "emu3_finetune.py"), *args]  # fmt: skip
    # Its own process group, as a batch job step is: the test signals the whole group, as scancel does.
    return subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _wait_for_step(metrics: Path, proc: subprocess.Popen, step: int, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        if metrics.is_file() and any(r.get("step", 0) >= step for r in read_metrics_jsonl(metrics)):
            return
        time.sleep(0.5)
    raise TimeoutError(f"no step {step} in {metrics} after {timeout} s")


@pytest.mark.slow
@pytest.mark.parametrize("via", ["accelerate", "launcher"])
def test_sigterm_to_the_process_group_under_accelerate_launch(smoke_dir, tmp_path, via):
    """``scancel`` / ``docker stop``: SIGTERM to every process of the job. Plain ``accelerate launch`` kills the
    trainer's wandb service and SIGKILLs the trainer 5 s later; the checkpoint must land anyway (wandb errors are
    survived), though accelerate reports the status as its own. The project's launcher keeps wandb alive and
    passes the trainer's 75 through."""
    launcher = (
        [sys.executable, "-m", "accelerate.commands.launch"]
        if via == "accelerate"
        else [sys.executable, "-m", "omnisat_train.training.launcher"]
    )
    proc = _launch(tmp_path, smoke_dir, launcher)
    run = tmp_path / "cpu_smoke"
    _wait_for_step(run / "metrics.jsonl", proc, step=2)
    os.killpg(proc.pid, signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    checkpoints = sorted((run / "checkpoints").glob("[0-9]*"))
    assert checkpoints and (checkpoints[-1] / "training_state" / "progress.json").is_file(), stderr[-3000:]
    step = int(checkpoints[-1].name)
    assert step >= 2
    if via == "launcher":
        assert proc.returncode == 75, stderr[-3000:]
        assert "wandb stopped working" not in stderr
    else:
        assert proc.returncode in (1, 143)  # accelerate's own rewriting of the status (documented)

    # Requeued: the same command with --resume continues from that checkpoint.
    resumed = trainer.train(
        with_smoke_data(
            parse_cli([*_launch_args(tmp_path, smoke_dir), "--resume", "--train.max_steps", str(step + 1)])
        )
    )
    assert resumed.status == "completed" and resumed.step == step + 1 and len(resumed.losses) == 1
