"""The benchmark's configurations: one :class:`BenchConfig` per mode, and the recipe every tokenizer trains with."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omnisat_train.training.config import (
    CheckpointConfig,
    DataConfig,
    EvalConfig,
    LoggingConfig,
    ModelConfig,
    RecipeConfig,
    TrainConfig,
    config_to_dict,
)
from omnisat_train.training.registry import get_config

TOKENIZERS = ("omnisat", "fast", "beast", "binning")
SCHEMA_VERSION = 1


#: A random Emu3 of cpu_smoke's sizes: 0.30 M parameters without embeddings/head, trains at a few steps per
#: second on 2 idle cores. Positions beyond ``seq_len``: an untrained model generates up to 1.25x the longest packet
#: (2254 tokens for 1 s of binned hand keypoints) before the loop's evaluation cuts it off.
CPU_MODEL = ModelConfig(
    vocab_size=2048, hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
    num_key_value_heads=2, max_position_embeddings=4096, dtype="float32",
)  # fmt: skip
#: ~76 M non-embedding parameters: the same run where a GPU is available (bf16, sdpa).
GPU_MODEL = ModelConfig(
    vocab_size=2048, hidden_size=768, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=12,
    num_key_value_heads=4, max_position_embeddings=4096, dtype="float32", attn_implementation="sdpa",
)  # fmt: skip


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run: the recipe every tokenizer trains with, and what is measured."""

    name: str
    """Mode name (``full``, ``quick``, ``gpu``, ``smoke_test``); results are ``ar_efficiency[_<name>].*``."""
    tokenizers: tuple[str, ...] = TOKENIZERS
    """Which action tokenizers run, in this order; ratios are to ``omnisat`` (else to the first)."""
    omnisat_preset: str = "default"
    """OmniSAT preset (``omnisat_train.tokenizer.config.PRESETS``); only the chunk lengths are set to the data's."""
    omnisat_overrides: tuple[tuple[str, Any], ...] = ()
    """Extra OmniSAT config fields (fit budget only, e.g. ``steps``), recorded in the results."""
    model: ModelConfig = CPU_MODEL
    """The decoder (a random Emu3 of these sizes)."""
    seq_len: int = 2048
    """Packed row length. 1 s of hand keypoints is 1800 binning tokens, so rows must hold at least that."""
    micro_batch_size: int = 2
    """Packed rows per forward/backward."""
    global_batch_size: int = 4
    """Packed rows per optimizer step."""
    steps: int = 200
    """Optimizer steps per tokenizer."""
    warmup_steps: int = 10
    """Linear learning-rate warmup (optimizer steps)."""
    lr: float = 1e-3
    """AdamW peak learning rate (cosine to 0 over ``steps``)."""
    mixed_precision: str = "no"
    """accelerate mixed precision (fp32 on CPU: bf16 autocast is slower there)."""
    eval_every: int = 20
    """Evaluate on the held-back episodes every this many steps (and at the end)."""
    holdout_episodes: int = 3
    """Held-back episodes per embodiment."""
    timing_warmup: int = 5
    """Steps left out of the median step time (allocator, first-touch and cache effects)."""
    mae_target_fraction: float = 0.75
    """Fixed MAE target, per embodiment: this fraction of the constant predictor's MAE on the held-back chunks."""
    timing_rounds: int = 0
    """Extra round-robin timing: this many rounds of one optimizer step per tokenizer, rotating the order, so every
    tokenizer sees the same machine load (0: off). Its first ``timing_warmup`` rounds are left out."""
    structured: bool = False
    """Evaluate with packets generated under each tokenizer's packet grammar (``eval.structured``): every packet
    decodes strictly, so the MAE compares what each model learned even before it produces the structure itself."""

    @classmethod
    def from_result(cls, result: dict[str, Any]) -> BenchConfig:
        """The configuration a results JSON was measured with (its ``bench`` and ``model`` entries)."""
        known = {f.name for f in dataclasses.fields(cls)}
        b = {k: v for k, v in result["bench"].items() if k in known}
        b["tokenizers"] = tuple(b["tokenizers"])
        b["omnisat_overrides"] = tuple(tuple(x) for x in b["omnisat_overrides"])
        return cls(model=ModelConfig(**result["model"]), **b)


MODES: dict[str, BenchConfig] = {
    # OmniSAT's default fit budget (1000 steps of 8192 windows) is sized for DROID-scale data; on these few hundred
    # training windows 50 steps are already ~2000 passes (and the default budget alone would take ~1.5 h here).
    "full": BenchConfig(
        "full",
        model=CPU_MODEL,
        steps=240,
        eval_every=30,
        holdout_episodes=2,
        omnisat_overrides=(("steps", 50),),
    ),
    "quick": BenchConfig(
        "quick",
        omnisat_preset="tiny",
        model=CPU_MODEL,
        global_batch_size=2,
        steps=10,
        warmup_steps=2,
        eval_every=5,
        holdout_episodes=1,
        timing_warmup=2,
        timing_rounds=8,
    ),
    "gpu": BenchConfig(
        "gpu",
        model=GPU_MODEL,
        seq_len=4096,
        micro_batch_size=8,
        global_batch_size=32,
        steps=2000,
        warmup_steps=100,
        lr=3e-4,
        mixed_precision="bf16",
        eval_every=100,
        omnisat_overrides=(("device", "cuda"),),
        holdout_episodes=2,
        timing_warmup=20,
    ),
    # The test's mode: two tokenizers, two steps, one evaluation; OmniSAT tiny at a few fitting steps.
    "smoke_test": BenchConfig(
        "smoke_test",
        tokenizers=("omnisat", "fast"),
        omnisat_preset="tiny",
        model=CPU_MODEL,
        global_batch_size=2,
        steps=2,
        warmup_steps=1,
        eval_every=2,
        holdout_episodes=1,
        timing_warmup=0,
        omnisat_overrides=(("steps", 4), ("kmeans_init_chunks", 512), ("kmeans_iters", 5)),
    ),
}


def recipe(bench: BenchConfig, work_dir: Path, run_name: str, smoke_dir: Path | None = None) -> RecipeConfig:
    """The one recipe every tokenizer trains with (only ``run_name`` differs): cpu_smoke's data and layout,
    the benchmark's model, batch, schedule and evaluation."""
    base = get_config("cpu_smoke")
    return dataclasses.replace(
        base,
        name=f"ar_efficiency_{bench.name}",
        model=bench.model,
        data=DataConfig(mixture=base.data.mixture, shard_dir=str(smoke_dir or work_dir / "smoke"), seq_len=bench.seq_len,
                        build_smoke_data=True, num_workers=0),
        train=TrainConfig(lr=bench.lr, global_batch_size=bench.global_batch_size,
                          micro_batch_size=bench.micro_batch_size, mixed_precision=bench.mixed_precision,
                          max_steps=bench.steps, warmup_steps=bench.warmup_steps, seed=0),
        eval=EvalConfig(every_steps=bench.eval_every, holdout_episodes=bench.holdout_episodes, plot_episodes=0,
                        structured=bench.structured),
        # One checkpoint, at the end (the loop always writes one); keep_last=1 keeps the work dir small.
        checkpoint=CheckpointConfig(every_steps=bench.steps, keep_last=1),
        logging=LoggingConfig(wandb_mode="disabled", every_steps=1),
        output_dir=str(work_dir / "runs"),
        run_name=run_name,
    )  # fmt: skip


def recipe_hash(cfg: RecipeConfig) -> str:
    """Hash of the resolved recipe without ``run_name``: equal for every tokenizer of one benchmark run."""
    d = config_to_dict(cfg)
    d.pop("run_name")
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]
