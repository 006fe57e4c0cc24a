"""Recipe config: registry, CLI overrides (types, errors), json round trip, batch and schedule arithmetic."""

import dataclasses
import json
import math

import pytest

from omnisat_train.training.config import (
    CONFIGS,
    RecipeConfig,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    get_config,
    help_text,
    load_config_json,
    parse_cli,
    save_config_json,
)
from omnisat_train.training.dataclass_cli import field_docs, leaf_fields, type_hints


def test_registry_has_the_recipes_with_paper_hyperparameters():
    assert {"cpu_smoke", "emu3_8b"} <= set(CONFIGS)
    big = get_config("emu3_8b")
    assert (big.train.lr, big.train.global_batch_size, big.train.epochs, big.train.warmup_epochs) == (
        5e-5,
        256,
        10,
        1,
    )
    assert big.train.lr_schedule == "cosine" and big.train.mixed_precision == "bf16"
    assert (big.loss.lambda_vis, big.loss.lambda_act) == (0.3, 1.0)
    assert big.model.path is not None and big.model.gradient_checkpointing
    smoke = get_config("cpu_smoke")
    assert smoke.model.path is None and smoke.model.hidden_size <= 256 and smoke.model.dropout == 0.0
    assert smoke.data.build_smoke_data and smoke.train.max_steps is not None
    for cfg in CONFIGS.values():
        assert cfg.name in CONFIGS and CONFIGS[cfg.name] is cfg


def test_unknown_recipe_suggests_the_closest_name():
    with pytest.raises(KeyError, match="did you mean 'emu3_8b'"):
        get_config("emu3_8B")


def test_every_field_has_a_docstring():
    def walk(cls, prefix=""):
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            assert docs.get(f.name), f"field {prefix}{f.name} has no docstring"
            tp = type_hints(cls)[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, f"{prefix}{f.name}.")

    walk(RecipeConfig)
    assert len(leaf_fields(RecipeConfig)) > 50
    assert "--train.lr (float, default 0.001): AdamW peak learning rate." in help_text()


def test_cli_overrides_convert_to_field_types():
    cfg = parse_cli(
        [
            "--config", "emu3_8b",
            "--train.lr", "1e-4",
            "--train.micro_batch_size=2",
            "--train.betas", "0.9,0.999",
            "--train.max_steps", "none",
            "--train.clip_grad_norm", "0.5",
            "--loss.vision_loss_off", "human_hand,puma",
            "--model.gradient_checkpointing", "false",
            "--logging.wandb_mode", "disabled",
            "--resume",
        ]
    )  # fmt: skip
    assert cfg.name == "emu3_8b"
    assert cfg.train.lr == 1e-4 and isinstance(cfg.train.lr, float)
    assert cfg.train.micro_batch_size == 2 and isinstance(cfg.train.micro_batch_size, int)
    assert cfg.train.betas == (0.9, 0.999)
    assert cfg.train.max_steps is None and cfg.train.clip_grad_norm == 0.5
    assert cfg.loss.vision_loss_off == ("human_hand", "puma")
    assert cfg.model.gradient_checkpointing is False
    assert cfg.logging.wandb_mode == "disabled"
    assert cfg.resume is True and cfg.resuming
    # Untouched fields keep the recipe's values; the registered object itself is unchanged (frozen).
    assert cfg.train.global_batch_size == 256 and get_config("emu3_8b").train.lr == 5e-5
    # A negative number is a value, not a flag.
    assert parse_cli(["--train.min_lr_ratio", "0", "--train.seed", "-3"]).train.seed == -3
    assert parse_cli([]).name == "cpu_smoke"


@pytest.mark.parametrize(
    ("argv", "error", "match"),
    [
        (["--train.lrr", "1e-4"], KeyError, "did you mean --train.lr"),
        (["--optimizer.lr", "1e-4"], KeyError, "unknown config field --optimizer.lr"),
        (["--train.lr", "fast"], ValueError, r"--train.lr: could not convert.*\(type float\)"),
        (["--train.micro_batch_size", "1.5"], ValueError, "train.micro_batch_size"),
        (["--train.lr_schedule", "linear"], ValueError, r"not one of \['cosine', 'constant'\]"),
        (["--train.betas", "0.9"], ValueError, "expected 2 comma-separated values"),
        (["--train.lr"], ValueError, "--train.lr needs a value"),
        (["--train.micro_batch_size", "none"], ValueError, "type int"),
        (["--train.lr", "-1"], ValueError, "train.lr must be > 0"),
        (["--model.dtype", "float16"], ValueError, "not one of"),
        (["emu3_8b"], ValueError, "unexpected argument 'emu3_8b'"),
        (["--config", "nope"], KeyError, "unknown recipe config 'nope'"),
    ],
)
def test_cli_rejects_bad_input_with_a_clear_error(argv, error, match):
    with pytest.raises(error, match=match):
        parse_cli(argv)


def test_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as e:
        parse_cli(["--help"])
    assert e.value.code == 0
    assert "--checkpoint.keep_last" in capsys.readouterr().out


def test_json_round_trip(tmp_path):
    cfg = parse_cli(["--config", "emu3_8b", "--train.betas", "0.8,0.9", "--loss.vision_loss_off", "a,b"])
    path = save_config_json(cfg, tmp_path / "run" / "train_config.json")
    data = json.loads(path.read_text())
    assert data["train"]["betas"] == [0.8, 0.9] and data["model"]["hidden_size"] == 4096
    back = load_config_json(path)
    assert back == cfg and isinstance(back.train.betas, tuple)
    assert not list(path.parent.glob(".*tmp*"))  # the temp file was renamed, not left behind
    for name in CONFIGS:
        assert config_from_dict(config_to_dict(get_config(name))) == get_config(name)


def test_json_load_is_strict():
    data = config_to_dict(get_config("cpu_smoke"))
    data["train"]["learning_rate"] = 1.0
    with pytest.raises(KeyError, match=r"RecipeConfig.train: unknown field\(s\) \['learning_rate'\]"):
        config_from_dict(data)
    data = config_to_dict(get_config("cpu_smoke"))
    data["train"]["micro_batch_size"] = "4"
    with pytest.raises(TypeError, match=r"RecipeConfig\.train\.micro_batch_size: expected an int"):
        config_from_dict(data)


def test_grad_accum_is_decided_in_one_place():
    train = get_config("emu3_8b").train
    assert train.grad_accum_steps_for(8) == 32  # 256 rows / (1 row × 8 GPUs)
    assert train.grad_accum_steps_for(16) == 16  # 2 nodes
    with pytest.raises(ValueError, match="not a multiple of micro_batch_size=1 × world_size=3"):
        train.grad_accum_steps_for(3)
    explicit = dataclasses.replace(train, grad_accum_steps=4, global_batch_size=None)
    assert explicit.grad_accum_steps_for(8) == 4
    conflicting = dataclasses.replace(train, grad_accum_steps=4)
    with pytest.raises(ValueError, match=r"= 32 rows per step, but train\.global_batch_size=256"):
        conflicting.grad_accum_steps_for(8)
    with pytest.raises(ValueError, match=r"set train\.global_batch_size or train\.grad_accum_steps"):
        TrainConfig(global_batch_size=None, grad_accum_steps=None)


def test_schedule_steps_and_lr_multiplier():
    train = TrainConfig(epochs=10, warmup_epochs=1, min_lr_ratio=0.1)
    warmup, total = train.schedule_steps(steps_per_epoch=50)
    assert (warmup, total) == (50, 500)
    assert train.lr_multiplier(0, warmup, total) == pytest.approx(1 / 50)
    assert train.lr_multiplier(49, warmup, total) == pytest.approx(1.0)
    mid = warmup + (total - warmup) // 2
    assert train.lr_multiplier(mid, warmup, total) == pytest.approx(
        0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 2))
    )
    assert train.lr_multiplier(total, warmup, total) == pytest.approx(0.1)
    capped = dataclasses.replace(train, max_steps=30, warmup_steps=5)
    assert capped.schedule_steps(steps_per_epoch=50) == (5, 30)
    const = dataclasses.replace(train, lr_schedule="constant")
    assert const.lr_multiplier(400, warmup, total) == 1.0


def test_run_dir_and_cross_field_checks():
    cfg = parse_cli(["--output_dir", "out", "--run_name", "exp1"])
    assert cfg.run_dir.as_posix() == "out/exp1"
    assert parse_cli([]).run_dir.as_posix() == "runs/cpu_smoke"
    with pytest.raises(ValueError, match=r"exceeds model\.max_position_embeddings"):
        parse_cli(["--data.seq_len", "4096"])
    kwargs = get_config("cpu_smoke").model.text_config_kwargs()
    assert kwargs["attention_dropout"] == 0.0 and kwargs["num_hidden_layers"] == 2


def test_loss_config_hands_over_to_the_plugin_core():
    from omnisat_train.loss import LossConfig as CoreLossConfig
    from omnisat_train.sequence import Targets

    # The recipe's defaults are the core's (the paper's λ): they cannot drift apart unnoticed.
    assert get_config("emu3_8b").loss.core() == CoreLossConfig()
    loss = parse_cli(["--loss.vision_loss_off", "human_hand", "--loss.lambda_vis", "0.5"]).loss
    assert loss.core().lambda_vis == 0.5
    assert loss.sample_targets() == {"human_hand": Targets(vision=False)}
