"""Checkpoints: layout, exact round trip of weights/optimizer/scheduler/RNG on a tiny Emu3, atomicity under
failures mid-write, pruning, and the SIGTERM flag."""

import json
import os
import random
import signal

import numpy as np
import pytest
import torch
from transformers import Emu3ForCausalLM, Emu3TextConfig

from omnisat_train.training import checkpoint as ckpt
from omnisat_train.training.checkpoint import (
    TrainingProgress,
    find_latest_checkpoint,
    list_checkpoints,
    load_training_state,
    read_manifest,
    save_checkpoint,
)
from omnisat_train.training.config import TrainConfig
from omnisat_train.training.preemption import PREEMPTED_EXIT_CODE, PreemptionHandler


@pytest.fixture
def accelerator():
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state(reset_partial_state=True)
    yield Accelerator(cpu=True)
    AcceleratorState._reset_state(reset_partial_state=True)


def make_run(accelerator, seed):
    """A tiny Emu3 with AdamW and the recipe's warmup + cosine schedule, prepared by accelerate."""
    torch.manual_seed(seed)
    config = Emu3TextConfig(
        vocab_size=128, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=64, attention_dropout=0.0, pad_token_id=0,
        bos_token_id=1, eos_token_id=2,
    )  # fmt: skip
    model = Emu3ForCausalLM(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.1)
    train = TrainConfig(warmup_steps=2, max_steps=10)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: train.lr_multiplier(s, 2, 10))
    return accelerator.prepare(model, optimizer, schedule)


def train_steps(model, optimizer, scheduler, n):
    """n steps on batches drawn from the global RNGs, so a wrong RNG restore changes the losses."""
    losses = []
    for _ in range(n):
        batch = torch.randint(3, 128, (2, 16))
        keep = torch.rand(2, 16) < 0.5 + 0.1 * np.random.rand() + 0.1 * random.random()
        labels = torch.where(keep, batch, -100)
        loss = model(input_ids=batch, labels=labels, use_cache=False).loss
        loss.backward()
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        losses.append(loss.item())
    return losses


def save(run_dir, accelerator, model, optimizer, scheduler, step, **kwargs):
    progress = TrainingProgress(step=step, tokens_seen=32 * step, wandb_run_id="abc123",
                                data_state={"robosuite": {"shard": 3, "offset": step}})  # fmt: skip
    return save_checkpoint(run_dir, accelerator=accelerator, model=model, optimizer=optimizer, scheduler=scheduler,
                           progress=progress, **kwargs)  # fmt: skip


def test_round_trip_resumes_exactly(tmp_path, accelerator):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    train_steps(model, optimizer, scheduler, 3)
    tokenizer_dir = tmp_path / "omnisat_tokenizer"
    tokenizer_dir.mkdir()
    (tokenizer_dir / "tokenizer.json").write_text('{"vocab": 2048}')
    path = save(
        tmp_path / "run", accelerator, model, optimizer, scheduler, step=3,
        extra_files={
            "action_vocab.json": {"first_id": 128, "size": 64, "content_hash": "f00d"},
            "omnisat_tokenizer": tokenizer_dir,
            "norm_stats.json": {"robosuite": {"mean": [0.0, 1.0], "std": [1.0, 2.0]}},
            "README.txt": "written by a test",
            "writer_output.dat": lambda dest: dest.write_bytes(b"\x00\x01"),
        },
        run_config={"name": "test", "train": {"lr": 3e-3}},
        action_tokenizer_hash="f00d",
    )  # fmt: skip
    saved_opt = {k: v.clone() for k, v in optimizer.state_dict()["state"][0].items()}
    saved_sched = scheduler.state_dict()
    expected_losses = train_steps(model, optimizer, scheduler, 4)
    expected_draws = (random.random(), float(np.random.rand()), torch.rand(3))

    # Layout.
    assert path == tmp_path / "run" / "checkpoints" / "000003"
    assert sorted(p.name for p in path.parent.iterdir()) == [
        "000003"
    ]  # no `last` link: the scan is the truth
    pm, ts = path / "pretrained_model", path / "training_state"
    for name in ("config.json", "model.safetensors", "train_config.json", "omnisat_checkpoint.json",
                 "action_vocab.json", "omnisat_tokenizer/tokenizer.json", "norm_stats.json", "README.txt"):  # fmt: skip
        assert (pm / name).is_file(), name
    assert (pm / "writer_output.dat").read_bytes() == b"\x00\x01"
    for name in ("progress.json", "scheduler_state.json", "optimizer_state.safetensors",
                 "optimizer_param_groups.json", "rng_state_rank0.safetensors", "data_state_rank0.json"):  # fmt: skip
        assert (ts / name).is_file(), name
    assert not [p for p in path.rglob("*") if p.suffix in (".pkl", ".pt", ".bin", ".pth")]  # no pickle
    manifest = read_manifest(path)
    assert manifest["step"] == 3 and manifest["action_tokenizer_content_hash"] == "f00d"
    assert "omnisat_tokenizer" in manifest["extra_files"]
    reloaded = Emu3ForCausalLM.from_pretrained(pm)  # the inference path: plain from_pretrained
    assert reloaded.config.hidden_size == 32

    # A fresh run (different init, different RNG state) picks up exactly where the checkpoint was.
    model2, optimizer2, scheduler2 = make_run(accelerator, seed=123)
    torch.manual_seed(99), np.random.seed(99), random.seed(99)
    assert find_latest_checkpoint(tmp_path / "run") == path
    progress = load_training_state(path, accelerator=accelerator, model=model2, optimizer=optimizer2,
                                   scheduler=scheduler2)  # fmt: skip
    assert progress == TrainingProgress(step=3, tokens_seen=96, wandb_run_id="abc123",
                                        data_state={"robosuite": {"shard": 3, "offset": 3}})  # fmt: skip
    for key, value in optimizer2.state_dict()["state"][0].items():
        assert torch.equal(value, saved_opt[key]), key
    assert optimizer2.state_dict()["param_groups"][0]["betas"] == (0.9, 0.95)
    assert scheduler2.state_dict() == saved_sched
    assert train_steps(model2, optimizer2, scheduler2, 4) == expected_losses
    draws = (random.random(), float(np.random.rand()), torch.rand(3))
    assert draws[:2] == expected_draws[:2] and torch.equal(draws[2], expected_draws[2])


@pytest.mark.parametrize("fail_in", ["pretrained_model", "training_state"])
def test_a_failure_mid_write_leaves_the_previous_checkpoint(tmp_path, accelerator, monkeypatch, fail_in):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    run = tmp_path / "run"
    first = save(run, accelerator, model, optimizer, scheduler, step=1)
    first_weights = (first / "pretrained_model" / "model.safetensors").read_bytes()
    train_steps(model, optimizer, scheduler, 1)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    if fail_in == "pretrained_model":
        extra = {"action_vocab.json": {"first_id": 1}, "omnisat_tokenizer": boom}
    else:
        extra = {}
        monkeypatch.setattr(ckpt, "save_rng_state", boom)
    with pytest.raises(OSError, match="disk full"):
        save(run, accelerator, model, optimizer, scheduler, step=2, extra_files=extra)

    # The partial write is invisible: latest is still step 1, intact.
    assert (run / "checkpoints" / ".tmp-000002").is_dir()
    assert not (run / "checkpoints" / "000002").exists()
    assert list_checkpoints(run) == [first] and find_latest_checkpoint(run) == first
    assert (first / "pretrained_model" / "model.safetensors").read_bytes() == first_weights
    monkeypatch.undo()

    # The next save cleans the leftovers and commits.
    second = save(run, accelerator, model, optimizer, scheduler, step=2)
    assert find_latest_checkpoint(run) == second
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000001", "000002"]


def test_keep_last_prunes_and_resaving_a_step_replaces_it(tmp_path, accelerator):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    run = tmp_path / "run"
    for step in (1, 2, 3, 4):
        save(run, accelerator, model, optimizer, scheduler, step=step, keep_last=2)
    assert [p.name for p in list_checkpoints(run)] == ["000003", "000004"]
    train_steps(model, optimizer, scheduler, 1)
    again = save(run, accelerator, model, optimizer, scheduler, step=4, keep_last=2)
    assert (
        json.loads((again / "training_state" / "data_state_rank0.json").read_text())["robosuite"]["offset"]
        == 4
    )
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000003", "000004"]
    # A crash between the two renames of a replacement: the old copy was moved aside whole, so the next save
    # puts it back instead of losing the step.
    os.rename(again, run / "checkpoints" / ".replaced-000004")
    assert find_latest_checkpoint(run).name == "000003"
    save(run, accelerator, model, optimizer, scheduler, step=5, keep_last=2)
    assert [p.name for p in list_checkpoints(run)] == ["000004", "000005"]


def test_bad_inputs_are_clear_errors(tmp_path, accelerator):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    run = tmp_path / "run"
    with pytest.raises(ValueError, match=r"extra file name '\.\./escape'"):
        save(run, accelerator, model, optimizer, scheduler, step=1, extra_files={"../escape": "x"})
    with pytest.raises(ValueError, match=r"extra file name 'config\.json'"):
        save(run, accelerator, model, optimizer, scheduler, step=1, extra_files={"config.json": {}})
    with pytest.raises(TypeError, match="data_state must be json-able"):
        save_checkpoint(run, accelerator=accelerator, model=model,
                        progress=TrainingProgress(step=1, data_state={"t": torch.ones(1)}))  # fmt: skip
    assert find_latest_checkpoint(run) is None
    path = save(run, accelerator, model, optimizer, scheduler, step=1)
    meta = json.loads((path / "training_state" / "progress.json").read_text())
    (path / "training_state" / "progress.json").write_text(json.dumps({**meta, "world_size": 2}))
    with pytest.raises(ValueError, match="written by 2 process"):
        load_training_state(path, accelerator=accelerator, model=model, optimizer=optimizer)
    with pytest.raises(FileNotFoundError, match="not a complete checkpoint"):
        load_training_state(tmp_path, accelerator=accelerator, model=model)


def test_sigterm_sets_the_flag_and_handlers_are_restored():
    before = signal.getsignal(signal.SIGTERM)
    with PreemptionHandler() as preempt:
        assert not preempt.requested and not preempt.should_stop()
        os.kill(os.getpid(), signal.SIGTERM)
        assert preempt.requested and preempt.signal_name == "SIGTERM" and preempt.should_stop()
        os.kill(os.getpid(), signal.SIGUSR1)  # a second signal keeps the first one's name
        assert preempt.signal_name == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is before
    with PreemptionHandler(signals=(signal.SIGUSR1,)) as preempt:
        os.kill(os.getpid(), signal.SIGUSR1)
        assert preempt.signal_name == "SIGUSR1"
    assert PREEMPTED_EXIT_CODE == 75


CORRUPTIONS = {
    "truncated": lambda b: b[: len(b) // 2],
    "garbage": lambda b: b"\x93\x00garbage\xff" * 8,
    "invalid utf-8": lambda b: b"\xff\xfe\xfa" + b[3:],
    "empty": lambda b: b"",
}
STATE_FILES = ("progress.json", "scheduler_state.json", "optimizer_state.safetensors",
               "optimizer_param_groups.json", "rng_state_rank0.safetensors", "data_state_rank0.json")  # fmt: skip


@pytest.mark.parametrize("how", sorted(CORRUPTIONS))
@pytest.mark.parametrize("name", [*STATE_FILES, "model.safetensors", "omnisat_checkpoint.json"])
def test_every_corrupt_checkpoint_file_is_an_error_naming_it(tmp_path, accelerator, name, how):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    path = save(tmp_path / "run", accelerator, model, optimizer, scheduler, step=1)
    target = path / ("training_state" if name in STATE_FILES else "pretrained_model") / name
    target.write_bytes(CORRUPTIONS[how](target.read_bytes()))
    with pytest.raises(ckpt.CheckpointError, match=rf"{target.name}: cannot load it"):
        if name == "omnisat_checkpoint.json":
            read_manifest(path)
        else:
            load_training_state(path, accelerator=accelerator, model=model, optimizer=optimizer,
                                scheduler=scheduler)  # fmt: skip


def test_a_json_member_without_its_keys_names_the_file(tmp_path, accelerator):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    path = save(tmp_path / "run", accelerator, model, optimizer, scheduler, step=1)
    for name in ("progress.json", "optimizer_param_groups.json"):
        f = path / "training_state" / name
        good = f.read_text()
        f.write_text(json.dumps({"unrelated": 1}))
        with pytest.raises(ckpt.CheckpointError, match=rf"{name}: cannot load it"):
            load_training_state(path, accelerator=accelerator, model=model, optimizer=optimizer)
        f.write_text(good)


def test_the_newest_checkpoint_is_found_by_scan_and_an_old_last_link_goes(tmp_path, accelerator):
    """No second commit point: a kill after the rename can leave nothing behind. A `last` link of an older
    version (possibly one checkpoint behind) is removed by the next save, never followed."""
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    run = tmp_path / "run"
    save(run, accelerator, model, optimizer, scheduler, step=1)
    os.symlink("000001", run / "checkpoints" / "last")
    second = save(run, accelerator, model, optimizer, scheduler, step=2)
    assert find_latest_checkpoint(run) == second
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000001", "000002"]


def test_a_deepspeed_state_is_only_unpickled_when_trusted(tmp_path, accelerator, monkeypatch):
    model, optimizer, scheduler = make_run(accelerator, seed=0)
    path = save(tmp_path / "run", accelerator, model, optimizer, scheduler, step=1)
    monkeypatch.setattr(ckpt, "_is_deepspeed_engine", lambda acc, m: True)
    with pytest.raises(
        ckpt.CheckpointError, match=r"torch.load.weights_only=False.*trust_foreign_deepspeed_state"
    ):
        load_training_state(path, accelerator=accelerator, model=model, trust_deepspeed_state=False)
