"""The DeepSpeed branch of checkpoint save/resume, in one process (ZeRO-2 and ZeRO-3, bf16): the engine writes its
shards under training_state/, ZeRO-3 weights are gathered into pretrained_model/, and resuming a fresh engine gives
the same losses as training straight through."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.parametrize("stage", [2, 3])
def test_deepspeed_checkpoint_round_trip(tmp_path, stage):
    env = {**os.environ, "DS_ACCELERATOR": "cpu", "WANDB_MODE": "disabled"}
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_PORT", "ACCELERATE_USE_CPU"):
        env.pop(var, None)
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("ds_checkpoint_roundtrip.py")), str(stage), str(tmp_path)],
        cwd=ROOT, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["distributed_type"] == "DistributedType.DEEPSPEED"
    assert (
        result["resumed"] == result["straight"] and result["step"] == 2 and result["data_state"] == {"pos": 2}
    )

    ckpt = Path(result["checkpoint"])
    assert (ckpt / "training_state" / "deepspeed" / "state").is_dir()
    assert not (ckpt / "training_state" / "optimizer_state.safetensors").exists()  # the engine holds it
    weights = load_file(str(ckpt / "pretrained_model" / "model.safetensors"))
    # Under ZeRO-3 these were partitioned; gathered, every matrix has its full shape, in bf16.
    assert weights["model.layers.0.mlp.down_proj.weight"].shape == (32, 64)
    assert {str(t.dtype) for t in weights.values()} == {"torch.bfloat16"}
