"""The DeepSpeed JSONs in ``launch/`` and their ``"auto"`` values.

The JSONs say ``"auto"`` for everything the recipe config decides (batch sizes, gradient accumulation,
clipping, precision) and for the bucket sizes accelerate derives from the model width. Left to itself,
accelerate fills ``gradient_clipping: "auto"`` with a hard-coded 1.0 and never fills optimizer betas/eps, so the
recipe fills its own values first (:func:`resolve_deepspeed_config`) with exactly the keys accelerate uses
(``Accelerator._prepare_deepspeed``), and accelerate finds nothing left to guess. A value written into a JSON
that disagrees with the recipe is an error, not a silent override: gradient accumulation lives in one place.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omnisat_train.training.config import RecipeConfig

#: Keys the recipe config owns: a JSON may say "auto" or the same value, never a different one.
RECIPE_OWNED_KEYS = (
    "train_micro_batch_size_per_gpu",
    "train_batch_size",
    "gradient_accumulation_steps",
    "gradient_clipping",
    "bf16.enabled",
    "fp16.enabled",
    "optimizer.params.lr",
    "optimizer.params.betas",
    "optimizer.params.eps",
    "optimizer.params.weight_decay",
)

#: accelerate's launcher variables that would set a recipe-owned value behind the recipe's back.
_LAUNCHER_OVERRIDES = {
    "ACCELERATE_GRADIENT_ACCUMULATION_STEPS": "train.grad_accum_steps / train.global_batch_size",
    "ACCELERATE_GRADIENT_CLIPPING": "train.clip_grad_norm",
}


def load_deepspeed_config(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"DeepSpeed config {path} not found (paths are relative to the working directory)"
        )
    config = json.loads(path.read_text())
    if "zero_optimization" not in config:
        raise ValueError(f"DeepSpeed config {path}: no zero_optimization section (accelerate requires one)")
    return config


def recipe_auto_values(
    cfg: RecipeConfig, *, world_size: int, hidden_size: int | None = None
) -> dict[str, Any]:
    """The values for the JSONs' "auto" keys, under accelerate's dotted names. ``hidden_size`` adds the
    bucket sizes accelerate would derive from ``model.config.hidden_size`` (same formulas)."""
    train = cfg.train
    grad_accum = train.grad_accum_steps_for(world_size)
    values: dict[str, Any] = {
        "train_micro_batch_size_per_gpu": train.micro_batch_size,
        "gradient_accumulation_steps": grad_accum,
        "train_batch_size": train.micro_batch_size * grad_accum * world_size,
        # DeepSpeed clips inside engine.step (accelerator.clip_grad_norm_ only reads the norm back); 0 = off.
        "gradient_clipping": train.clip_grad_norm if train.clip_grad_norm is not None else 0.0,
        "bf16.enabled": train.mixed_precision == "bf16",
        "fp16.enabled": train.mixed_precision == "fp16",
        "optimizer.params.lr": train.lr,
        "optimizer.params.betas": list(train.betas),
        "optimizer.params.eps": train.eps,
        "optimizer.params.weight_decay": train.weight_decay,
    }
    if hidden_size is not None:
        values.update(
            {
                "zero_optimization.reduce_bucket_size": hidden_size * hidden_size,
                "zero_optimization.stage3_prefetch_bucket_size": int(0.9 * hidden_size * hidden_size),
                "zero_optimization.stage3_param_persistence_threshold": 10 * hidden_size,
            }
        )
    return values


def fill_auto(config: Mapping[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``config`` with each ``"auto"`` leaf whose dotted key is in ``values`` replaced. A recipe-owned
    key holding a concrete value different from ``values`` raises ``ValueError``."""
    out = copy.deepcopy(dict(config))
    mismatches = []

    def walk(node: dict[str, Any], prefix: str) -> None:
        for key, value in node.items():
            dotted = prefix + key
            if isinstance(value, dict):
                walk(value, dotted + ".")
            elif value == "auto":
                if dotted in values:
                    node[key] = values[dotted]
            elif dotted in RECIPE_OWNED_KEYS and dotted in values and value != values[dotted]:
                mismatches.append(f"{dotted}: json has {value!r}, the recipe config gives {values[dotted]!r}")

    walk(out, "")
    if mismatches:
        raise ValueError(
            'DeepSpeed config disagrees with the recipe config (set these to "auto" in the JSON and change the '
            "recipe instead):\n  " + "\n  ".join(mismatches)
        )
    return out


def unresolved_auto(config: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys still set to ``"auto"``."""
    out = []
    for key, value in config.items():
        if isinstance(value, Mapping):
            out += unresolved_auto(value, f"{prefix}{key}.")
        elif value == "auto":
            out.append(prefix + key)
    return out


def resolve_deepspeed_config(
    config: str | os.PathLike | Mapping[str, Any],
    cfg: RecipeConfig,
    *,
    world_size: int,
    hidden_size: int | None = None,
) -> dict[str, Any]:
    """Load (if a path) and fill a DeepSpeed config with the recipe's values. With ``hidden_size`` nothing may
    stay "auto"; without it the bucket sizes stay "auto" for accelerate to fill from the model in ``prepare``."""
    config = load_deepspeed_config(config) if isinstance(config, str | os.PathLike) else dict(config)
    filled = fill_auto(config, recipe_auto_values(cfg, world_size=world_size, hidden_size=hidden_size))
    left = unresolved_auto(filled)
    if hidden_size is not None and left:
        raise ValueError(f'DeepSpeed config: no value for the "auto" keys {left}')
    return filled


def zero_stage(config: Mapping[str, Any]) -> int:
    return int(config["zero_optimization"].get("stage", 0))


def uses_cpu_offload(config: Mapping[str, Any]) -> bool:
    """True when optimizer states live on the CPU: the optimizer must then be
    ``deepspeed.ops.adam.DeepSpeedCPUAdam`` (DeepSpeed refuses a torch optimizer there)."""
    zero = config["zero_optimization"]
    return any(
        zero.get(k, {}).get("device", "none") in ("cpu", "nvme")
        for k in ("offload_optimizer", "offload_param")
    )


def check_launcher_env(env: Mapping[str, str] | None = None) -> None:
    """Refuse launcher settings that would silently replace recipe values (``accelerate launch
    --gradient_accumulation_steps`` or a YAML ``deepspeed_config.gradient_accumulation_steps`` set
    ``ACCELERATE_GRADIENT_ACCUMULATION_STEPS``, which beats the value passed to ``Accelerator``)."""
    env = os.environ if env is None else env
    for var, field in _LAUNCHER_OVERRIDES.items():
        if env.get(var):
            raise ValueError(
                f"{var}={env[var]} is set by the launcher; set {field} in the recipe config instead "
                "(--train.... override) and remove it from the accelerate command/YAML"
            )
