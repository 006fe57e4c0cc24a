"""The README's workflow on a LeRobot v3 dataset with one camera, made in the test: ``tokenizer fit`` ->
``pretokenize`` (shards + mixture.yaml) -> 2 training steps on what it wrote -> ``eval`` of the checkpoint (no
training) -> ``serve`` hands the checkpoint to the serving module; and the checkpoint's model card."""

from __future__ import annotations

import json
import shlex
import sys
import types
from pathlib import Path

import pytest
import yaml

from omnisat_train.cli import main

from .conftest import CAM


@pytest.fixture(scope="module")
def workflow(lerobot_bridge, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("workflow")
    tok, shards = root / "tok", root / "shards"
    assert main(["tokenizer", "fit", str(lerobot_bridge), "--kind", "binning", "--embodiment", "robot",
                 "--chunk-len", "5", "--out", str(tok)]) == 0  # fmt: skip
    assert main(["pretokenize", str(lerobot_bridge), "--tokenizer", str(tok), "--out", str(shards), "--chunk-len",
                 "5", "--camera", CAM, "--vqvae", "tiny", "--episodes-per-shard", "8"]) == 0  # fmt: skip
    return {"root": root, "tok": tok, "shards": shards}


def _next_command(out: str, first: str) -> list[str]:
    line = next(ln for ln in out.splitlines() if ln.startswith(f"next: {first}"))
    return shlex.split(line[len("next: ") :])


def test_pretokenize_writes_shards_a_mixture_and_the_next_command(workflow, lerobot_bridge, tmp_path, capsys):
    shards = workflow["shards"]
    assert sorted(p.name for p in (shards / "robot").glob("shard-*.tar")) == ["shard-000000.tar", "shard-000001.tar"]
    meta = json.loads((shards / "robot" / "meta.json").read_text())
    assert meta["counts"]["episodes"] == 12 and meta["vq_codebook_size"] == 64
    assert meta["spec"]["camera_views"] == [CAM] and meta["spec"]["source"]["format"] == "lerobot"
    mixture = yaml.safe_load((shards / "mixture.yaml").read_text())
    assert mixture["sources"] == [{"embodiment": "robot", "shards": "robot/shard-*.tar", "weight": 1}]
    assert (shards / "vqvae" / "config.json").is_file() and (shards / "text_tokenizer" / "tokenizer.json").is_file()
    # Run again: everything is finished, nothing is redone, and the next command is printed.
    assert main(["pretokenize", str(lerobot_bridge), "--tokenizer", str(workflow["tok"]), "--out", str(shards),
                 "--chunk-len", "5", "--camera", CAM, "--vqvae", "tiny", "--episodes-per-shard", "8"]) == 0
    nxt = _next_command(capsys.readouterr().out, "accelerate launch")
    assert nxt[:3] == ["accelerate", "launch", "recipes/emu3_finetune.py"]
    assert "--data.no_build_smoke_data" in nxt and nxt[nxt.index("--data.mixture") + 1] == str(shards / "mixture.yaml")


@pytest.fixture(scope="module")
def checkpoint(workflow) -> Path:
    """Two training steps with the recipe's own flags as pretokenize printed them (plus a tiny schedule)."""
    from omnisat_train.cli.pretokenize import _vocab_rows
    from omnisat_train.training import trainer
    from omnisat_train.training.registry import parse_cli

    s = workflow["shards"]
    cfg = parse_cli([
        "--data.no_build_smoke_data", "--data.shard_dir", str(s), "--data.mixture", str(s / "mixture.yaml"),
        "--action_tokenizer.path", str(workflow["tok"]), "--model.tokenizer_path", str(s / "text_tokenizer"),
        "--model.vocab_size", str(_vocab_rows(s / "text_tokenizer")), "--output_dir", str(workflow["root"] / "runs"),
        "--run_name", "my_policy", "--train.max_steps", "2", "--train.micro_batch_size", "2",
        "--train.global_batch_size", "2", "--train.warmup_steps", "1", "--eval.every_steps", "2",
        "--eval.holdout_episodes", "1", "--eval.plot_episodes", "0", "--checkpoint.every_steps", "2",
        "--logging.every_steps", "1", "--logging.wandb_mode", "offline", "--data.seq_len", "512",
    ])  # fmt: skip
    result = trainer.train(cfg)
    assert result.status == "completed" and result.step == 2
    return result.checkpoint


def test_the_checkpoint_carries_a_model_card(checkpoint, workflow):
    pm = checkpoint / "pretrained_model"
    card = (pm / "README.md").read_text()
    meta = yaml.safe_load(card.split("---\n")[1])
    assert meta["library_name"] == "omnisat-train" and "robotics" in meta["tags"]
    manifest = json.loads((pm / "omnisat_checkpoint.json").read_text())
    assert meta["omnisat_train"]["step"] == 2 == manifest["step"]
    assert meta["omnisat_train"]["action_tokenizer_content_hash"] == manifest["action_tokenizer_content_hash"]
    assert meta["omnisat_train"]["data_mixture"] == str(workflow["shards"] / "mixture.yaml")
    assert "| loss/total |" in card and "| eval/mae/robot |" in card  # training loss and the run's eval, step 2
    assert "- `action_tokenizer/`" in card and "- `model.safetensors`" in card


def test_eval_of_a_saved_checkpoint(checkpoint, workflow, capsys):
    run_dir = checkpoint.parents[1]
    out = workflow["root"] / "eval.json"
    assert main(["eval", str(run_dir), "--shard-dir", str(workflow["shards"]), "--holdout-episodes", "1",
                 "--out", str(out)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    m = doc["metrics"]
    assert doc["step"] == 2 and doc["structured"] is True and m["eval/episodes"] == 1
    assert m["eval/invalid_frac/robot"] == 0.0 and m["eval/chunks/robot"] >= 1 and m["eval/mae/robot"] >= 0
    assert "eval/loss/total" in m
    # The same held-back episode and teacher-forced pass as the trainer's own evaluation at step 2.
    logged = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    trained = next(r for r in logged if "eval/loss/total" in r)
    assert m["eval/loss/total"] == pytest.approx(trained["eval/loss/total"], rel=1e-4)
    assert _next_command(printed, "omnisat-train serve") == ["omnisat-train", "serve", str(checkpoint / "pretrained_model")]


def test_eval_of_a_missing_checkpoint_is_one_line(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nope")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_serve_hands_the_checkpoint_to_the_serving_module(checkpoint, monkeypatch):
    """The arguments reach ``omnisat_train.serving.serve_main`` as given (the server itself is tested there)."""
    calls = []
    fake = types.ModuleType("omnisat_train.serving")
    fake.serve_main = lambda argv, prog: calls.append((list(argv), prog)) or 0
    monkeypatch.setitem(sys.modules, "omnisat_train.serving", fake)
    assert main(["serve", str(checkpoint), "--port", "8765", "--host", "0.0.0.0"]) == 0
    assert calls == [([str(checkpoint), "--port", "8765", "--host", "0.0.0.0"], "omnisat-train serve")]


def test_serve_of_a_missing_checkpoint_is_one_line(tmp_path, capsys):
    pytest.importorskip("omnisat_train.serving")
    assert main(["serve", str(tmp_path / "nope"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "omnisat-train serve: error:" in err and "Traceback" not in err


def test_a_client_gets_a_chunk_from_the_served_checkpoint(checkpoint):
    """The last step for real: ``python -m omnisat_train.serving`` on the workflow's checkpoint, a client on
    loopback sends a camera frame and an instruction and gets a chunk in the robot's units."""
    import os
    import subprocess
    import time

    import numpy as np

    from omnisat_train.serving import PolicyClient
    from omnisat_train.serving.entry import READY_PREFIX

    cmd = [sys.executable, "-m", "omnisat_train.serving", str(checkpoint), "--port", "0", "--threads", "1",
           "--log-level", "WARNING"]  # fmt: skip
    env = {**os.environ, "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    try:
        port, deadline = None, time.monotonic() + 120
        while port is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith(READY_PREFIX):
                port = int(line.rsplit(":", 1)[1])
        assert port is not None, f"server did not start (exit {proc.poll()})"
        with PolicyClient("127.0.0.1", port, timeout_s=60) as client:
            (emb, io), = client.metadata["embodiments"].items()
            h, w = io["image_size"]
            frame = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
            reply = client.infer({"embodiment": emb, "instruction": "put the spoon in the pot",
                                  "images": {io["camera_views"][0]: frame}})  # fmt: skip
        assert reply["actions"].shape == (io["horizon"], io["action_dim"]) and reply["valid"]
        assert np.isfinite(reply["actions"]).all() and reply["latency_s"] > 0
    finally:
        proc.kill()
        proc.wait()
