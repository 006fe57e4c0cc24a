"""The trainer: :func:`train` runs one recipe end to end; :meth:`Trainer.step` is one optimizer step.

    Trainer(cfg)                 accelerator, run-directory lock, shards + tokenizers, model + action vocab,
                                 optimizer + schedule, accelerator.prepare, and the components:
        .checkpointer            which checkpoint to resume, what a checkpoint holds, when one is written
        .evaluator               held-back episodes, decoded in original units, every eval.every_steps
        .metrics                 the logged window, its cadence, the run's totals (JSONL + wandb)
    Trainer.train()              resume -> loop of step() -> account -> preempted? -> periodic work -> finish
    Trainer.step(micro_batches)  (state jitter ->) accumulate -> autocast -> backward -> clip on sync -> step (:mod:`.step`)

A step whose loss is NaN/inf on any rank is skipped (counted as ``health/nonfinite_steps``); after
``train.nonfinite_patience`` in a row the run stops with a checkpoint of the last good weights. SIGTERM/SIGUSR1
finish the step, write a checkpoint and end the run as ``preempted`` (the recipe exits 75).

The action tokenizer is a parameter, not a hard-wired OmniSAT: ``train(cfg, action_tokenizer=...)`` trains the
same loop on the same episodes with another tokenizer's ids (the benchmarks compare them this way).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch

from omnisat_train.core.packing import PackedBatch, PackingCollator
from omnisat_train.core.sequence import SampleBuilder, SampleConfig
from omnisat_train.core.state import StateJitter
from omnisat_train.core.vision import ImageLayout
from omnisat_train.data.loader import MixtureLoader, Packing
from omnisat_train.data.mixing import SourceIndex
from omnisat_train.training import data as rundata
from omnisat_train.training.checkpoint import TrainingProgress
from omnisat_train.training.checkpointer import Checkpointer
from omnisat_train.training.config import RecipeConfig, config_to_dict, save_config_json
from omnisat_train.training.evaluate import Evaluator
from omnisat_train.training.preemption import PREEMPTED_EXIT_CODE, PreemptionHandler
from omnisat_train.training.run_metrics import TrainingMetrics
from omnisat_train.training.step import StepResult, train_step

log = logging.getLogger("omnisat_train.train")


@dataclass
class TrainResult:
    """How a run ended."""

    status: Literal["completed", "preempted", "nonfinite"]
    step: int
    """Optimizer steps completed."""
    losses: list[float]
    """L of every step attempted by this process's run, in order (NaN/inf where skipped)."""
    run_dir: Path
    checkpoint: Path | None
    """The last checkpoint written (None if none was)."""
    eval: dict[str, float] = field(default_factory=dict)
    """Metrics of the last evaluation."""
    summary: dict[str, float] = field(default_factory=dict)
    """loss_start, loss_end, tokens_per_s, packing_efficiency, wall_s, train_s, ..."""
    message: str = ""
    """Why the run stopped, when it did not complete."""


def train(cfg: RecipeConfig, *, action_tokenizer: Any = None,
          on_step: Callable[[StepResult], None] | None = None,
          on_checkpoint: CheckpointHook | None = None) -> TrainResult:  # fmt: skip
    """Run ``cfg`` end to end on this process (every rank calls it). ``action_tokenizer`` (any
    :class:`~omnisat_train.tokenizer.base.ActionTokenizer`, the one the shards were made with) replaces loading
    ``cfg.action_tokenizer.path``. ``on_step`` is called after every step, ``on_checkpoint`` after every checkpoint
    (see :data:`CheckpointHook`)."""
    with _fresh_accelerate_state():
        trainer = Trainer(cfg, action_tokenizer=action_tokenizer, on_step=on_step, on_checkpoint=on_checkpoint)
        try:
            return trainer.train()
        finally:
            trainer.lock.release()


class _fresh_accelerate_state:
    """accelerate keeps process-wide singletons (and ``Accelerator(deepspeed_plugin=...)`` exports
    ``ACCELERATE_USE_DEEPSPEED=true``); the next run in this process (a benchmark comparing tokenizers, a test)
    must configure its own. The process group itself stays up for reuse."""

    def __enter__(self) -> None:
        self.exported = os.environ.get("ACCELERATE_USE_DEEPSPEED")

    def __exit__(self, *exc: object) -> None:
        from accelerate.state import AcceleratorState, GradientState

        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
        if self.exported is None:
            os.environ.pop("ACCELERATE_USE_DEEPSPEED", None)
        else:
            os.environ["ACCELERATE_USE_DEEPSPEED"] = self.exported


#: ``(checkpoint_dir, step) -> metrics`` called on rank 0 after every checkpoint (e.g. a closed-loop evaluation,
#: :func:`omnisat_train.sim.closed_loop.checkpoint_hook`): numbers are logged as metrics, paths as videos.
CheckpointHook = Callable[[Path, int], Mapping[str, Any] | None]


class Trainer:
    """One run, set up and ready to step (see the module docstring). Tests and benchmarks drive :meth:`step` on
    exactly what a run trains: ``model`` / ``optimizer`` (prepared), ``scheduler``, ``loader``, ``ga``."""

    def __init__(self, cfg: RecipeConfig, *, action_tokenizer: Any = None,
                 on_step: Callable[[StepResult], None] | None = None,
                 on_checkpoint: CheckpointHook | None = None) -> None:  # fmt: skip
        from accelerate.utils import set_seed

        from omnisat_train.training.distributed import build_accelerator, launch_report
        from omnisat_train.training.run_lock import lock_run_directory

        self.cfg, self.on_step, self.on_checkpoint = cfg, on_step, on_checkpoint
        self.t_start = time.perf_counter()
        acc = self.accelerator = build_accelerator(cfg)
        self.main, self.world, self.ga = (
            acc.is_main_process,
            acc.num_processes,
            acc.gradient_accumulation_steps,
        )
        self.launch = launch_report(acc)
        if self.main:
            log.info("launch: %s", json.dumps(self.launch))
        set_seed(cfg.train.seed)
        self.run_dir = cfg.run_dir
        self.lock = lock_run_directory(self.run_dir, acc)
        self.checkpointer = Checkpointer(cfg, acc, self._checkpoint_files)
        self.checkpoint_to_resume = self.checkpointer.to_resume()  # before any data work: a clash fails fast
        self._build_data(action_tokenizer)
        self._build_model()
        self._build_components()

    # ---- setup -------------------------------------------------------------------------------------------------
    def _build_data(self, action_tokenizer: Any) -> None:
        """Shards and tokenizers (read only), the held-back split, samples and packed rows."""
        cfg = self.cfg
        if cfg.data.build_smoke_data:
            raise ValueError(
                "data.build_smoke_data is set: build the smoke shards before training, "
                "cfg = omnisat_train.smoke.prepare.with_smoke_data(cfg) (recipes/emu3_finetune.py does)"
            )
        d = self.data = rundata.prepare_data(
            shard_dir=cfg.data.shard_dir, mixture=cfg.data.mixture, action_tokenizer=action_tokenizer,
            action_tokenizer_path=cfg.action_tokenizer.path, text_tokenizer_path=cfg.model.tokenizer_path or cfg.model.path,
        )  # fmt: skip
        self.action_tokenizer = d.action_tokenizer
        full = [SourceIndex(s, d.data_root) for s in d.mixture.sources]
        self.held = (
            rundata.split_holdout(full, cfg.eval.holdout_episodes) if cfg.eval.holdout_episodes else []
        )
        self.eval_episodes = rundata.load_episodes(full, self.held) if cfg.eval.every_steps else []
        self.image_layout = ImageLayout.from_tokenizer(d.text_tokenizer, d.codebook_size)
        self.sample_config = SampleConfig(max_length=cfg.data.seq_len, bos_id=d.text_tokenizer.bos_token_id,
                                          max_frames=cfg.data.max_frames,
                                          targets=cfg.loss.sample_targets())  # fmt: skip
        self.collate = PackingCollator(
            cfg.data.seq_len, d.text_tokenizer.pad_token_id, attn_implementation=cfg.model.attn_implementation,
            mask_dtype=self._compute_dtype(),
        )  # fmt: skip
        self._sources = full
        # Bins of the state tokens move in training inputs only (a regularizer; evaluation reads the true state).
        self.state_jitter = (StateJitter.for_tokenizer(d.text_tokenizer, cfg.data.state_jitter)
                             if cfg.data.state_jitter else None)  # fmt: skip

    def _build_model(self) -> None:
        """The decoder + the action vocab (before prepare: ZeRO-3 partitions whatever shape prepare sees), the
        sample builder, the loader, optimizer and schedule; then ``accelerator.prepare``."""
        from omnisat_train.core.state import init_state_embeddings
        from omnisat_train.core.vocab import add_action_tokens
        from omnisat_train.training.flops import FlopsModel, current_device_peak_flops
        from omnisat_train.training.model import build_model, build_optimizer, build_scheduler

        cfg, acc, d = self.cfg, self.accelerator, self.data
        model = build_model(cfg.model, d.text_tokenizer)
        if cfg.model.path is None:  # a random decoder: state-token rows start ordered (a loaded one keeps its own)
            init_state_embeddings(model, d.text_tokenizer, seed=cfg.train.seed)
        self.vocab = add_action_tokens(model, d.action_tokenizer, d.text_tokenizer)
        missing = {s.embodiment for s in d.mixture.sources} - set(self.vocab.embodiments)
        if missing:
            raise ValueError(
                f"the mixture has embodiments {sorted(missing)} the action tokenizer does not know"
            )
        self.embodiments = self.vocab.embodiments
        self.flops_model = FlopsModel.from_model(model)
        self.peak_flops = current_device_peak_flops(acc.device)
        self.builder = SampleBuilder(self.vocab, self.image_layout, self.sample_config)
        self.loader = MixtureLoader(
            d.mixture, d.data_root, rank=acc.process_index, world_size=self.world,
            num_workers=cfg.data.num_workers, seed=cfg.train.seed,
            packing=Packing(build=self.builder.build, collate=self.collate, seq_len=cfg.data.seq_len,
                                  rows_per_batch=cfg.train.micro_batch_size),
            expect_content_hash=d.action_tokenizer.content_hash,
            sources=rundata.train_sources(self._sources, self.held),
        )  # fmt: skip
        rows_per_step = cfg.train.micro_batch_size * self.ga * self.world
        self.steps_per_epoch = rundata.estimate_steps_per_epoch(
            self._sources, self.held, rows_per_step=rows_per_step, seq_len=cfg.data.seq_len
        )
        self.warmup_steps, self.total_steps = cfg.train.schedule_steps(self.steps_per_epoch)
        optimizer = build_optimizer(model, cfg.train)
        self.scheduler = build_scheduler(optimizer, cfg.train, self.warmup_steps, self.total_steps)
        self.model, self.optimizer = acc.prepare(model, optimizer)
        self.zero3 = (self.launch.get("zero_stage") or 0) == 3

    def _build_components(self) -> None:
        cfg, d = self.cfg, self.data
        self.metrics = TrainingMetrics(
            every_steps=cfg.logging.every_steps, total_steps=self.total_steps, embodiments=self.embodiments,
            loss_config=cfg.loss, seq_len=cfg.data.seq_len, flops_model=self.flops_model, peak_flops=self.peak_flops,
            accelerator=self.accelerator, loader=self.loader, mixture=d.mixture, steps_per_epoch=self.steps_per_epoch,
        )  # fmt: skip
        self.evaluator = Evaluator(
            cfg.eval, self.eval_episodes, builder=self.builder, collate=self.collate, seq_len=cfg.data.seq_len,
            rows_per_batch=cfg.train.micro_batch_size, loss_config=cfg.loss, action_tokenizer=d.action_tokenizer,
            accelerator=self.accelerator, synced_gpus=self.zero3,
        )  # fmt: skip

    def _checkpoint_files(self) -> dict[str, Any]:
        """What ``pretrained_model/`` holds besides the weights: everything inference needs."""
        d = self.data
        return {
            "action_vocab.json": self.vocab.to_dict(),
            "action_tokenizer": lambda dest: self.action_tokenizer.save_pretrained(str(dest)),
            "text_tokenizer": lambda dest: d.text_tokenizer.save_pretrained(str(dest)),
            **{f"norm_stats/{emb}.json": Path(path) for emb, path in d.norm_stats.items()},
            **{f"state_stats/{emb}.json": Path(path) for emb, path in d.state_stats.items()},
            # The VQ model and the prompt's recipe: what a policy needs to tokenize a camera frame as training did.
            **({rundata.VQVAE_DIR: Path(d.vqvae_path)} if d.vqvae_path is not None else {}),
            "policy_config.json": rundata.policy_config(d, self._sources, self.sample_config),
        }

    def _compute_dtype(self) -> torch.dtype:
        """The dtype of the attention scores: the 4-D packing mask must match it."""
        cfg = self.cfg
        if cfg.train.mixed_precision == "bf16" or cfg.model.dtype == "bfloat16":
            return torch.bfloat16
        if cfg.train.mixed_precision == "fp16":
            return torch.float16
        return torch.float32

    # ---- one step ----------------------------------------------------------------------------------------------
    def step(self, micro_batches: Sequence[PackedBatch]) -> StepResult:
        """One optimizer step on this rank's ``ga`` micro-batches (every rank calls it with as many)."""
        if self.state_jitter is not None:
            micro_batches = [replace(b, input_ids=self.state_jitter(b.input_ids)) for b in micro_batches]
        return train_step(
            self.model, self.optimizer, self.scheduler, self.accelerator, micro_batches, embodiments=self.embodiments,
            loss_config=self.cfg.loss, clip_grad_norm=self.cfg.train.clip_grad_norm, flops_of=self.metrics.flops_of,
        )  # fmt: skip

    # ---- the run -----------------------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        """Resume (or start), step until ``total_steps``, a preemption or a non-finite streak; then finish."""
        self._start()
        p = self.progress
        result = TrainResult("completed", p.step, [], self.run_dir, None)
        batches, bar = iter(self.loader), _progress_bar(self.main, p.step, self.total_steps)
        self.model.train()
        with PreemptionHandler() as preempt:
            while p.step < self.total_steps:
                t0 = time.perf_counter()
                out = self.step([next(batches) for _ in range(self.ga)])
                out.seconds = time.perf_counter() - t0
                result.losses.append(out.loss)
                stop = self._account(out, bar)
                if stop is not None:
                    result.status, result.message = "nonfinite", stop
                    break
                # Asked before the periodic eval and checkpoint: a launcher's grace period (accelerate launch:
                # 5 s before SIGKILL) must go to the final checkpoint, not to an evaluation.
                if preempt.should_stop(self.accelerator):
                    result.status = "preempted"
                    result.message = (f"{preempt.signal_name or 'a signal'} at step {p.step}: checkpoint written, "
                                      f"exit {PREEMPTED_EXIT_CODE} (resume with --resume)")  # fmt: skip
                    break
                if out.applied:
                    self._periodic(p.step)
        bar.close()
        return self._finish(result)

    def _start(self) -> None:
        """Resume or start fresh; open the metrics logger (resuming its wandb run); log the run's start."""
        cfg = self.cfg
        self.progress = TrainingProgress(step=0)
        if self.checkpoint_to_resume is not None:
            self.progress = self.checkpointer.resume(
                self.checkpoint_to_resume, self.vocab.content_hash, model=self.model, optimizer=self.optimizer,
                scheduler=self.scheduler, loader=self.loader,
            )  # fmt: skip
        self.logger = self.metrics.logger = self._open_logger()
        self.progress.wandb_run_id = self.logger.run_id
        if self.main:
            save_config_json(cfg, self.run_dir / "train_config.json")
            self.metrics.log_run_start(self.vocab, {
                "launch": self.launch, "action_tokenizer_hash": self.vocab.content_hash,
                "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
            })  # fmt: skip
            log.info(
                "%s: %d steps (warmup %d, ~%d steps/epoch), %d rows x %d tokens per step (GA %d x micro %d x %d "
                "ranks), model %.2fM parameters, action vocab %d (+%d rows)",
                cfg.name, self.total_steps, self.warmup_steps, self.steps_per_epoch,
                cfg.train.micro_batch_size * self.ga * self.world, cfg.data.seq_len, self.ga,
                cfg.train.micro_batch_size, self.world, self.flops_model.n_params / 1e6, self.vocab.size,
                self.vocab.num_new,
            )  # fmt: skip
        self.t_loop = time.perf_counter()
        self.first_step = self.progress.step + 1

    def _account(self, out: StepResult, bar: Any) -> str | None:
        """Counters, logging and ``on_step`` after a step attempt; a message when a non-finite streak stops it."""
        cfg, p = self.cfg, self.progress
        if not out.applied:
            p.nonfinite_streak += 1
            p.nonfinite_total += 1
            log.warning("step %d: non-finite loss %s (grad norm %s), skipped (%d in a row)",
                        p.step + 1, out.loss, out.grad_norm, p.nonfinite_streak)  # fmt: skip
            self.metrics.log_skipped(p)
            out.step = p.step
            if self.on_step is not None:
                self.on_step(out)
            if p.nonfinite_streak >= cfg.train.nonfinite_patience:
                self._save()
                return (
                    f"stopped after {p.nonfinite_streak} non-finite steps in a row (train.nonfinite_patience="
                    f"{cfg.train.nonfinite_patience}) at step {p.step}; the last good weights are in "
                    f"{self.checkpointer.last}. Lower train.lr, check the data, or enable train.clip_grad_norm."
                )
            return None
        p.step += 1
        p.nonfinite_streak = 0
        p.tokens_seen += out.tokens
        p.samples_seen += out.samples
        p.epoch = (p.step - 1) // self.steps_per_epoch
        out.step = p.step
        self.metrics.lr = self.scheduler.get_last_lr()[0]
        out.logged = self.metrics.after_step(out, p)
        bar.update(1)
        bar.set_postfix(loss=f"{out.loss:.3f}")
        if self.on_step is not None:
            self.on_step(out)
        return None

    def _periodic(self, step: int) -> None:
        if self.evaluator.due(step):
            self.evaluator.run(self.model, step, self.logger)
        if self.checkpointer.due(step):
            self._save()

    def _save(self) -> None:
        self.checkpointer.save(self.progress, self.vocab.content_hash, model=self.model, optimizer=self.optimizer, scheduler=self.scheduler,
                               loader=self.loader)  # fmt: skip
        if self.on_checkpoint is not None and self.main:
            # The checkpoint as saved (what a user would deploy), evaluated by rank 0; the others wait at the next
            # collective. Metrics go to the dashboard at this step, videos as media.
            out = self.on_checkpoint(self.checkpointer.last, self.progress.step) or {}
            for key, value in out.items():
                if isinstance(value, str | Path):
                    self.logger.log_video(key, value, self.progress.step)
            numbers = {k: v for k, v in out.items() if not isinstance(v, str | Path)}
            if numbers:
                self.logger.log(numbers, self.progress.step)

    def _finish(self, result: TrainResult) -> TrainResult:
        """The final evaluation (a completed run that trained), the final checkpoint, the summary."""
        from omnisat_train.training.summary import summary_lines

        step, ev, ck = self.progress.step, self.evaluator, self.checkpointer
        trained = self.metrics.totals["steps"] > 0  # False when resuming a run that had already finished
        if result.status == "completed" and ev.enabled and trained and ev.last.get("step") != step:
            ev.run(self.model, step, self.logger)
        if ck.last is None or int(ck.last.name) != step:
            self._save()
        self.metrics.totals.update(eval_s=ev.seconds, checkpoint_s=ck.seconds)
        result.step, result.checkpoint, result.eval = step, ck.last, ev.last
        result.summary = self.metrics.summary(result.losses, step, self.first_step, self.t_start, self.t_loop,
                                              self.progress.nonfinite_total)  # fmt: skip
        self.logger.finish()
        if self.main:
            for line in summary_lines(self.cfg.name, result, total_steps=self.total_steps, world=self.world,
                                      distributed_type=self.launch["distributed_type"]):  # fmt: skip
                print(line, flush=True)
        return result

    def _open_logger(self) -> Any:
        from omnisat_train.training.metrics import MetricsLogger

        cfg = self.cfg
        return MetricsLogger(
            self.run_dir, project=cfg.logging.project, entity=cfg.logging.entity, run_name=cfg.run_name or cfg.name,
            mode=cfg.logging.wandb_mode, config=config_to_dict(cfg), run_id=self.progress.wandb_run_id,
            enabled=self.main, resume_step=self.progress.step if self.checkpoint_to_resume is not None else None,
        )  # fmt: skip


def _progress_bar(enabled: bool, initial: int, total: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=initial, desc="train", unit="step", disable=not enabled, dynamic_ncols=True
    )
