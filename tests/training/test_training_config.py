"""Recipe config: registry, CLI overrides (types, errors), json round trip, batch and schedule arithmetic."""

import ast
import dataclasses
import inspect
import itertools
import json
import math
import textwrap
import typing

import pytest

from omnisat_train.training.config import (
    RecipeConfig,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    load_config_json,
    save_config_json,
)
from omnisat_train.training.registry import CONFIGS, get_config, parse_cli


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


def _field_docstrings(cls: type) -> dict[str, str]:
    """The string literal under each field of a dataclass (what tyro shows in --help)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for stmt, nxt in itertools.pairwise(body):
        if (
            isinstance(stmt, ast.AnnAssign)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
        ):
            docs[stmt.target.id] = nxt.value.value
    return docs


def test_every_field_has_a_docstring_and_help_shows_it(capsys):
    def walk(cls, prefix=""):
        hints, docs = typing.get_type_hints(cls), _field_docstrings(cls)
        n = 0
        for f in dataclasses.fields(cls):
            assert docs.get(f.name), f"field {prefix}{f.name} has no docstring"
            if dataclasses.is_dataclass(hints[f.name]):
                n += walk(hints[f.name], f"{prefix}{f.name}.")
            else:
                n += 1
        return n

    assert walk(RecipeConfig) > 50
    with pytest.raises(SystemExit) as e:
        parse_cli(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--train.lr FLOAT" in out and "AdamW peak learning rate. (default: 0.001)" in out
    assert "--checkpoint.keep_last" in out and "emu3_8b" in out


def test_cli_overrides_convert_to_field_types():
    cfg = parse_cli(
        [
            "--config", "emu3_8b",
            "--train.lr", "1e-4",
            "--train.micro_batch_size=2",
            "--train.betas", "0.9", "0.999",
            "--train.max_steps", "None",
            "--train.clip_grad_norm", "0.5",
            "--loss.vision_loss_off", "human_hand", "puma",
            "--model.no_gradient_checkpointing",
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
    assert parse_cli([]).name == "cpu_smoke" and parse_cli(["--config=emu3_8b"]).name == "emu3_8b"


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--train.lrr", "1e-4"], "--train.lr"),  # the closest field is suggested
        (["--optimizer.lr", "1e-4"], "Unrecognized options: --optimizer.lr"),
        (["--train.lr", "fast"], "fast"),
        (["--train.micro_batch_size", "1.5"], "1.5"),
        (["--train.lr_schedule", "linear"], "linear"),
        (["--train.betas", "0.9"], "--train.betas"),
        (["--train.lr"], "--train.lr"),
        (["--model.dtype", "float16"], "float16"),
        (["emu3_8b"], "emu3_8b"),
    ],
)
def test_cli_rejects_bad_input_with_a_clear_error(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        parse_cli(argv)
    assert e.value.code == 2
    assert match in " ".join(capsys.readouterr().err.split())


def test_values_a_config_refuses_and_unknown_recipes_are_errors(capsys):
    for argv, match in ((["--train.lr", "-1"], "train.lr must be > 0"),
                        (["--data.seq_len", "4096"], "exceeds model.max_position_embeddings")):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            parse_cli(argv)
        assert e.value.code == 2 and match in " ".join(capsys.readouterr().err.split())  # unwrap rich's lines
    with pytest.raises(KeyError, match="unknown recipe config 'nope'"):
        parse_cli(["--config", "nope"])


def test_json_round_trip(tmp_path):
    cfg = parse_cli(
        ["--config", "emu3_8b", "--train.betas", "0.8", "0.9", "--loss.vision_loss_off", "a", "b"]
    )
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
    with pytest.raises(TypeError, match=r"RecipeConfig\.train\.micro_batch_size: expected int"):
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
    kwargs = get_config("cpu_smoke").model.text_config_kwargs()
    assert kwargs["attention_dropout"] == 0.0 and kwargs["num_hidden_layers"] == 2


def test_the_recipe_loss_config_is_the_plugin_core_one():
    from omnisat_train.core.loss import LossConfig
    from omnisat_train.core.sequence import Targets

    # One LossConfig: the recipe's field is the core's type, with the paper's λ as defaults.
    assert get_config("emu3_8b").loss == LossConfig() and (
        LossConfig().lambda_vis,
        LossConfig().lambda_act,
    ) == (0.3, 1.0)
    loss = parse_cli(["--loss.vision_loss_off", "human_hand", "--loss.lambda_vis", "0.5"]).loss
    assert isinstance(loss, LossConfig) and loss.lambda_vis == 0.5
    assert loss.sample_targets() == {"human_hand": Targets(vision=False)}
