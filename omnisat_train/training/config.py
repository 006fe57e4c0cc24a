"""The recipe config tree: frozen dataclasses with a docstring under each field, and its json form.

Every run and checkpoint holds the resolved config as ``train_config.json``; it loads back to an equal object
(:func:`load_config_json`, strict: unknown keys and wrong types are errors). The named recipes and the command line
that overrides fields (tyro) are in :mod:`omnisat_train.training.registry`.

Units: batch sizes count *packed rows* of ``data.seq_len`` tokens (one row holds one or more samples), learning
rates are per optimizer step, ``*_steps`` count optimizer steps (not micro-batches).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from omnisat_train.core.loss import LossConfig


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclass(frozen=True)
class ModelConfig:
    """The decoder: a local HF Emu3 checkpoint, or a random one built from the sizes below."""

    path: str | None = None
    """Directory of an HF-format Emu3 checkpoint (``save_pretrained`` layout, e.g. ``BAAI/Emu3-Base`` converted
    to HF). None builds a random ``Emu3ForCausalLM`` from the sizes below (tests, CPU smoke)."""
    tokenizer_path: str | None = None
    """Directory of the HF text tokenizer (``save_pretrained``). None: ``path``'s (an Emu3 checkpoint holds its
    tokenizer)."""
    vocab_size: int = 184_622
    """Base vocabulary (text + visual tokens) before ``add_action_tokens`` appends the action vocabulary."""
    hidden_size: int = 4096
    """Model width d."""
    intermediate_size: int = 14_336
    """SwiGLU MLP width."""
    num_hidden_layers: int = 32
    """Decoder layers L."""
    num_attention_heads: int = 32
    """Query heads."""
    num_key_value_heads: int = 8
    """Key/value heads (grouped-query attention)."""
    max_position_embeddings: int = 9216
    """Longest position the RoPE tables cover; must be >= ``data.seq_len``."""
    dtype: Literal["float32", "bfloat16"] = "bfloat16"
    """Dtype the weights are created/loaded in. float32 with ``train.mixed_precision=bf16`` keeps fp32 master
    weights under autocast (DDP, one process); DeepSpeed keeps its own fp32 master copy, so bf16 is right there."""
    attn_implementation: Literal["sdpa", "eager", "flash_attention_2"] = "sdpa"
    """HF attention kernel. flash_attention_2 needs the flash-attn package and a GPU; sdpa/eager work on CPU."""
    gradient_checkpointing: bool = False
    """Recompute each decoder layer in backward: activations drop from ~50·d to ~2·d bytes per token per layer
    (see launch/README.md), at the cost of one extra forward."""
    dropout: float = 0.0
    """Emu3's ``attention_dropout``, which the HF model also applies to embeddings and residuals (its default
    0.1 is set on purpose here, never inherited)."""

    def __post_init__(self) -> None:
        _check(
            self.hidden_size % self.num_attention_heads == 0,
            "model.hidden_size must divide by num_attention_heads",
        )
        _check(
            self.num_attention_heads % self.num_key_value_heads == 0,
            "model.num_attention_heads must divide by num_key_value_heads",
        )
        _check(0.0 <= self.dropout < 1.0, f"model.dropout must be in [0, 1), got {self.dropout}")

    def text_config_kwargs(self) -> dict[str, Any]:
        """Every size of ``transformers.Emu3TextConfig`` set explicitly (its defaults are the 8.5B model)."""
        return {
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "max_position_embeddings": self.max_position_embeddings,
            "attention_dropout": self.dropout,
        }


@dataclass(frozen=True)
class ActionTokenizerConfig:
    """The action tokenizer the shards were made with."""

    path: str | None = None
    """Directory of a saved action tokenizer (``save_pretrained``: OmniSAT or a baseline). None: the smoke build's
    (``data.build_smoke_data``); a pretokenized dataset needs it set."""


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how long a packed row is."""

    mixture: str = "robot_human_4to1"
    """Mixture table ``data_mixing/<mixture>.yaml`` (embodiments, shards, weights)."""
    shard_dir: str = "data/shards"
    """Directory of the pretokenized webdataset shards the mixture names, relative to the working directory."""
    seq_len: int = 8192
    """Tokens per packed row."""
    build_smoke_data: bool = False
    """Before training, build the smoke shards from the real episodes bundled with the package into ``shard_dir``
    (CPU smoke, CI): the recipe does it with :func:`omnisat_train.smoke.prepare.with_smoke_data`."""
    num_workers: int = 4
    """DataLoader worker processes per rank."""
    max_frames: int | None = None
    """Keyframes per sample at most (None: as many as fit ``seq_len``). 1 trains a policy that sees only the
    current frame, which is what the inference prompt of :class:`~omnisat_train.policy.Policy` holds."""
    state_jitter: int = 0
    """Training augmentation: move every state token up to this many bins (uniform, clipped to the end bins;
    0: off). Needs state tokens in the text tokenizer (:class:`~omnisat_train.core.state.StateJitter`)."""

    def __post_init__(self) -> None:
        _check(self.seq_len >= 16, f"data.seq_len must be >= 16, got {self.seq_len}")
        _check(self.max_frames is None or self.max_frames >= 1, "data.max_frames must be >= 1 or None")
        _check(self.num_workers >= 0, "data.num_workers must be >= 0")
        _check(self.state_jitter >= 0, f"data.state_jitter must be >= 0, got {self.state_jitter}")


@dataclass(frozen=True)
class TrainConfig:
    """Optimizer, schedule, batch arithmetic and the run's stopping rules."""

    lr: float = 5e-5
    """AdamW peak learning rate."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    eps: float = 1e-8
    """AdamW epsilon."""
    weight_decay: float = 0.1
    """AdamW decoupled weight decay (not applied to norms and biases)."""
    global_batch_size: int | None = 256
    """Packed rows per optimizer step over all ranks. None: ``grad_accum_steps × micro_batch_size × world``."""
    micro_batch_size: int = 1
    """Packed rows per rank per forward/backward."""
    grad_accum_steps: int | None = None
    """Micro-batches per optimizer step: THE one place gradient accumulation is decided (the DeepSpeed JSONs say
    "auto", the accelerate YAMLs say nothing). None derives it from ``global_batch_size``; if both are set they
    must agree. Read it through :meth:`grad_accum_steps_for`."""
    mixed_precision: Literal["no", "bf16", "fp16"] = "bf16"
    """accelerate's mixed precision; also fills the DeepSpeed JSONs' ``bf16.enabled: "auto"``."""
    epochs: float = 10.0
    """Passes over the training mixture (an epoch is defined by the data pipeline's epoch length)."""
    warmup_epochs: float = 1.0
    """Linear warmup length in epochs (ignored when ``warmup_steps`` is set)."""
    warmup_steps: int | None = None
    """Linear warmup length in optimizer steps; overrides ``warmup_epochs``."""
    max_steps: int | None = None
    """Stop after this many optimizer steps; overrides ``epochs`` (the schedule ends here too)."""
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    """Shape after warmup: cosine decay to ``min_lr_ratio × lr``, or constant."""
    min_lr_ratio: float = 0.0
    """Final learning rate of the cosine as a fraction of ``lr``."""
    clip_grad_norm: float | None = 1.0
    """Global gradient-norm clip (also fills DeepSpeed's ``gradient_clipping``); None disables clipping."""
    seed: int = 42
    """Seed of model init, data order and every random choice of the run."""
    nonfinite_patience: int = 10
    """A NaN/inf loss skips the step; this many in a row stop the run with a checkpoint and a clear message."""

    def __post_init__(self) -> None:
        _check(self.lr > 0, f"train.lr must be > 0, got {self.lr}")
        _check(all(0.0 <= b < 1.0 for b in self.betas), f"train.betas must be in [0, 1), got {self.betas}")
        _check(self.micro_batch_size >= 1, "train.micro_batch_size must be >= 1")
        _check(
            self.global_batch_size is not None or self.grad_accum_steps is not None,
            "set train.global_batch_size or train.grad_accum_steps (both are None)",
        )
        _check(
            self.global_batch_size is None or self.global_batch_size >= 1,
            "train.global_batch_size must be >= 1",
        )
        _check(
            self.grad_accum_steps is None or self.grad_accum_steps >= 1, "train.grad_accum_steps must be >= 1"
        )
        _check(self.epochs > 0, f"train.epochs must be > 0, got {self.epochs}")
        _check(self.warmup_epochs >= 0, "train.warmup_epochs must be >= 0")
        _check(self.warmup_steps is None or self.warmup_steps >= 0, "train.warmup_steps must be >= 0")
        _check(self.max_steps is None or self.max_steps >= 1, "train.max_steps must be >= 1")
        _check(0.0 <= self.min_lr_ratio <= 1.0, "train.min_lr_ratio must be in [0, 1]")
        _check(
            self.clip_grad_norm is None or self.clip_grad_norm > 0, "train.clip_grad_norm must be > 0 or None"
        )
        _check(self.nonfinite_patience >= 1, "train.nonfinite_patience must be >= 1")

    def grad_accum_steps_for(self, world_size: int) -> int:
        """Gradient-accumulation steps for ``world_size`` data-parallel ranks (the recipe passes this to
        ``Accelerator(gradient_accumulation_steps=...)`` and into the DeepSpeed JSON's "auto")."""
        per_micro_step = self.micro_batch_size * world_size
        if self.grad_accum_steps is not None:
            if (
                self.global_batch_size is not None
                and self.grad_accum_steps * per_micro_step != self.global_batch_size
            ):
                raise ValueError(
                    f"train.grad_accum_steps={self.grad_accum_steps} × micro_batch_size={self.micro_batch_size} × "
                    f"world_size={world_size} = {self.grad_accum_steps * per_micro_step} rows per step, but "
                    f"train.global_batch_size={self.global_batch_size}; set one of them to none"
                )
            return self.grad_accum_steps
        assert self.global_batch_size is not None  # __post_init__
        if self.global_batch_size % per_micro_step:
            raise ValueError(
                f"train.global_batch_size={self.global_batch_size} is not a multiple of micro_batch_size="
                f"{self.micro_batch_size} × world_size={world_size}"
            )
        return self.global_batch_size // per_micro_step

    def schedule_steps(self, steps_per_epoch: int) -> tuple[int, int]:
        """``(warmup_steps, total_steps)`` in optimizer steps, given the data pipeline's epoch length."""
        if steps_per_epoch < 1:
            raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
        total = self.max_steps if self.max_steps is not None else math.ceil(self.epochs * steps_per_epoch)
        warmup = (
            self.warmup_steps
            if self.warmup_steps is not None
            else round(self.warmup_epochs * steps_per_epoch)
        )
        return min(warmup, total), total

    def lr_multiplier(self, step: int, warmup_steps: int, total_steps: int) -> float:
        """Learning-rate factor for optimizer step ``step`` (0-based): linear warmup from ``1/warmup`` to 1,
        then cosine to ``min_lr_ratio`` at ``total_steps`` (or constant). A ``LambdaLR`` lambda."""
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        if self.lr_schedule == "constant":
            return 1.0
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return self.min_lr_ratio + (1.0 - self.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class EvalConfig:
    """Held-back episodes, decoded and compared in original units."""

    every_steps: int = 500
    """Evaluate every this many optimizer steps (and at the end); 0 disables evaluation."""
    holdout_episodes: int = 8
    """Episodes per embodiment held back from training (chosen by a stable hash of the episode id)."""
    horizon: int | None = None
    """Action steps decoded and compared per chunk; None uses the chunk length of the data."""
    plot_episodes: int = 1
    """Decoded-vs-true trajectory plots logged per embodiment at each evaluation."""
    structured: bool = False
    """Generate packets under the tokenizer's packet grammar (every packet decodes strictly, as a deployed policy
    would run); off, ``eval/invalid_frac`` measures how well the model has learned the packet structure itself."""

    def __post_init__(self) -> None:
        _check(self.every_steps >= 0, "eval.every_steps must be >= 0")
        _check(self.holdout_episodes >= 0, "eval.holdout_episodes must be >= 0")
        _check(self.horizon is None or self.horizon >= 1, "eval.horizon must be >= 1")


@dataclass(frozen=True)
class CheckpointConfig:
    """When checkpoints are written and how many stay on disk."""

    every_steps: int = 1000
    """Write a checkpoint every this many optimizer steps (and at the end, on preemption, on a NaN stop)."""
    keep_last: int = 3
    """Numbered checkpoints kept; older ones are deleted after a new one is complete."""
    trust_foreign_deepspeed_state: bool = False
    """DeepSpeed's engine state loads with ``torch.load(weights_only=False)``: unpickling can run arbitrary code.
    Resuming this run directory's own checkpoints is allowed; ``--resume_from`` another run's DeepSpeed checkpoint
    needs this set, as a statement that you trust whoever wrote it."""

    def __post_init__(self) -> None:
        _check(self.every_steps >= 1, "checkpoint.every_steps must be >= 1")
        _check(self.keep_last >= 1, "checkpoint.keep_last must be >= 1")


@dataclass(frozen=True)
class LoggingConfig:
    """wandb and the JSONL metrics file."""

    wandb_mode: Literal["auto", "online", "offline", "disabled"] = "auto"
    """auto: ``WANDB_MODE`` if set, else online with a ``WANDB_API_KEY``, else offline (``wandb sync`` later)."""
    project: str = "omnisat-train"
    """wandb project."""
    entity: str | None = None
    """wandb entity (team); None uses the default of the API key."""
    every_steps: int = 10
    """Log training metrics every this many optimizer steps."""

    def __post_init__(self) -> None:
        _check(self.every_steps >= 1, "logging.every_steps must be >= 1")


@dataclass(frozen=True)
class DistributedConfig:
    """How processes talk. The launcher (accelerate launch / torchrun / Slurm) decides how many there are."""

    deepspeed_config: str | None = None
    """A DeepSpeed JSON (``launch/ds_zero*.json``) the recipe hands to accelerate itself: for torchrun or one
    process. None uses whatever ``accelerate launch --config_file launch/...yaml`` set up (or DDP / no
    distribution)."""
    backend: Literal["auto", "nccl", "gloo"] = "auto"
    """Process-group backend: auto is nccl with CUDA and gloo without (accelerate needs gloo spelled out on
    CPU, or DeepSpeed sees a different world size than accelerate)."""
    expected_world_size: int | None = None
    """Fail at start unless exactly this many processes run (``accelerate launch --cpu --num_processes 2``
    silently starts one)."""


@dataclass(frozen=True)
class RecipeConfig:
    """One training run."""

    name: str
    """Registry name of the recipe."""
    model: ModelConfig = ModelConfig()
    """The decoder."""
    action_tokenizer: ActionTokenizerConfig = ActionTokenizerConfig()
    """The action tokenizer."""
    data: DataConfig = DataConfig()
    """Data mixture and packing length."""
    train: TrainConfig = TrainConfig()
    """Optimizer, schedule, batch arithmetic."""
    loss: LossConfig = LossConfig()  # noqa: RUF009 (frozen: a shared default instance is safe)
    """Per-type loss weights and the cross-entropy memory knobs (the plugin core's own config)."""
    eval: EvalConfig = EvalConfig()
    """Evaluation on held-back episodes."""
    checkpoint: CheckpointConfig = CheckpointConfig()
    """Checkpoint cadence and retention."""
    logging: LoggingConfig = LoggingConfig()
    """wandb and metric logging."""
    distributed: DistributedConfig = DistributedConfig()
    """Process group and DeepSpeed."""
    output_dir: str = "runs"
    """Parent of the run directory."""
    run_name: str | None = None
    """Run directory name under ``output_dir``; None uses the recipe name."""
    resume: bool = False
    """Continue from the latest complete checkpoint of the run directory (exact: weights, optimizer,
    scheduler, RNG, data position, wandb run); a fresh start if there is none yet, so a first run and a requeued
    one use the same command."""
    resume_from: str | None = None
    """Continue from this checkpoint directory instead (implies resume)."""

    def __post_init__(self) -> None:
        _check(bool(self.name), "name must not be empty")
        _check(
            self.data.seq_len <= self.model.max_position_embeddings or self.model.path is not None,
            f"data.seq_len={self.data.seq_len} exceeds model.max_position_embeddings="
            f"{self.model.max_position_embeddings}",
        )

    @property
    def run_dir(self) -> Path:
        """``<output_dir>/<run_name or name>``: metrics, wandb files and ``checkpoints/`` live here."""
        return Path(self.output_dir) / (self.run_name or self.name)

    @property
    def resuming(self) -> bool:
        return self.resume or self.resume_from is not None


# --------------------------------------------------------------------------------------------------------------
# Serialization: a plain json-able dict (tuples become lists) and back, strictly typed.


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain json-able data."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(data: dict[str, Any], cls: type = RecipeConfig) -> Any:
    """Rebuild a config from :func:`config_to_dict` output; unknown keys and wrong types are errors."""
    return _from_json(data, cls, cls.__name__)


def save_config_json(cfg: RecipeConfig, path: str | os.PathLike) -> Path:
    """Write the resolved config atomically (temp file + rename)."""
    from omnisat_train.atomic import atomic_write_text

    path = Path(path)
    atomic_write_text(path, json.dumps(config_to_dict(cfg), indent=2, sort_keys=True) + "\n")
    return path


def load_config_json(path: str | os.PathLike) -> RecipeConfig:
    return config_from_dict(json.loads(Path(path).read_text()))


def _from_json(value: Any, tp: Any, where: str) -> Any:
    """The inverse of ``dataclasses.asdict`` + json for the field types used here, strictly: unknown keys and
    wrong types raise, naming the field."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        if value is None:
            return None
        return _from_json(value, args[0], where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected an object for {tp.__name__}, got {type(value).__name__}")
        hints = typing.get_type_hints(tp)
        unknown = sorted(set(value) - set(hints))
        if unknown:
            raise KeyError(f"{where}: unknown field(s) {unknown}; known: {sorted(hints)}")
        return tp(**{k: _from_json(v, hints[k], f"{where}.{k}") for k, v in value.items()})
    if typing.get_origin(tp) is Literal:
        if value not in typing.get_args(tp):
            raise ValueError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if typing.get_origin(tp) is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError(f"{where}: expected a list, got {type(value).__name__}")
        items = [args[0]] * len(value) if args[-1] is Ellipsis else args
        if len(items) != len(value):
            raise ValueError(f"{where}: expected {len(items)} values, got {len(value)}")
        return tuple(_from_json(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, items)))
    ok = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}.get(tp)
    if ok is None:
        raise TypeError(f"{where}: unsupported field type {tp}")
    if not isinstance(value, ok) or (tp is not bool and isinstance(value, bool)):
        raise TypeError(f"{where}: expected {tp.__name__}, got {value!r}")
    return float(value) if tp is float else value
