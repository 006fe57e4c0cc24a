"""The training loop on the bundled real smoke data (Bridge frames + MediaPipe hand keypoints), single process:
exact resume after SIGTERM, the checkpoint tree, metrics and offline wandb files, held-back evaluation, NaN
handling, loading a local checkpoint directory, and a second action tokenizer with its own shards."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from omnisat_train.smoke.prepare import with_smoke_data
from omnisat_train.training import step as step_module
from omnisat_train.training import trainer
from omnisat_train.training.checkpoint import find_latest_checkpoint, read_manifest
from omnisat_train.training.metrics import read_metrics_jsonl
from omnisat_train.training.model import build_model, load_decoder
from omnisat_train.training.registry import parse_cli

ROOT = Path(__file__).resolve().parents[2]
STEPS = 4


def smoke_cfg(smoke_dir: Path, out: Path, *args: str, action_tokenizer=None):
    """cpu_smoke, shrunk: 4 steps of 2 micro-batches x 2 packed rows of 512 tokens, one episode per embodiment
    held back, metrics every step, checkpoints every 2 steps; on the smoke shards (of ``action_tokenizer``)."""
    return with_smoke_data(parse_cli([
        "--output_dir", str(out), "--data.shard_dir", str(smoke_dir), "--train.max_steps", str(STEPS),
        "--train.micro_batch_size", "2", "--train.global_batch_size", "4", "--train.warmup_steps", "1",
        "--eval.every_steps", "0", "--eval.holdout_episodes", "1", "--checkpoint.every_steps", "2",
        "--logging.every_steps", "1", "--logging.wandb_mode", "offline", "--data.seq_len", "512", *args,
    ]), action_tokenizer)  # fmt: skip


def sigterm_at(step: int):
    """An on_step callback that sends this process SIGTERM (what Slurm sends before preemption) after ``step``."""

    def hook(report: trainer.StepResult) -> None:
        if report.applied and report.step == step:
            os.kill(os.getpid(), signal.SIGTERM)

    return hook


@pytest.fixture(scope="module")
def straight(smoke_dir, tmp_path_factory) -> trainer.TrainResult:
    """4 uninterrupted steps, evaluated on the held-back episodes at the end."""
    out = tmp_path_factory.mktemp("straight")
    return trainer.train(
        smoke_cfg(smoke_dir, out, "--eval.every_steps", str(STEPS), "--eval.plot_episodes", "1")
    )


def test_sigterm_then_resume_continues_exactly(smoke_dir, tmp_path, straight):
    assert straight.status == "completed" and straight.step == STEPS
    assert all(math.isfinite(x) for x in straight.losses) and straight.losses[-1] < straight.losses[0]

    first = trainer.train(smoke_cfg(smoke_dir, tmp_path), on_step=sigterm_at(2))
    assert first.status == "preempted" and first.step == 2 and "SIGTERM" in first.message
    assert (
        first.checkpoint.name == "000002"
        and (first.checkpoint / "training_state" / "progress.json").is_file()
    )

    second = trainer.train(smoke_cfg(smoke_dir, tmp_path, "--resume"))
    assert second.status == "completed" and second.step == STEPS
    # Exact: model, optimizer, scheduler, RNG and the loader position all came back.
    assert first.losses + second.losses == straight.losses
    a = load_file(straight.checkpoint / "pretrained_model" / "model.safetensors")
    b = load_file(second.checkpoint / "pretrained_model" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    # One JSONL record per step (the interrupted run's records after its checkpoint would be dropped), the same
    # values as the straight run, and the same wandb run resumed.
    records = [r for r in read_metrics_jsonl(tmp_path / "cpu_smoke" / "metrics.jsonl") if "loss/total" in r]
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))
    assert [r["loss/total"] for r in records] == pytest.approx(straight.losses, rel=0, abs=0)
    progress = json.loads((second.checkpoint / "training_state" / "progress.json").read_text())
    first_progress = json.loads((first.checkpoint / "training_state" / "progress.json").read_text())
    assert progress["wandb_run_id"] == first_progress["wandb_run_id"] is not None
    runs = list((tmp_path / "cpu_smoke" / "wandb").glob("offline-run-*"))
    # offline-run-<time>-<id>; wandb appends "-1" when the resumed run starts in the same second.
    same_run = re.compile(rf"offline-run-\d{{8}}_\d{{6}}-{progress['wandb_run_id']}(-\d+)?")
    assert runs and all(same_run.fullmatch(r.name) for r in runs), [r.name for r in runs]

    # Resuming a finished run does nothing; a fresh start in its directory is refused (it would mix two runs).
    again = trainer.train(smoke_cfg(smoke_dir, tmp_path, "--resume"))
    assert again.status == "completed" and again.step == STEPS and again.losses == []
    assert again.checkpoint == second.checkpoint
    with pytest.raises(FileExistsError, match="--resume"):
        trainer.train(smoke_cfg(smoke_dir, tmp_path))


#: The shrunk smoke run's loss trace, measured before the trainer redesign (the old loop.py) and pinned: the
#: restructured trainer must train exactly the same batches to exactly the same losses. Re-pinned 2026-12-22 when
#: the RVQ codeword search left BLAS (its fitted codes moved on near-ties; see omnisat_train/tokenizer/rvq.py).
#: Re-pinned 2026-12-24 for ``short_fit="curvature"``: the smoke robot's 5-step chunks on a 6-control-point spline
#: are now fitted with the least bending (with ``short_fit="ridge"`` the earlier trace comes back exactly).
PINNED_TRACE = [10.166277408599854, 10.004873275756836, 9.769581317901611, 9.54523229598999]


def test_the_smoke_trace_is_pinned(straight):
    assert straight.losses == pytest.approx(PINNED_TRACE, rel=1e-6, abs=0)


def test_checkpoint_tree_loads_for_inference(straight):
    from transformers import Emu3ForCausalLM, PreTrainedTokenizerFast

    from omnisat_train.core.generation import predict_actions
    from omnisat_train.core.vocab import ActionVocab
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    ckpt = straight.checkpoint
    assert ckpt.name == f"{STEPS:06d}" and find_latest_checkpoint(ckpt.parents[1]) == ckpt
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["000002", "000004"]  # keep_last=2
    files = {p.relative_to(ckpt).as_posix() for p in ckpt.rglob("*") if p.is_file()}
    assert {
        "pretrained_model/config.json", "pretrained_model/model.safetensors",
        "pretrained_model/train_config.json", "pretrained_model/omnisat_checkpoint.json",
        "pretrained_model/action_vocab.json", "pretrained_model/action_tokenizer/tokenizer_config.json",
        "pretrained_model/text_tokenizer/tokenizer.json",
        "pretrained_model/norm_stats/robot.json", "pretrained_model/norm_stats/human.json",
        "training_state/progress.json", "training_state/scheduler_state.json",
        "training_state/optimizer_state.safetensors", "training_state/optimizer_param_groups.json",
        "training_state/rng_state_rank0.safetensors", "training_state/data_state_rank0.json",
    } <= files  # fmt: skip
    assert not any(f.endswith((".pt", ".pkl", ".bin")) for f in files)  # no pickle anywhere
    progress = json.loads((ckpt / "training_state" / "progress.json").read_text())
    assert progress["step"] == STEPS and progress["world_size"] == 1 and progress["nonfinite_total"] == 0
    data_state = json.loads((ckpt / "training_state" / "data_state_rank0.json").read_text())
    assert data_state["loader"]["batches_seen"] == 2 * STEPS  # GA 2 micro-batches per step

    # pretrained_model/ is everything inference needs, checked against each other on load.
    pm = ckpt / "pretrained_model"
    model = Emu3ForCausalLM.from_pretrained(pm).eval()
    action = load_action_tokenizer(pm / "action_tokenizer")
    vocab = ActionVocab.from_pretrained(pm, action_tokenizer=action, model=model)
    assert read_manifest(ckpt)["action_tokenizer_content_hash"] == action.content_hash == vocab.content_hash
    text = PreTrainedTokenizerFast.from_pretrained(pm / "text_tokenizer")
    assert (
        text.convert_tokens_to_ids("<|action start|>") == vocab.action_start_id
    )  # tokenizer ids = model ids
    prompt = torch.tensor([[text.bos_token_id, vocab.embodiment_tag_id("human")]])
    pred = predict_actions(model, prompt, vocab, action, "human", horizon=30, max_new_tokens=8)
    assert pred.actions.shape == (1, 30, 60) and np.isfinite(pred.actions).all()


def test_structured_eval_decodes_every_packet(smoke_dir, tmp_path, straight):
    """Two steps leave the model far from emitting well-formed packets by itself (the plain eval's invalid fraction);
    under the packet grammar every held-back packet decodes strictly."""
    run = trainer.train(smoke_cfg(smoke_dir, tmp_path, "--train.max_steps", "2", "--eval.every_steps", "2",
                               "--eval.structured"))  # fmt: skip
    assert run.status == "completed" and run.eval["step"] == 2
    for emb in ("robot", "human"):
        assert run.eval[f"eval/invalid_frac/{emb}"] == 0.0 and run.eval[f"eval/chunks/{emb}"] >= 2
        assert math.isfinite(run.eval[f"eval/mae/{emb}"])
    assert (
        straight.eval["eval/invalid_frac/robot"] > 0
    )  # unconstrained, the same tiny model's packets are not


def test_metrics_jsonl_and_offline_wandb_files(straight):
    run = straight.run_dir
    records = read_metrics_jsonl(run / "metrics.jsonl")
    keys = set().union(*records)
    for emb in ("robot", "human"):
        assert {f"data/ratio/{emb}", f"data/target/{emb}", f"data/tokens/{emb}"} <= keys
        if any(r.get(f"data/ratio/{emb}", 0) > 0 for r in records):  # per-embodiment terms once it was drawn
            assert {f"loss/act/{emb}", f"acc/act/{emb}"} <= keys
        assert {
            f"eval/mae/{emb}",
            f"eval/acc/{emb}",
            f"eval/invalid_frac/{emb}",
            f"eval/trajectory/{emb}",
        } <= keys
        assert f"tokenizer/act_tokens_per_chunk/{emb}" in keys and f"codebook/usage/action/{emb}" in keys
    assert {"loss/total", "loss/vis/robot", "optim/lr", "optim/grad_norm", "perf/tokens_per_s",
            "perf/samples_per_s", "perf/packing_efficiency", "perf/tflops_per_device", "perf/step_s",
            "health/nonfinite_steps", "loss/act/robot"} <= keys  # fmt: skip
    assert "perf/mfu" not in keys  # no peak FLOP/s is known for a CPU: achieved FLOP/s only
    steps = [r for r in records if "loss/total" in r]
    assert [r["step"] for r in steps] == list(range(1, STEPS + 1))
    assert [r["loss/total"] for r in steps] == straight.losses
    assert all(0 < r["perf/packing_efficiency"] <= 1 and r["perf/tokens_per_s"] > 0 for r in steps)
    # The warmup (1 step) then cosine to 0 at step 4, per applied optimizer step.
    lr = [r["optim/lr"] for r in steps]
    assert lr[0] == pytest.approx(1e-3) and lr[-1] == pytest.approx(0.0, abs=1e-12) and lr == sorted(lr)[::-1]
    last = steps[-1]
    assert last["data/ratio/robot"] + last["data/ratio/human"] == pytest.approx(1.0)
    assert (last["data/target/robot"], last["data/target/human"]) == pytest.approx((0.8, 0.2))  # 4:1

    ev = straight.eval
    assert ev["step"] == STEPS and ev["eval/chunks/robot"] == 2 and ev["eval/chunks/human"] >= 2
    assert 0 <= ev["eval/invalid_frac/robot"] <= 1 and 0 <= ev["eval/acc/human"] <= 1
    assert 0 < ev["eval/mae/robot"] < 1.0  # metres/radians of Bridge deltas: finite and of the data's scale
    png = [r["eval/trajectory/human"] for r in records if "eval/trajectory/human" in r]
    assert png and (run / png[0]).stat().st_size > 1000

    wandb_runs = list((run / "wandb").glob("offline-run-*"))
    assert len(wandb_runs) == 1 and list(wandb_runs[0].glob("run-*.wandb"))
    assert json.loads((run / "train_config.json").read_text())["name"] == "cpu_smoke"


def test_nonfinite_steps_are_skipped_and_a_streak_stops_with_a_checkpoint(smoke_dir, tmp_path, monkeypatch):
    real = step_module.vla_loss
    calls = {"n": 0}
    bad_attempts: set[int] = set()

    def poisoned(model, batch, counts, config=None, *, grad_divisor=1):
        out = real(model, batch, counts, config, grad_divisor=grad_divisor)
        attempt = calls["n"] // 2  # two micro-batches per step attempt; poison the first of a bad attempt
        if attempt in bad_attempts and calls["n"] % 2 == 0:
            out.loss = out.loss * float("nan")
            out.share = out.share * float("nan")
        calls["n"] += 1
        return out

    monkeypatch.setattr(step_module, "vla_loss", poisoned)

    # One bad attempt: skipped, the weights do not move, training goes on to the last step.
    bad_attempts.add(1)
    snapshots: list[torch.Tensor] = []
    run = trainer.Trainer(
        smoke_cfg(smoke_dir, tmp_path / "one", "--train.max_steps", "3"),
        on_step=lambda report: snapshots.append(run.model.lm_head.weight.detach().clone()),
    )
    result = run.train()
    run.lock.release()
    assert result.status == "completed" and result.step == 3 and len(result.losses) == 4
    assert math.isnan(result.losses[1]) and all(
        math.isfinite(x) for i, x in enumerate(result.losses) if i != 1
    )
    assert torch.equal(snapshots[1], snapshots[0]) and not torch.equal(snapshots[2], snapshots[1])
    assert run.scheduler.last_epoch == 3  # the schedule counts applied steps only
    records = read_metrics_jsonl(result.run_dir / "metrics.jsonl")
    assert max(r.get("health/nonfinite_steps", 0) for r in records) == 1

    # Bad from the second attempt on, patience 2: stop with a message and a checkpoint of the good weights.
    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()
    calls["n"] = 0
    bad_attempts.clear()
    bad_attempts.update(range(1, 100))
    result = trainer.train(smoke_cfg(smoke_dir, tmp_path / "streak", "--train.nonfinite_patience", "2"))
    assert (
        result.status == "nonfinite" and result.step == 1 and "2 non-finite steps in a row" in result.message
    )
    assert result.checkpoint.name == "000001"
    progress = json.loads((result.checkpoint / "training_state" / "progress.json").read_text())
    assert progress["nonfinite_total"] == 2 and progress["nonfinite_streak"] == 2
    weights = load_file(result.checkpoint / "pretrained_model" / "model.safetensors")
    assert all(torch.isfinite(w).all() for w in weights.values())


def test_local_checkpoint_directory_is_the_same_code_path(smoke_dir, tmp_path, straight):
    """A random Emu3 saved with save_pretrained and loaded through model.path trains exactly like the run that
    built it in memory (same weights, same vocab extension, same losses)."""
    from transformers import AutoTokenizer

    cfg = smoke_cfg(smoke_dir, tmp_path)
    torch.manual_seed(cfg.train.seed)  # what the run does before building its random model
    text = AutoTokenizer.from_pretrained(smoke_dir / "text_tokenizer")
    build_model(cfg.model, text).save_pretrained(tmp_path / "emu3-tiny")
    assert json.loads((tmp_path / "emu3-tiny" / "config.json").read_text())["model_type"] == "emu3_text_model"

    result = trainer.train(smoke_cfg(smoke_dir, tmp_path, "--model.path", str(tmp_path / "emu3-tiny")),
                        on_step=sigterm_at(2))  # fmt: skip
    assert result.losses == straight.losses[:2]


def test_another_action_tokenizer_gets_its_own_shards(smoke_dir, tmp_path):
    """The loop takes any ActionTokenizer; the smoke episodes are pretokenized for it, keyed by content hash."""
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.smoke.build import SMOKE_SPECS, smoke_omnisat_config
    from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer

    specs = load_embodiment_specs(SMOKE_SPECS)
    data = [EmbodimentData(n, [e.actions for e in read_spec_episodes(s)], s.layout) for n, s in specs.items()]
    other = OmniSATTokenizer.fit(
        data, config=dataclasses.replace(smoke_omnisat_config(), seed=1), progress=False
    )
    default = json.loads((smoke_dir / "smoke.json").read_text())["artifacts"]["action_tokenizer_hash"]
    assert other.content_hash != default

    result = trainer.train(smoke_cfg(smoke_dir, tmp_path, action_tokenizer=other), action_tokenizer=other,
                           on_step=sigterm_at(1))  # fmt: skip
    assert result.step == 1 and math.isfinite(result.losses[0])
    own = smoke_dir / "tokenized" / other.content_hash
    for emb in ("robot", "human"):
        meta = json.loads((own / "shards" / emb / "meta.json").read_text())
        assert meta["action_tokenizer_hash"] == other.content_hash
    assert read_manifest(result.checkpoint)["action_tokenizer_content_hash"] == other.content_hash
    vocab = json.loads((result.checkpoint / "pretrained_model" / "action_vocab.json").read_text())
    assert vocab["size"] == other.vocab_size and vocab["content_hash"] == other.content_hash


@pytest.mark.slow
def test_deepspeed_zero2_in_one_process_resumes_exactly(smoke_dir, tmp_path, monkeypatch):
    """The same SIGTERM + resume through DeepSpeed ZeRO-2 with bf16, in this process: the engine's shards hold
    the fp32 master weights and Adam moments; the loss sequence is the straight run's."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {"RANK": "0", "LOCAL_RANK": "0", "WORLD_SIZE": "1", "LOCAL_WORLD_SIZE": "1", "MASTER_ADDR": "127.0.0.1",
           "MASTER_PORT": str(port), "DS_ACCELERATOR": "cpu"}  # fmt: skip
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("ACCELERATE_USE_CPU", raising=False)  # it would silently turn DeepSpeed into DDP
    ds = (
        "--distributed.deepspeed_config",
        str(ROOT / "launch" / "ds_zero2.json"),
        "--train.mixed_precision",
        "bf16",
    )
    try:
        straight = trainer.train(smoke_cfg(smoke_dir, tmp_path / "straight", *ds))
        first = trainer.train(smoke_cfg(smoke_dir, tmp_path / "resumed", *ds), on_step=sigterm_at(2))
        second = trainer.train(smoke_cfg(smoke_dir, tmp_path / "resumed", *ds, "--resume"))
    finally:
        # DeepSpeed initialized a process group; later tests in this process expect none.
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    assert straight.status == "completed" and first.status == "preempted" and second.status == "completed"
    assert first.losses + second.losses == straight.losses and straight.losses[-1] < straight.losses[0]
    state = second.checkpoint / "training_state"
    assert list(
        (state / "deepspeed" / "state").glob("*optim_states.pt")
    )  # DeepSpeed's own (torch.save) format
    assert not (state / "optimizer_state.safetensors").exists()
    progress = json.loads((state / "progress.json").read_text())
    assert progress["distributed_type"].endswith("DEEPSPEED") and progress["step"] == STEPS


@pytest.mark.parametrize("layout", ["transformers5", "converted4x"])
def test_full_emu3_checkpoint_loads_its_text_decoder(tmp_path, layout):
    """model.path may be a whole Emu3ForConditionalGeneration (text decoder + VQ-VAE): the decoder's weights are
    taken exactly, under either key layout (transformers 5 ``text_model.model.*``, 4.x conversions
    ``model.text_model.*``), and the VQ-VAE is left out."""
    from safetensors.torch import save_file
    from transformers import Emu3Config, Emu3ForConditionalGeneration, Emu3TextConfig, Emu3VQVAEConfig

    text = Emu3TextConfig(
        vocab_size=512, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=256, pad_token_id=0, bos_token_id=1, eos_token_id=2,
        attention_dropout=0.0,
    )  # fmt: skip
    vq = Emu3VQVAEConfig(
        codebook_size=64, embed_dim=4, latent_channels=4, base_channels=32, channel_multiplier=[1, 1],
        num_res_blocks=1, attn_resolutions=[], temporal_downsample_factor=2, hidden_size=32,
        num_attention_heads=1,
    )  # fmt: skip
    vocabulary_map = {
        "<image>": 3,
        "<|extra_200|>": 4,
        **{f"<|visual token {i:06d}|>": 10 + i for i in range(64)},
    }
    torch.manual_seed(0)
    full = Emu3ForConditionalGeneration(
        Emu3Config(vq_config=vq, text_config=text, vocabulary_map=vocabulary_map)
    )
    full.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    expected = {k.removeprefix("text_model."): v for k, v in saved.items() if k.startswith("text_model.")}
    if layout == "converted4x":
        renamed = {("model.text_model." + k[len("text_model.model.") :] if k.startswith("text_model.model.")
                    else k.removeprefix("text_model.")): v for k, v in saved.items()}  # fmt: skip
        save_file(renamed, str(tmp_path / "model.safetensors"), metadata={"format": "pt"})

    model = load_decoder(tmp_path, dtype=torch.float32, attn_implementation="sdpa")
    assert type(model).__name__ == "Emu3ForCausalLM" and model.config.vocab_size == 512
    got = model.state_dict()
    assert got.keys() == expected.keys() and all(torch.equal(got[k], expected[k]) for k in expected)


def test_gradient_checkpointing_and_bf16_autocast(smoke_dir, tmp_path, straight):
    """Recomputing activations in backward changes nothing; bf16 autocast (fp32 master weights) stays close."""
    ckpt = trainer.train(
        smoke_cfg(smoke_dir, tmp_path / "gc", "--model.gradient_checkpointing"), on_step=sigterm_at(2)
    )
    assert ckpt.losses == pytest.approx(straight.losses[:2], rel=1e-6)
    bf16 = trainer.train(
        smoke_cfg(smoke_dir, tmp_path / "bf16", "--train.mixed_precision", "bf16"), on_step=sigterm_at(2)
    )
    assert bf16.losses == pytest.approx(straight.losses[:2], rel=2e-2) and bf16.losses != straight.losses[:2]


def test_state_jitter_without_state_tokens_is_refused(smoke_dir, tmp_path):
    with pytest.raises(ValueError, match="state jitter needs state tokens"):
        trainer.Trainer(smoke_cfg(smoke_dir, tmp_path, "--data.state_jitter", "2"))
    from omnisat_train.training.config import DataConfig

    with pytest.raises(ValueError, match=r"data\.state_jitter must be >= 0"):
        DataConfig(state_jitter=-1)
