"""The named recipe configs (openpi's registry) and the command line that picks one and overrides fields.

    python recipes/emu3_finetune.py --config emu3_8b --train.lr 1e-4 --resume

``--config NAME`` picks a registered recipe (default ``cpu_smoke``); every other ``--section.field VALUE`` replaces
one field, parsed by `tyro <https://brentyi.github.io/tyro/>`_ from the type hints of
:class:`~omnisat_train.training.config.RecipeConfig` (``--train.betas 0.9 0.95``, ``--train.max_steps None``, bool
fields as flags: ``--resume`` / ``--no_resume``). ``--help`` lists every field with its type, default and the
docstring under it.
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Sequence

from omnisat_train.core.loss import LossConfig
from omnisat_train.training.config import (
    CheckpointConfig,
    DataConfig,
    EvalConfig,
    LoggingConfig,
    ModelConfig,
    RecipeConfig,
    TrainConfig,
)

# --------------------------------------------------------------------------------------------------------------
# The registry. Add a recipe with `_register(RecipeConfig(name=..., ...))`; names are unique.

CONFIGS: dict[str, RecipeConfig] = {}


def _register(cfg: RecipeConfig) -> RecipeConfig:
    if cfg.name in CONFIGS:
        raise ValueError(f"recipe config {cfg.name!r} is registered twice")
    CONFIGS[cfg.name] = cfg
    return cfg


def get_config(name: str) -> RecipeConfig:
    """The registered recipe ``name``; an unknown name is an error that suggests the closest one."""
    if name not in CONFIGS:
        close = difflib.get_close_matches(name, list(CONFIGS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise KeyError(f"unknown recipe config {name!r}{hint} known: {sorted(CONFIGS)}")
    return CONFIGS[name]


_register(
    RecipeConfig(
        name="cpu_smoke",
        # A ~1 M-parameter random Emu3 on the bundled real data: minutes on 2 CPU cores, loss visibly falling.
        model=ModelConfig(
            vocab_size=2048,
            hidden_size=128,
            intermediate_size=256,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            max_position_embeddings=1024,
            dtype="float32",
        ),
        data=DataConfig(
            mixture="cpu_smoke",
            shard_dir="runs/cpu_smoke_shards",
            # A Bridge episode (2 frames) is one ~615-token sample and a hand episode 325-484: rows of 640 pack
            # 0.91 full on the smoke mixture, rows of 512 only 0.63 (one 310-token window per row).
            seq_len=640,
            build_smoke_data=True,
            num_workers=0,
        ),
        # bf16 autocast measured slower than fp32 for this model size on the 2-core CPU machines CI uses.
        train=TrainConfig(
            lr=1e-3,
            global_batch_size=8,
            micro_batch_size=4,
            mixed_precision="no",
            max_steps=40,
            warmup_steps=4,
            seed=0,
        ),
        eval=EvalConfig(every_steps=20, holdout_episodes=2),
        checkpoint=CheckpointConfig(every_steps=20, keep_last=2),
        logging=LoggingConfig(every_steps=5),
    )
)

_register(
    RecipeConfig(
        name="metaworld_cpu",
        # Closed-loop Meta-World policies on CPU (benchmarks/closed_loop): a ~1.5 M-parameter random Emu3 that sees
        # the current frame (+ state) and emits one chunk; shards come from omnisat_train.sim.pipeline
        # (`omnisat-train sim build` prints the command). 2 CPU cores run ~1 step/s of it.
        model=ModelConfig(
            vocab_size=2048,
            hidden_size=128,
            intermediate_size=384,
            num_hidden_layers=3,
            num_attention_heads=4,
            num_key_value_heads=2,
            max_position_embeddings=1024,
            dtype="float32",
        ),
        # state_jitter 6 (~6 mm of 256 bins): without it the decoder memorizes its demonstrations' states
        # (docs/closed_loop.md: 0.56 / 0.16 / 0.18 success -> 0.78 / 0.92 / 0.76 with it, 400 demos per task).
        data=DataConfig(mixture="runs/metaworld/shards/omnisat/mixture.yaml",
                        shard_dir="runs/metaworld/shards/omnisat", seq_len=1024, num_workers=0, max_frames=1,
                        state_jitter=6),
        train=TrainConfig(lr=1e-3, global_batch_size=4, micro_batch_size=4, mixed_precision="no", max_steps=1500,
                          warmup_steps=50, seed=0),
        eval=EvalConfig(every_steps=0, holdout_episodes=4),
        checkpoint=CheckpointConfig(every_steps=500, keep_last=4),
        logging=LoggingConfig(every_steps=25),
    )
)

_register(
    RecipeConfig(
        name="metaworld_gpu",
        # The same closed-loop benchmark on one GPU (`python -m benchmarks.closed_loop --recipe metaworld_gpu
        # --device cuda`): a ~25 M-parameter Emu3 on frames + state, bf16, 32 rows of 2048 tokens per step.
        model=ModelConfig(
            vocab_size=2048,
            hidden_size=512,
            intermediate_size=1536,
            num_hidden_layers=8,
            num_attention_heads=8,
            num_key_value_heads=4,
            max_position_embeddings=2048,
            dtype="float32",
            attn_implementation="sdpa",
        ),
        data=DataConfig(mixture="runs/metaworld/shards/omnisat/mixture.yaml",
                        shard_dir="runs/metaworld/shards/omnisat", seq_len=2048, num_workers=2, max_frames=1,
                        state_jitter=6),
        train=TrainConfig(lr=5e-4, global_batch_size=32, micro_batch_size=32, mixed_precision="bf16",
                          max_steps=3000, warmup_steps=100, seed=0),
        eval=EvalConfig(every_steps=0, holdout_episodes=4),
        checkpoint=CheckpointConfig(every_steps=1000, keep_last=4),
        logging=LoggingConfig(every_steps=50),
    )
)

_register(
    RecipeConfig(
        name="emu3_8b",
        # The paper's fine-tune: AdamW 5e-5, 256 rows per step, cosine with one warmup epoch, 10 epochs,
        # λ_vis 0.3, robot:human 4:1. Launch with launch/accelerate_8gpu_zero2.yaml (or zero3 / multinode).
        model=ModelConfig(
            path="models/Emu3-Base-hf",
            dtype="bfloat16",
            attn_implementation="flash_attention_2",
            # 8k rows without it need ~53 GB of activations per GPU (launch/README.md).
            gradient_checkpointing=True,
        ),
        data=DataConfig(mixture="robot_human_4to1", seq_len=8192),
        train=TrainConfig(lr=5e-5, global_batch_size=256, micro_batch_size=1, mixed_precision="bf16"),
        loss=LossConfig(lambda_act=1.0, lambda_vis=0.3),
        eval=EvalConfig(every_steps=1000, holdout_episodes=16),
        checkpoint=CheckpointConfig(every_steps=1000, keep_last=3),
    )
)


# --------------------------------------------------------------------------------------------------------------
# The command line: tyro reads the dataclasses (types, defaults, the docstring under each field).


def parse_cli(argv: Sequence[str] | None = None, *, default: str = "cpu_smoke") -> RecipeConfig:
    """``[--config NAME] [--section.field VALUE ...]`` -> the validated :class:`RecipeConfig`.

    An unknown field or a value of the wrong type prints tyro's error (with the closest field names) and exits
    with status 2; an unknown recipe name raises ``KeyError``; a value a config refuses raises ``ValueError``.
    """
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    name = default
    for i, arg in enumerate(args):
        if arg == "--config" and i + 1 < len(args):
            name = args[i + 1]
            del args[i : i + 2]
            break
        if arg.startswith("--config="):
            name = arg.split("=", 1)[1]
            del args[i]
            break
    base = get_config(name)
    description = (
        f"Train a VLA policy. --config NAME picks a recipe ({', '.join(sorted(CONFIGS))}); defaults shown are "
        f"{name}'s."
    )
    return tyro.cli(RecipeConfig, default=base, args=args, use_underscores=True, description=description)
