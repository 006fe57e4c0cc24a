"""What a resume may change: the checkpoint's saved config against the one the resumed run was started with.

A resume is exact when it continues the saved run as if it had never stopped. Some settings are part of that
state -- the model, the data order and the packed batches, precision, seeds -- and changing them on resume gives
a run that is neither the old one nor a clean new one: those are refused, with the setting named. Others are
choices a user legitimately revisits mid-run -- the learning rate, the schedule's end, clipping, loss weights,
evaluation and logging cadence -- and those are applied (the optimizer's and scheduler's restored values are
overwritten, see :func:`apply_optimizer_settings`) and logged. To train on with a refused change, start a new run
from the weights instead: ``--model.path <checkpoint>/pretrained_model``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: Settings that may change on resume: applied from the new config, each change logged.
SAFE_ON_RESUME: tuple[str, ...] = (
    # where the run lives and how it was asked to resume
    "name", "output_dir", "run_name", "resume", "resume_from",
    # optimizer hyperparameters and the schedule (applied to the restored optimizer / scheduler)
    "train.lr", "train.betas", "train.eps", "train.weight_decay", "train.clip_grad_norm", "train.max_steps",
    "train.epochs", "train.lr_schedule", "train.min_lr_ratio", "train.warmup_steps", "train.warmup_epochs",
    "train.nonfinite_patience",
    # the objective's weights and memory knobs (same targets, same batches)
    "loss.lambda_act", "loss.lambda_vis", "loss.chunk_size", "loss.recompute_logits",
    # cadences and sinks (not eval.holdout_episodes: the held-back split decides the training episodes)
    "eval.every_steps", "eval.horizon", "eval.plot_episodes", "eval.structured", "checkpoint.", "logging.",
    # the tokenizer's location (its content hash is checked against the checkpoint separately), the shards'
    # location (their tokenizer hash is checked on read), the smoke build switch, the launch check
    "action_tokenizer.", "data.shard_dir", "data.build_smoke_data", "distributed.expected_world_size",
    # numerics-only model switches: the same weights and the same function
    "model.gradient_checkpointing", "model.attn_implementation", "model.tokenizer_path",
)  # fmt: skip


@dataclass(frozen=True)
class ConfigChange:
    key: str
    """Dotted config path, e.g. ``train.lr``."""
    saved: Any
    new: Any

    def __str__(self) -> str:
        return f"{self.key}: {self.saved!r} -> {self.new!r}"


def flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"train": {"lr": 1}}`` -> ``{"train.lr": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def is_safe(key: str) -> bool:
    return any(key == s or (s.endswith(".") and key.startswith(s)) for s in SAFE_ON_RESUME)


def check_resume_config(
    saved: Mapping[str, Any], new: Mapping[str, Any], *, checkpoint: str
) -> list[ConfigChange]:
    """The safe changes between ``saved`` (the checkpoint's ``train_config.json``) and ``new`` (both
    ``config_to_dict`` trees); raises ``ValueError`` naming every refused change."""
    a, b = flatten(saved), flatten(new)
    changes = [
        ConfigChange(k, a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)
    ]
    refused = [c for c in changes if not is_safe(c.key)]
    if refused:
        raise ValueError(
            f"cannot resume {checkpoint} with changed settings that break an exact resume: "
            + "; ".join(map(str, refused))
            + ". Resume with the saved values, or start a new run from the weights "
            f"(--model.path {checkpoint}/pretrained_model --run_name NEW)"
        )
    return changes


def apply_optimizer_settings(optimizer: Any, scheduler: Any, train_cfg: Any) -> None:
    """Overwrite what ``load_state_dict`` restored with the resumed run's optimizer settings.

    The optimizer's state dict carries its param groups' ``lr``, ``betas``, ``eps``, ``weight_decay``, and
    ``LambdaLR`` keeps ``base_lrs``: without this a changed ``--train.lr`` on resume would be ignored. Weight decay
    is only on the decayed group (norms and biases keep 0, see ``build_optimizer``). The schedule's lambda is
    rebuilt from the new config by the loop, so the current step's learning rate is recomputed here.
    """
    groups = optimizer.param_groups
    for group in groups:
        group["initial_lr"] = train_cfg.lr
        group["betas"] = tuple(train_cfg.betas)
        group["eps"] = train_cfg.eps
    groups[0]["weight_decay"] = train_cfg.weight_decay  # build_optimizer: group 0 decays, group 1 never does
    scheduler.base_lrs = [train_cfg.lr for _ in groups]
    lrs = [
        base * fn(scheduler.last_epoch)
        for base, fn in zip(scheduler.base_lrs, scheduler.lr_lambdas, strict=True)
    ]
    for group, lr in zip(groups, lrs, strict=True):
        group["lr"] = lr
    scheduler._last_lr = lrs
