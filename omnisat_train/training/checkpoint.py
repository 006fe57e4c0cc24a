"""Atomic checkpoints in lerobot's layout, and exact resume.

    <run>/checkpoints/
        000500/
            pretrained_model/            what inference needs: loads with from_pretrained, no pickle
                config.json  model.safetensors (or shards + index)  generation_config.json
                train_config.json        the resolved run config
                omnisat_checkpoint.json  manifest: step, action tokenizer content hash, extra files
                <extra files>            action vocab json, OmniSAT tokenizer dir, norm stats, ...
            training_state/              what exact resume needs
                progress.json            step, epoch, counters, wandb run id, world size
                scheduler_state.json
                optimizer_state.safetensors + optimizer_param_groups.json     (without DeepSpeed)
                deepspeed/state/...      DeepSpeed engine shards: fp32 master weights, Adam moments (with it)
                rng_state_rank{r}.safetensors      python, numpy, torch (and CUDA) generators of rank r
                data_state_rank{r}.json            rank r's data-loader position
        .tmp-000600/                     a checkpoint being written (never a checkpoint until renamed)

Every rank calls :func:`save_checkpoint` (ZeRO-3 gathers weights and DeepSpeed writes shards collectively).
Everything is written under ``.tmp-<step>``; after a barrier rank 0 renames it to ``<step>`` -- the commit
point, and the only one: the newest checkpoint is found by scanning (:func:`find_latest_checkpoint`), not
through a ``last`` link that a crash between two renames could leave one checkpoint behind -- then prunes old
checkpoints. A crash at any moment leaves the previous checkpoint intact and nothing partial that
:func:`find_latest_checkpoint` would pick; the next save cleans up.

Loading names the file and what is wrong with it (:class:`CheckpointError`). Resuming a DeepSpeed checkpoint
unpickles the engine's state (``torch.load(weights_only=False)``, DeepSpeed's own loader): only checkpoints the
run directory wrote itself are loaded unless the caller says it trusts the writer.

Under DeepSpeed the optimizer state is partitioned inside the engine, so the engine writes it
(``engine.save_checkpoint``, what ``accelerator.save_state`` calls for DeepSpeed too; calling it directly avoids
save_state's second copy of the weights and its pickled RNG files). Under ZeRO-3 the 16-bit weights for
``pretrained_model/`` are gathered with ``accelerator.get_state_dict`` (needs
``stage3_gather_16bit_weights_on_model_save: true``, set in launch/ds_zero3*.json).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from omnisat_train.training.state_files import (
    CheckpointError,
    _jsonable,
    _load_optimizer,
    _reading,
    _save_optimizer,
    _write_json,
    load_rng_state,
    read_json,
    save_rng_state,
)

CHECKPOINTS = "checkpoints"
PRETRAINED_MODEL = "pretrained_model"
TRAINING_STATE = "training_state"
MANIFEST = "omnisat_checkpoint.json"
RUN_CONFIG = "train_config.json"

_STEP_DIR = re.compile(r"^\d{6,}$")
_DS_TAG = "state"
# Names save_checkpoint writes itself (README.md: the model card), never an extra file.
_RESERVED = {"config.json", "generation_config.json", "model.safetensors", "model.safetensors.index.json",
             MANIFEST, RUN_CONFIG, "README.md"}  # fmt: skip


@dataclass
class TrainingProgress:
    """Where the run is. ``step`` counts completed optimizer steps."""

    step: int
    """Optimizer steps completed (the checkpoint directory's number)."""
    epoch: int = 0
    """Current epoch of the data pipeline."""
    samples_seen: int = 0
    """Samples trained on, all ranks."""
    tokens_seen: int = 0
    """Real (non-padding) tokens trained on, all ranks."""
    nonfinite_streak: int = 0
    """NaN/inf steps in a row at the time of the checkpoint."""
    nonfinite_total: int = 0
    """NaN/inf steps skipped so far."""
    wandb_run_id: str | None = None
    """The wandb run to resume."""
    data_state: dict[str, Any] = field(default_factory=dict)
    """THIS rank's data-loader state dict (json-able); saved per rank."""


# --------------------------------------------------------------------------------------------------------------
# Finding checkpoints


def checkpoints_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / CHECKPOINTS


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints of a run, oldest first (temp and trash directories never match)."""
    root = checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if _STEP_DIR.match(p.name) and p.is_dir() and not p.is_symlink()]
    return sorted(
        (p for p in found if (p / TRAINING_STATE / "progress.json").is_file()), key=lambda p: int(p.name)
    )


def find_latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The newest complete checkpoint of ``run_dir`` (for ``--resume``), or None if there is none yet."""
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


# --------------------------------------------------------------------------------------------------------------
# Saving


def save_checkpoint(
    run_dir: str | os.PathLike,
    *,
    accelerator: Any,
    model: Any,
    progress: TrainingProgress,
    optimizer: Any = None,
    scheduler: Any = None,
    extra_files: Mapping[str, Any] | None = None,
    run_config: Mapping[str, Any] | None = None,
    action_tokenizer_hash: str | None = None,
    keep_last: int | None = None,
) -> Path:
    """Write ``<run>/checkpoints/<step:06d>`` atomically; call on EVERY rank. Returns the checkpoint path.

    ``extra_files`` go into ``pretrained_model/`` by name; a value is written according to its type: a path
    (file or directory) is copied, a mapping/list is dumped as json, ``bytes`` are written as is, ``str`` as
    UTF-8 text, and a callable is called with the destination path (e.g. ``tokenizer.save_pretrained``).
    ``keep_last`` prunes older checkpoints once this one is complete.
    """
    root = checkpoints_dir(run_dir)
    final = root / f"{progress.step:06d}"
    tmp = root / f".tmp-{progress.step:06d}"
    main = accelerator.is_main_process
    _check_extra_names(extra_files or {})
    if main:
        root.mkdir(parents=True, exist_ok=True)
        _remove_stale(root)
        (tmp / PRETRAINED_MODEL).mkdir(parents=True)
        (tmp / TRAINING_STATE).mkdir()
    accelerator.wait_for_everyone()

    # --- pretrained_model/: 16-bit weights gathered from all ranks under ZeRO-3 (a collective) ---------------
    state_dict = accelerator.get_state_dict(model)
    if main:
        pretrained = tmp / PRETRAINED_MODEL
        # safetensors: the only format of transformers 5 and the default since 4.35.
        accelerator.unwrap_model(model).save_pretrained(pretrained, state_dict=state_dict)
        for name, value in (extra_files or {}).items():
            _write_extra(pretrained / name, value)
        if run_config is not None:
            _write_json(pretrained / RUN_CONFIG, run_config)
        _write_json(
            pretrained / MANIFEST,
            {
                "format_version": 1,
                "step": progress.step,
                "action_tokenizer_content_hash": action_tokenizer_hash,
                "extra_files": sorted(extra_files or {}),
                "saved_at_unix": round(time.time(), 3),
            },
        )
        from omnisat_train.training.model_card import write_checkpoint_card

        write_checkpoint_card(pretrained, step=progress.step, run_config=run_config, run_dir=run_dir,
                              action_tokenizer_hash=action_tokenizer_hash)  # README.md: the model card
    del state_dict

    # --- training_state/ ------------------------------------------------------------------------------------
    state = tmp / TRAINING_STATE
    rank = accelerator.process_index
    if _is_deepspeed_engine(accelerator, model):
        model.save_checkpoint(str(state / "deepspeed"), tag=_DS_TAG, save_latest=False)
    elif main and optimizer is not None:
        _save_optimizer(optimizer, state)
    if main:
        if scheduler is not None:
            _write_json(state / "scheduler_state.json", _jsonable(scheduler.state_dict(), "scheduler state"))
        meta = asdict(progress)
        meta.pop("data_state")
        meta.update(world_size=accelerator.num_processes, distributed_type=str(accelerator.distributed_type))
        _write_json(state / "progress.json", meta)
    save_rng_state(state / f"rng_state_rank{rank}.safetensors")
    _write_json(state / f"data_state_rank{rank}.json", _jsonable(progress.data_state, "data_state"))

    # --- commit ---------------------------------------------------------------------------------------------
    accelerator.wait_for_everyone()
    if main:
        if final.exists():  # the same step saved again (e.g. preempted right after a scheduled save)
            # Two renames, not one: a crash between them leaves .replaced-<step> whole, and the next save
            # puts it back (_remove_stale) instead of losing the step.
            replaced = root / f".replaced-{final.name}"
            os.rename(final, replaced)
            os.rename(tmp, final)
            shutil.rmtree(replaced)
        else:
            os.rename(tmp, final)
        if keep_last is not None:
            prune_checkpoints(run_dir, keep_last)
    accelerator.wait_for_everyone()
    return final


def prune_checkpoints(run_dir: str | os.PathLike, keep_last: int) -> list[Path]:
    """Delete all but the newest ``keep_last`` checkpoints (renamed away first, so a half-deleted directory
    is never mistaken for a checkpoint). Returns the deleted paths."""
    if keep_last < 1:
        raise ValueError(f"keep_last must be >= 1, got {keep_last}")
    old = list_checkpoints(run_dir)[:-keep_last]
    for path in old:
        trash = path.with_name(f".pruned-{path.name}")
        os.rename(path, trash)
        shutil.rmtree(trash)
    return old


def _remove_stale(root: Path) -> None:
    """Clean up after a crashed save: partial temp dirs and half-deleted pruned checkpoints go; a replaced
    checkpoint whose replacement never landed comes back (it was renamed whole)."""
    for p in root.iterdir():
        if p.name.startswith(".replaced-") and not (root / p.name.removeprefix(".replaced-")).exists():
            os.rename(p, root / p.name.removeprefix(".replaced-"))
        elif p.name.startswith((".tmp-", ".pruned-", ".replaced-", ".last.tmp")) or p.name == "last":
            # "last" / ".last.tmp-*": the link older versions kept; a stale one would point at a pruned step
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()


def _check_extra_names(extra: Mapping[str, Any]) -> None:
    for name in extra:
        parts = Path(name).parts
        if not name or Path(name).is_absolute() or ".." in parts or name in _RESERVED:
            raise ValueError(f"extra file name {name!r} must be a relative path inside pretrained_model/ and not "
                             f"one of {sorted(_RESERVED)}")  # fmt: skip


def _write_extra(dest: Path, value: Any) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(value, os.PathLike):
        src = Path(value)
        if src.is_dir():
            shutil.copytree(src, dest)
        elif src.is_file():
            shutil.copy2(src, dest)
        else:
            raise FileNotFoundError(f"extra file {dest.name}: source {src} does not exist")
    elif isinstance(value, Mapping | list):
        _write_json(dest, value)
    elif isinstance(value, bytes):
        dest.write_bytes(value)
    elif isinstance(value, str):
        dest.write_text(value)
    elif callable(value):
        value(dest)
        if not dest.exists():
            raise RuntimeError(f"extra file {dest.name}: the writer {value!r} created nothing at {dest}")
    else:
        raise TypeError(f"extra file {dest.name}: cannot write a {type(value).__name__}")


def _is_deepspeed_engine(accelerator: Any, model: Any) -> bool:
    if str(accelerator.distributed_type).split(".")[-1] != "DEEPSPEED":
        return False
    from deepspeed import DeepSpeedEngine

    return isinstance(model, DeepSpeedEngine)


# --------------------------------------------------------------------------------------------------------------
# Loading


def load_training_state(
    checkpoint: str | os.PathLike,
    *,
    accelerator: Any,
    model: Any,
    optimizer: Any = None,
    scheduler: Any = None,
    restore_rng: bool = True,
    allow_world_size_change: bool = False,
    trust_deepspeed_state: bool = True,
) -> TrainingProgress:
    """Restore weights, optimizer, scheduler, RNG and this rank's data state from a checkpoint written by
    :func:`save_checkpoint`; call on every rank after ``accelerator.prepare``. Returns the progress to continue
    from (its ``data_state`` is this rank's).

    RNG and data-loader states are per rank, so a different world size is an error unless
    ``allow_world_size_change`` (then both start fresh and the data position is approximate).
    ``trust_deepspeed_state=False`` refuses a DeepSpeed engine state (it is unpickled); the loop passes False for
    a checkpoint outside its own run directory unless configured otherwise.
    """
    checkpoint = Path(checkpoint)
    state = checkpoint / TRAINING_STATE
    if not (state / "progress.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint} is not a complete checkpoint (no {TRAINING_STATE}/progress.json)"
        )
    meta = read_json(state / "progress.json")
    with _reading(state / "progress.json"):
        saved_world = meta.pop("world_size")
        meta.pop("distributed_type")
        progress = TrainingProgress(**meta)
    same_world = saved_world == accelerator.num_processes
    if not same_world and not allow_world_size_change:
        raise ValueError(
            f"{checkpoint} was written by {saved_world} process(es), this run has {accelerator.num_processes}; "
            "per-rank RNG and data-loader states cannot be matched (pass allow_world_size_change=True to resume "
            "weights and optimizer only)"
        )

    if _is_deepspeed_engine(accelerator, model):
        if not trust_deepspeed_state:
            raise CheckpointError(
                f"{checkpoint}: refusing to load a DeepSpeed engine state this run did not write. DeepSpeed loads it "
                "with torch.load(weights_only=False), which runs any code a crafted file contains. If you trust "
                "whoever wrote it, pass --checkpoint.trust_foreign_deepspeed_state (or start from its weights: "
                f"--model.path {checkpoint / PRETRAINED_MODEL})"
            )
        path, _ = model.load_checkpoint(
            str(state / "deepspeed"), tag=_DS_TAG, load_module_strict=True, load_optimizer_states=True,
            load_lr_scheduler_states=False,
        )  # fmt: skip
        if path is None:
            raise FileNotFoundError(f"DeepSpeed found no engine state under {state / 'deepspeed'}")
    else:
        load_pretrained_weights(accelerator.unwrap_model(model), checkpoint / PRETRAINED_MODEL)
        if optimizer is not None:
            _load_optimizer(optimizer, state)
    if scheduler is not None:
        sched = read_json(state / "scheduler_state.json")
        with _reading(state / "scheduler_state.json"):
            scheduler.load_state_dict(sched)

    rank = accelerator.process_index
    data_state: dict[str, Any] = {}
    if same_world:
        if restore_rng:
            load_rng_state(state / f"rng_state_rank{rank}.safetensors")
        data_state = read_json(state / f"data_state_rank{rank}.json")
    progress.data_state = data_state
    return progress


def load_pretrained_weights(module: torch.nn.Module, directory: str | os.PathLike) -> None:
    """Load ``save_pretrained`` safetensors (one file or shards + index) into ``module`` in place, strictly:
    every key must match, except parameters tied to (sharing storage with) a loaded one."""
    directory = Path(directory)
    index = directory / "model.safetensors.index.json"
    if index.is_file():
        with _reading(index):
            files = sorted(set(read_json(index)["weight_map"].values()))
    elif (directory / "model.safetensors").is_file():
        files = ["model.safetensors"]
    else:
        raise FileNotFoundError(f"no safetensors weights in {directory}")
    loaded: dict[str, torch.Tensor] = {}
    for name in files:
        with _reading(directory / name):
            loaded.update(load_file(str(directory / name)))
    missing, unexpected = module.load_state_dict(loaded, strict=False)
    own = module.state_dict()
    loaded_ptrs = {own[k].data_ptr() for k in loaded if k in own}
    untied = [k for k in missing if own[k].data_ptr() not in loaded_ptrs]
    if untied or unexpected:
        raise KeyError(
            f"weights in {directory} do not match the model: missing {untied}, unexpected {unexpected}"
        )


def read_manifest(checkpoint: str | os.PathLike) -> dict[str, Any]:
    """The ``pretrained_model/omnisat_checkpoint.json`` manifest of a checkpoint."""
    return read_json(Path(checkpoint) / PRETRAINED_MODEL / MANIFEST)
