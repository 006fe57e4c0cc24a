"""The trainer's checkpoint component: which checkpoint a run resumes from, what a checkpoint holds, and when one
is written. The file format and its atomicity are :mod:`omnisat_train.training.checkpoint`'s."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omnisat_train.training.checkpoint import (
    PRETRAINED_MODEL,
    RUN_CONFIG,
    TrainingProgress,
    find_latest_checkpoint,
    list_checkpoints,
    load_training_state,
    read_json,
    read_manifest,
    save_checkpoint,
)
from omnisat_train.training.config import RecipeConfig, config_to_dict
from omnisat_train.training.resume_check import apply_optimizer_settings, check_resume_config

log = logging.getLogger("omnisat_train.train")


class Checkpointer:
    """Writes ``<run>/checkpoints/<step>`` every ``checkpoint.every_steps`` and on demand; resumes a run.

    ``extra_files`` returns what ``pretrained_model/`` holds besides the weights (action vocab and tokenizer, text
    tokenizer, normalization stats): everything inference needs, in one directory.
    """

    def __init__(
        self, cfg: RecipeConfig, accelerator: Any, extra_files: Callable[[], dict[str, Any]]
    ) -> None:
        self.cfg, self.accelerator, self.extra_files = cfg, accelerator, extra_files
        self.run_dir = cfg.run_dir
        self.last: Path | None = None
        """The newest checkpoint this run wrote or resumed from."""
        self.seconds = 0.0
        """Time spent writing checkpoints."""

    # ---- which checkpoint --------------------------------------------------------------------------------------
    def to_resume(self) -> Path | None:
        """``resume_from``, the newest checkpoint with ``--resume`` (None for a first run), and an error when a
        fresh start would mix two runs in one directory."""
        cfg = self.cfg
        if cfg.resume_from is not None:
            return Path(cfg.resume_from)
        if cfg.resume:
            found = find_latest_checkpoint(self.run_dir)
            if found is None and self.accelerator.is_main_process:
                log.info("--resume: no checkpoint in %s yet, starting fresh", self.run_dir)
            return found
        existing = list_checkpoints(self.run_dir)
        if existing:
            raise FileExistsError(
                f"{self.run_dir} already holds a run (checkpoint {existing[-1].name}); pass --resume to continue "
                "it, --run_name NAME to start another one, or delete the folder"
            )
        return None

    # ---- resume ------------------------------------------------------------------------------------------------
    def resume(self, checkpoint: Path, action_tokenizer_hash: str, *, model: Any, optimizer: Any, scheduler: Any,
               loader: Any) -> TrainingProgress:  # fmt: skip
        """Weights, optimizer, scheduler, RNG, loader position and counters from ``checkpoint``, after checking
        it was trained with this action tokenizer and with compatible settings."""
        stored = read_manifest(checkpoint).get("action_tokenizer_content_hash")
        if stored != action_tokenizer_hash:
            raise ValueError(
                f"{checkpoint} was trained with action tokenizer {stored}, this run uses {action_tokenizer_hash}"
            )
        changes = self._check_settings(checkpoint)
        progress = load_training_state(
            checkpoint, accelerator=self.accelerator, model=model, optimizer=optimizer, scheduler=scheduler,
            trust_deepspeed_state=self._trusts(checkpoint),
        )  # fmt: skip
        if changes:
            apply_optimizer_settings(optimizer, scheduler, self.cfg.train)
        loader.load_state_dict(progress.data_state["loader"])
        self.last = checkpoint
        if self.accelerator.is_main_process:
            log.info("resumed from %s at step %d", checkpoint, progress.step)
        return progress

    def _check_settings(self, checkpoint: Path) -> list[Any]:
        """Refuse setting changes that break an exact resume; log the ones that are applied."""
        saved = checkpoint / PRETRAINED_MODEL / RUN_CONFIG
        if not saved.is_file():
            log.warning(
                "%s has no %s: resuming without checking for changed settings", checkpoint, RUN_CONFIG
            )
            return []
        changes = check_resume_config(read_json(saved), config_to_dict(self.cfg), checkpoint=str(checkpoint))
        changes = [c for c in changes if c.key not in ("resume", "resume_from")]
        if changes and self.accelerator.is_main_process:
            log.warning(
                "resuming %s with changed settings (applied): %s", checkpoint, "; ".join(map(str, changes))
            )
        return changes

    def _trusts(self, checkpoint: Path) -> bool:
        """DeepSpeed engine states load with pickle: trusted when this run directory wrote them (``--resume``),
        otherwise only with ``checkpoint.trust_foreign_deepspeed_state``."""
        own = checkpoint.resolve().parent.parent == self.run_dir.resolve()
        return own or self.cfg.checkpoint.trust_foreign_deepspeed_state

    # ---- save --------------------------------------------------------------------------------------------------
    def due(self, step: int) -> bool:
        return step % self.cfg.checkpoint.every_steps == 0

    def save(self, progress: TrainingProgress, action_tokenizer_hash: str, *, model: Any, optimizer: Any,
             scheduler: Any, loader: Any) -> Path:  # fmt: skip
        """Write the checkpoint of ``progress.step`` (every rank calls it)."""
        t0 = time.perf_counter()
        progress.data_state = {"loader": loader.state_dict()}
        self.last = save_checkpoint(
            self.run_dir, accelerator=self.accelerator, model=model, progress=progress, optimizer=optimizer,
            scheduler=scheduler, extra_files=self.extra_files(), run_config=config_to_dict(self.cfg),
            action_tokenizer_hash=action_tokenizer_hash, keep_last=self.cfg.checkpoint.keep_last,
        )  # fmt: skip
        self.seconds += time.perf_counter() - t0
        if self.accelerator.is_main_process:
            log.info("checkpoint %s", self.last)
        return self.last
