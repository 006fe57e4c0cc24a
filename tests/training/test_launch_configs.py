"""launch/: every DeepSpeed JSON validates once its "auto" values are filled (as accelerate fills them), every
accelerate YAML parses and is consistent, the shell scripts parse, and the launch guards fire."""

import dataclasses
import json
import subprocess
from pathlib import Path

import pytest
import yaml

from omnisat_train.training.deepspeed_config import (
    check_launcher_env,
    fill_auto,
    recipe_auto_values,
    resolve_deepspeed_config,
    unresolved_auto,
    uses_cpu_offload,
    zero_stage,
)
from omnisat_train.training.registry import get_config

LAUNCH = Path(__file__).resolve().parents[2] / "launch"
DS_JSONS = sorted(LAUNCH.glob("ds_*.json"))
YAMLS = sorted(LAUNCH.glob("accelerate_*.yaml"))


def test_the_launch_files_are_there():
    assert {p.name for p in DS_JSONS} == {"ds_zero2.json", "ds_zero3.json", "ds_zero3_offload.json"}
    assert {p.name for p in YAMLS} == {
        "accelerate_cpu.yaml", "accelerate_1gpu.yaml", "accelerate_8gpu_zero2.yaml", "accelerate_8gpu_zero3.yaml",
        "accelerate_multinode_zero3.yaml", "accelerate_zero3_offload.yaml",
    }  # fmt: skip
    for name in ("slurm_emu3_8b.sh", "torchrun_multinode.sh", "cpu_2rank.sh", "README.md", "check_launch.py"):
        assert (LAUNCH / name).is_file(), name


def _deepspeed_config_class(monkeypatch, world_size):
    """DeepSpeedConfig checks batch arithmetic against the process group's world size; pretend one exists."""
    import deepspeed.runtime.config as ds_config

    monkeypatch.setattr(ds_config.dist, "get_rank", lambda *a, **k: 0)
    monkeypatch.setattr(ds_config.dist, "get_world_size", lambda *a, **k: world_size)
    return ds_config.DeepSpeedConfig


@pytest.mark.parametrize("path", DS_JSONS, ids=lambda p: p.name)
@pytest.mark.parametrize("world_size", [8, 16])
def test_deepspeed_json_validates_after_filling_auto(path, world_size, monkeypatch):
    raw = json.loads(path.read_text())
    cfg = get_config("emu3_8b")
    assert "gradient_accumulation_steps" in unresolved_auto(raw)  # decided by the recipe, not the JSON
    filled = resolve_deepspeed_config(path, cfg, world_size=world_size, hidden_size=4096)
    assert unresolved_auto(filled) == []

    ds = _deepspeed_config_class(monkeypatch, world_size)(filled)
    assert ds.train_batch_size == 256 and ds.train_micro_batch_size_per_gpu == 1
    assert ds.gradient_accumulation_steps == 256 // world_size
    assert ds.gradient_clipping == 1.0 and ds.bfloat16_config.enabled and not ds.float16_config.enabled
    assert ds.zero_optimization_stage == zero_stage(raw) == (2 if "zero2" in path.name else 3)
    assert ds.zero_config.reduce_bucket_size == 4096 * 4096
    if ds.zero_optimization_stage == 3:
        assert ds.zero_config.gather_16bit_weights_on_model_save is True
        assert ds.zero_config.param_persistence_threshold == 40960
    offload = "offload" in path.name
    assert uses_cpu_offload(raw) is offload
    assert (ds.zero_config.offload_optimizer is not None) is offload
    assert "optimizer" not in raw and "scheduler" not in raw  # torch optimizer/scheduler from the loop


@pytest.mark.parametrize("path", DS_JSONS, ids=lambda p: p.name)
def test_our_fill_matches_accelerates_fill(path, monkeypatch):
    """accelerate's own machinery (DeepSpeedPlugin + the keys of Accelerator._prepare_deepspeed) fills the same
    values, so nothing changes when accelerate sees the pre-filled config."""
    from accelerate.utils import DeepSpeedPlugin

    for var in (
        "ACCELERATE_GRADIENT_ACCUMULATION_STEPS",
        "ACCELERATE_GRADIENT_CLIPPING",
        "ACCELERATE_CONFIG_DS_FIELDS",
    ):
        monkeypatch.delenv(var, raising=False)
    cfg = dataclasses.replace(
        get_config("emu3_8b"), train=dataclasses.replace(get_config("emu3_8b").train, clip_grad_norm=0.5)
    )
    values = recipe_auto_values(cfg, world_size=8, hidden_size=4096)
    ours = fill_auto(json.loads(path.read_text()), values)

    plugin = DeepSpeedPlugin(hf_ds_config=json.loads(path.read_text()))
    plugin.set_mixed_precision("bf16")
    plugin.deepspeed_config_process(must_match=False, **values)
    theirs = dict(plugin.deepspeed_config)
    theirs.pop("steps_per_print")  # accelerate silences DeepSpeed's stdout logging
    assert theirs == ours
    assert ours["gradient_clipping"] == 0.5  # left to accelerate, "auto" would have become 1.0


def test_a_json_value_that_disagrees_with_the_recipe_is_an_error():
    raw = json.loads((LAUNCH / "ds_zero2.json").read_text())
    raw["gradient_accumulation_steps"] = 4
    with pytest.raises(
        ValueError, match="gradient_accumulation_steps: json has 4, the recipe config gives 32"
    ):
        resolve_deepspeed_config(raw, get_config("emu3_8b"), world_size=8)
    raw["gradient_accumulation_steps"] = 32  # agreeing is fine
    assert resolve_deepspeed_config(raw, get_config("emu3_8b"), world_size=8)["train_batch_size"] == 256
    # Without the model width the bucket sizes stay "auto" for accelerate's prepare(); with it nothing may stay.
    partial = resolve_deepspeed_config(LAUNCH / "ds_zero3.json", get_config("emu3_8b"), world_size=8)
    assert unresolved_auto(partial) == [
        "zero_optimization.reduce_bucket_size",
        "zero_optimization.stage3_prefetch_bucket_size",
        "zero_optimization.stage3_param_persistence_threshold",
    ]
    with pytest.raises(FileNotFoundError, match="relative to the working directory"):
        resolve_deepspeed_config("launch/nope.json", get_config("emu3_8b"), world_size=8)


def test_launcher_may_not_set_recipe_owned_values():
    check_launcher_env({"WORLD_SIZE": "8"})
    with pytest.raises(ValueError, match="ACCELERATE_GRADIENT_ACCUMULATION_STEPS=4 is set by the launcher"):
        check_launcher_env({"ACCELERATE_GRADIENT_ACCUMULATION_STEPS": "4"})
    with pytest.raises(ValueError, match=r"train\.clip_grad_norm"):
        check_launcher_env({"ACCELERATE_GRADIENT_CLIPPING": "1.0"})


def _all_keys(node):
    for key, value in node.items():
        yield key
        if isinstance(value, dict):
            yield from _all_keys(value)


@pytest.mark.parametrize("path", YAMLS, ids=lambda p: p.name)
def test_accelerate_yaml_parses_and_is_consistent(path):
    from accelerate.commands.config.config_args import ClusterConfig

    data = yaml.safe_load(path.read_text())
    ClusterConfig.from_yaml_file(str(path))  # accelerate's own loader: unknown keys are an error there
    # 'NO' must be a string: unquoted it is YAML 1.1 for False.
    assert data["distributed_type"] in ("NO", "DEEPSPEED"), data["distributed_type"]
    # Precision and gradient accumulation belong to the recipe config; next to deepspeed_config_file accelerate
    # rejects them anyway.
    keys = set(_all_keys(data))
    assert not keys & {"mixed_precision", "gradient_accumulation_steps", "gradient_clipping", "zero_stage"}
    assert data["num_processes"] % data["num_machines"] == 0
    assert data["use_cpu"] is (path.name == "accelerate_cpu.yaml")
    if data["distributed_type"] == "NO":
        assert data["num_processes"] == 1 and data["num_machines"] == 1 and "deepspeed_config" not in data
        return
    ds = data["deepspeed_config"]
    assert set(ds) <= {"deepspeed_config_file", "zero3_init_flag", "deepspeed_multinode_launcher"}
    json_path = LAUNCH.parent / ds["deepspeed_config_file"]
    assert json_path.is_file() and json_path.parent == LAUNCH
    stage = zero_stage(json.loads(json_path.read_text()))
    assert f"zero{stage}" in path.name and ds["zero3_init_flag"] is (stage == 3)
    assert ("offload" in json_path.name) is ("offload" in path.name)
    if data["num_machines"] > 1:
        assert ds["deepspeed_multinode_launcher"] == "standard"  # pdsh would need ssh + a hostfile
        assert data["num_processes"] == 8 * data["num_machines"]
    # 256 rows per step divide evenly over the ranks, so grad_accum_steps_for() accepts the launch.
    assert get_config("emu3_8b").train.grad_accum_steps_for(data["num_processes"]) >= 1


@pytest.mark.parametrize("name", ["slurm_emu3_8b.sh", "torchrun_multinode.sh", "cpu_2rank.sh"])
def test_shell_scripts_parse_and_start_the_recipe(name):
    text = (LAUNCH / name).read_text()
    subprocess.run(["bash", "-n", str(LAUNCH / name)], check=True)
    assert "recipes/emu3_finetune.py" in text and "--distributed.expected_world_size" in text
    if name != "cpu_2rank.sh":
        assert "--config emu3_8b" in text
    if name == "slurm_emu3_8b.sh":
        assert "#SBATCH --signal=USR1@" in text and "--resume" in text and "scontrol requeue" in text


def test_build_accelerator_single_process_and_world_size_guard():
    from accelerate.state import AcceleratorState

    from omnisat_train.training.distributed import build_accelerator, launch_report

    cfg = get_config("cpu_smoke")
    try:
        report = launch_report(build_accelerator(cfg, env={}))
        assert report["distributed_type"] == "NO" and report["num_processes"] == 1
        assert report["gradient_accumulation_steps"] == 2  # 8 rows / (4 per micro-batch × 1 rank)
        AcceleratorState._reset_state(reset_partial_state=True)
        pinned = dataclasses.replace(
            cfg, distributed=dataclasses.replace(cfg.distributed, expected_world_size=2)
        )
        with pytest.raises(RuntimeError, match="expected_world_size=2 but 1 process"):
            build_accelerator(pinned, env={})
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)
