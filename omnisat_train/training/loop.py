"""The training loop: :func:`train` runs one recipe end to end, :func:`train_step` is one optimizer step.

    train(cfg, action_tokenizer=None)
        accelerator (precision, GA, gloo on CPU, DeepSpeed plugin)          .distributed.build_accelerator
        data: shards (the smoke data built per action tokenizer), held-back episodes, tokenizers     .data
        model: a local HF Emu3 checkpoint or a random one + the action vocab (add_action_tokens, before prepare)
        AdamW + warmup/cosine (LambdaLR, stepped once per applied step), accelerator.prepare
        resume: weights, optimizer, scheduler, RNG, loader position, wandb run              .checkpoint
        loop:  GA micro-batches -> train_step -> log -> eval every k -> checkpoint every k -> SIGTERM?
        end:   eval, checkpoint, summary lines

The loss is the plugin core's (:mod:`omnisat_train.loss`): per (type, embodiment) sums divided by the target
counts of the *whole* optimizer step, all micro-batches and all ranks (counted before the first forward), so
gradient accumulation and data parallelism give exactly the gradient of one big batch. ``vla_loss`` multiplies
each micro-batch loss by ``grad_divisor(GA, world)`` once, undoing the ``1/GA`` of ``accelerator.backward`` /
DeepSpeed's ``engine.backward`` and the ``1/world`` of DDP/ZeRO gradient averaging.

A step whose loss (or gradient norm) is NaN/inf on any rank is skipped: no parameter, optimizer-state or
learning-rate update, the data moves on, the step is counted (``health/nonfinite_steps``), and after
``train.nonfinite_patience`` skipped steps in a row the run stops with a checkpoint of the last good weights and
a message. Under DeepSpeed the engine steps inside ``backward`` and already refuses non-finite gradients (its
overflow check); the loop reads ``engine.was_step_applied()``.

The action tokenizer is a parameter, not a hard-wired OmniSAT: ``train(cfg, action_tokenizer=FASTTokenizer...)``
trains the same loop on the same episodes with another tokenizer's ids (issue 7's benchmark).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from omnisat_train.loss import KINDS, LossMetrics, TargetCounts, grad_divisor, vla_loss
from omnisat_train.loss import LossConfig as CoreLossConfig
from omnisat_train.packing import PackedBatch, PackingCollator
from omnisat_train.training.config import ModelConfig, RecipeConfig, config_to_dict, save_config_json
from omnisat_train.training.resume_check import apply_optimizer_settings

log = logging.getLogger("omnisat_train.train")


# --------------------------------------------------------------------------------------------------------------
# The model


def build_model(cfg: ModelConfig, text_tokenizer: Any) -> torch.nn.Module:
    """The decoder before the action vocab: ``cfg.path`` (a local HF checkpoint) or a random Emu3 of the sizes
    in ``cfg``, seeded by the caller. Both paths end in the same ``Emu3ForCausalLM``."""
    from transformers import Emu3ForCausalLM, Emu3TextConfig

    dtype = getattr(torch, cfg.dtype)
    if cfg.path is not None:
        model = load_decoder(cfg.path, dtype=dtype, attn_implementation=cfg.attn_implementation)
        model.config.attention_dropout = (
            cfg.dropout
        )  # a config choice, never inherited (Emu3's default is 0.1)
    else:
        if cfg.vocab_size < len(text_tokenizer):
            raise ValueError(
                f"model.vocab_size={cfg.vocab_size} is smaller than the text tokenizer "
                f"({len(text_tokenizer)} tokens)"
            )
        config = Emu3TextConfig(
            **cfg.text_config_kwargs(), pad_token_id=text_tokenizer.pad_token_id,
            bos_token_id=text_tokenizer.bos_token_id, eos_token_id=text_tokenizer.eos_token_id,
            tie_word_embeddings=False,
        )  # fmt: skip
        # _from_config, not the constructor: it builds under DeepSpeed's zero.Init when ZeRO-3 is configured.
        model = Emu3ForCausalLM._from_config(config, dtype=dtype, attn_implementation=cfg.attn_implementation)
    if cfg.gradient_checkpointing:
        # Non-reentrant: works with DDP/ZeRO hooks and inputs that need no grad (transformers' own default now).
        enable = getattr(model, "activation_checkpointing_enable", None)  # the name since transformers 5.2x
        if enable is not None:
            enable(activation_checkpointing_kwargs={"use_reentrant": False})
        else:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    # With a cache, packed samples in one row would attend to each other; training never wants one.
    model.config.use_cache = False
    return model


def load_decoder(path: str | Path, *, dtype: torch.dtype, attn_implementation: str) -> torch.nn.Module:
    """``Emu3ForCausalLM`` from a local directory: a saved ``Emu3ForCausalLM`` (``emu3_text_model``), or a full
    ``Emu3ForConditionalGeneration`` checkpoint (``emu3``), whose text decoder is taken and VQ model left out."""
    from transformers import Emu3Config, Emu3ForCausalLM

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"model.path={path}: no config.json (an HF save_pretrained directory is needed)"
        )
    model_type = json.loads((path / "config.json").read_text()).get("model_type")
    kwargs = {"dtype": dtype, "attn_implementation": attn_implementation}
    if model_type == "emu3_text_model":
        return Emu3ForCausalLM.from_pretrained(path, **kwargs)
    if model_type == "emu3":
        text = Emu3Config.from_pretrained(path).text_config
        # transformers 5 saves the decoder as text_model.{model,lm_head}.*; 4.x conversions as model.text_model.*
        mapping = {r"^text_model\.": "", r"^model\.text_model\.": "model."}
        return Emu3ForCausalLM.from_pretrained(path, config=text, key_mapping=mapping, **kwargs)
    raise ValueError(
        f"model.path={path}: model_type {model_type!r} is not an Emu3 checkpoint (emu3, emu3_text_model)"
    )


def build_optimizer(model: torch.nn.Module, cfg: RecipeConfig) -> torch.optim.Optimizer:
    """AdamW; weight decay on matrices only (norm gains and biases keep theirs)."""
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    t = cfg.train
    groups = [{"params": decay, "weight_decay": t.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=t.lr, betas=t.betas, eps=t.eps)


# --------------------------------------------------------------------------------------------------------------
# One optimizer step


@dataclass
class StepOutput:
    """What one optimizer step did, summed over its micro-batches and all ranks."""

    loss: float
    """L of the step (NaN/inf when non-finite)."""
    applied: bool
    """The parameters were updated (False: a skipped non-finite step)."""
    grad_norm: float | None
    """Global gradient norm before clipping."""
    metrics: LossMetrics
    """Per-type, per-embodiment CE sums, target counts and action accuracy (all ranks)."""
    tokens: int
    """Real (non-padding) tokens."""
    samples: int
    rows: int
    flops: float
    """Model FLOPs (fwd + bwd, :mod:`.flops`)."""


def train_step(
    model: torch.nn.Module,
    optimizer: Any,
    scheduler: Any,
    accelerator: Any,
    micro_batches: Sequence[PackedBatch],
    *,
    embodiments: Sequence[str],
    loss_config: CoreLossConfig,
    clip_grad_norm: float | None,
    flops_of: Callable[[PackedBatch], float] | None = None,
) -> StepOutput:
    """Accumulate over ``micro_batches`` (this rank's GA micro-batches of one step) -> autocast -> backward ->
    clip on sync -> step -> schedule. Every rank calls it with the same number of micro-batches."""
    ga = len(micro_batches)
    if ga != accelerator.gradient_accumulation_steps:
        raise ValueError(
            f"{ga} micro-batches for gradient_accumulation_steps={accelerator.gradient_accumulation_steps}"
        )
    # Pass 1: the step's target counts N_k^e over every micro-batch of every rank (one small all-reduce).
    counts = TargetCounts.from_batches(micro_batches, len(embodiments)).all_reduce()
    divisor = grad_divisor(ga, accelerator.num_processes)

    # Pass 2: forward/backward; each micro-batch contributes its exact share of L.
    stats = LossMetrics(embodiments, loss_config)
    share = torch.zeros((), dtype=torch.float64)
    flops = 0.0
    grad_norm = None
    for i, batch in enumerate(micro_batches):
        with accelerator.accumulate(model):
            if accelerator.sync_gradients != (i == ga - 1):
                raise RuntimeError(
                    "accelerate's accumulation counter is out of step with the loop's micro-batches"
                )
            with accelerator.autocast():
                out = vla_loss(model, batch.to(accelerator.device), counts, loss_config, grad_divisor=divisor)
            # Under DeepSpeed this also runs engine.step() on the last micro-batch (clipping inside the engine).
            accelerator.backward(out.loss)
            stats.update(out)
            share += out.share.double().cpu()
            flops += flops_of(batch) if flops_of is not None else 0.0
            if accelerator.sync_gradients:
                # Without DeepSpeed: clip now (inf = measure only). With it: the norm the engine just computed.
                norm = accelerator.clip_grad_norm_(model.parameters(), clip_grad_norm or math.inf)
                grad_norm = None if norm is None else float(norm)

    # One all-reduce for everything the step reports (and for the skip decision, so all ranks agree).
    e = len(embodiments)
    sizes = [
        sum(b.num_tokens for b in micro_batches),  # tokens
        sum(len(row) for b in micro_batches for row in b.seq_lens),  # samples
        sum(len(b.seq_lens) for b in micro_batches),  # rows
        flops,
    ]
    local = torch.cat([
        share.view(1), stats.ce_sum.flatten(), stats.count.flatten().double(), stats.act_correct.double(),
        torch.tensor(sizes, dtype=torch.float64),
    ])  # fmt: skip
    total = (
        accelerator.reduce(local.to(accelerator.device), reduction="sum").cpu()
        if accelerator.num_processes > 1
        else local
    )
    loss = float(total[0])
    stats.ce_sum = total[1 : 1 + 2 * e].view(2, e).clone()
    stats.count = total[1 + 2 * e : 1 + 4 * e].view(2, e).round().long()
    stats.act_correct = total[1 + 4 * e : 1 + 5 * e].round().long()
    tokens, samples, rows, flops = total[1 + 5 * e :].tolist()

    finite = math.isfinite(loss) and (grad_norm is None or math.isfinite(grad_norm))
    if _is_deepspeed(accelerator):
        # The engine has already stepped, or refused to (non-finite gradients): ask it which.
        applied = bool(model.was_step_applied())  # prepare() returned the DeepSpeedEngine itself
        if applied and not finite:
            log.warning("DeepSpeed applied a step whose loss was %s", loss)
    else:
        applied = finite
        if applied:
            optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    if applied:
        scheduler.step()
    return StepOutput(loss, applied, grad_norm, stats, int(tokens), int(samples), int(rows), flops)


def _is_deepspeed(accelerator: Any) -> bool:
    return str(accelerator.distributed_type).split(".")[-1] == "DEEPSPEED"


# --------------------------------------------------------------------------------------------------------------
# The run


@dataclass
class StepReport:
    """Handed to ``on_step`` after every optimizer step attempt (for benchmarks and tests)."""

    step: int
    """Optimizer steps completed (not counting skipped ones)."""
    loss: float
    applied: bool
    seconds: float
    """Wall time of the step, data loading included."""
    tokens: int
    metrics: dict[str, float] = field(default_factory=dict)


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


def train(
    cfg: RecipeConfig,
    *,
    action_tokenizer: Any = None,
    on_step: Callable[[StepReport], None] | None = None,
) -> TrainResult:
    """Run ``cfg`` end to end on this process (every rank calls it). ``action_tokenizer`` (any
    :class:`~omnisat_train.tokenizer.base.ActionTokenizer`) replaces the one of ``cfg.action_tokenizer``; with the
    smoke data, its own shards are built from the same episodes. ``on_step`` is called after every step."""
    from accelerate.state import AcceleratorState, GradientState

    # Accelerator(deepspeed_plugin=...) exports ACCELERATE_USE_DEEPSPEED=true for the whole process, which the
    # next run would read as "launched with DeepSpeed".
    exported = os.environ.get("ACCELERATE_USE_DEEPSPEED")
    run = None
    try:
        run = TrainingRun(cfg, action_tokenizer=action_tokenizer, on_step=on_step)
        return run.run()
    finally:
        if run is not None:
            run.lock.release()
        # accelerate keeps process-wide singletons; the next train() in this process (a benchmark comparing
        # tokenizers, a test) must configure its own. The process group itself stays up for reuse.
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
        if exported is None:
            os.environ.pop("ACCELERATE_USE_DEEPSPEED", None)
        else:
            os.environ["ACCELERATE_USE_DEEPSPEED"] = exported


class TrainingRun:
    """One run, set up and ready: ``TrainingRun(cfg).run()`` is :func:`train` without the accelerate reset.

    Constructing it does everything up to the first step (accelerator, data, model with the action vocab,
    optimizer, schedule, prepare, the resume target), so tests and benchmarks can drive :func:`train_step` on
    exactly what a run trains. Attributes: ``accelerator``, ``model`` / ``optimizer`` (prepared), ``scheduler``,
    ``vocab``, ``embodiments``, ``builder`` (samples), ``collate`` (packed rows), ``loss_config``, ``loader``,
    ``data`` (:class:`~.data.RunData`), ``held`` / ``eval_episodes`` (the held-back split), ``total_steps``.
    Methods run in the order they are defined.
    """

    def __init__(
        self,
        cfg: RecipeConfig,
        *,
        action_tokenizer: Any = None,
        on_step: Callable[[StepReport], None] | None = None,
    ) -> None:
        self.cfg, self.on_step = cfg, on_step
        self.t_start = time.perf_counter()
        self._setup(action_tokenizer)

    # ---- setup -----------------------------------------------------------------------------------------------
    def _setup(self, action_tokenizer: Any) -> None:
        from accelerate.utils import set_seed

        from omnisat_train.mixing import MixtureLoader, Packing, SourceIndex
        from omnisat_train.sequence import SampleBuilder, SampleConfig
        from omnisat_train.training import data as rundata
        from omnisat_train.training.distributed import build_accelerator, launch_report
        from omnisat_train.training.flops import FlopsModel, current_device_peak_flops
        from omnisat_train.vision import ImageLayout
        from omnisat_train.vocab import add_action_tokens

        cfg = self.cfg
        acc = self.accelerator = build_accelerator(cfg)
        self.main = acc.is_main_process
        self.world = acc.num_processes
        self.launch = launch_report(acc)
        if self.main:
            log.info("launch: %s", json.dumps(self.launch))
        set_seed(cfg.train.seed)
        self.run_dir = cfg.run_dir
        self.lock = self._lock_run_dir()
        self.checkpoint_to_resume = self._checkpoint_to_resume()

        # -- data: shards (built on the main process first, reused by the others), tokenizers, held-back split --
        with acc.main_process_first():
            d = self.data = rundata.prepare_data(
                shard_dir=cfg.data.shard_dir, mixture=cfg.data.mixture,
                build_smoke_data=cfg.data.build_smoke_data, action_tokenizer=action_tokenizer,
                action_tokenizer_path=cfg.action_tokenizer.path, text_tokenizer_path=cfg.model.path,
            )  # fmt: skip
        self.action_tokenizer = d.action_tokenizer
        full = [SourceIndex(s, d.data_root) for s in d.mixture.sources]
        self.held = (
            rundata.split_holdout(full, cfg.eval.holdout_episodes) if cfg.eval.holdout_episodes else []
        )
        self.eval_episodes = rundata.load_episodes(full, self.held) if cfg.eval.every_steps else []

        # -- model + action vocab, before prepare (ZeRO-3 partitions whatever shape prepare sees) --------------
        self.model = build_model(cfg.model, d.text_tokenizer)
        self.vocab = add_action_tokens(self.model, d.action_tokenizer, d.text_tokenizer)
        missing = {s.embodiment for s in d.mixture.sources} - set(self.vocab.embodiments)
        if missing:
            raise ValueError(
                f"the mixture has embodiments {sorted(missing)} the action tokenizer does not know"
            )
        self.embodiments = self.vocab.embodiments
        self.flops_model = FlopsModel.from_model(self.model)
        self.peak_flops = current_device_peak_flops(acc.device)

        # -- samples and packed rows ----------------------------------------------------------------------------
        self.builder = SampleBuilder(
            self.vocab, ImageLayout.from_tokenizer(d.text_tokenizer, d.codebook_size),
            SampleConfig(max_length=cfg.data.seq_len, bos_id=d.text_tokenizer.bos_token_id,
                         targets=cfg.loss.sample_targets()),
        )  # fmt: skip
        mask_dtype = self._compute_dtype()
        self.collate = PackingCollator(
            cfg.data.seq_len, d.text_tokenizer.pad_token_id, attn_implementation=cfg.model.attn_implementation,
            mask_dtype=mask_dtype,
        )  # fmt: skip
        self.loss_config = cfg.loss.core()
        self.ga = acc.gradient_accumulation_steps
        self.loader = MixtureLoader(
            d.mixture, d.data_root, rank=acc.process_index, world_size=self.world,
            num_workers=cfg.data.num_workers, seed=cfg.train.seed,
            packing=Packing(build=self.builder.build, collate=self.collate, seq_len=cfg.data.seq_len,
                            rows_per_batch=cfg.train.micro_batch_size),
            expect_content_hash=d.action_tokenizer.content_hash, sources=rundata.train_sources(full, self.held),
        )  # fmt: skip

        # -- optimizer and schedule ------------------------------------------------------------------------------
        rows_per_step = cfg.train.micro_batch_size * self.ga * self.world
        self.steps_per_epoch = rundata.estimate_steps_per_epoch(
            full, self.held, rows_per_step=rows_per_step, seq_len=cfg.data.seq_len
        )
        self.warmup_steps, self.total_steps = cfg.train.schedule_steps(self.steps_per_epoch)
        optimizer = build_optimizer(self.model, cfg)
        # Not handed to prepare(): accelerate would step it once per process per step. Stepped once per applied
        # step by train_step; under DeepSpeed the engine's optimizer shares these param groups.
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer,
            functools.partial(
                cfg.train.lr_multiplier, warmup_steps=self.warmup_steps, total_steps=self.total_steps
            ),
        )
        self.model, self.optimizer = acc.prepare(self.model, optimizer)
        self.zero3 = (self.launch.get("zero_stage") or 0) == 3

    def _compute_dtype(self) -> torch.dtype:
        """The dtype of the attention scores: the 4-D packing mask must match it."""
        cfg = self.cfg
        if cfg.train.mixed_precision == "bf16" or cfg.model.dtype == "bfloat16":
            return torch.bfloat16
        if cfg.train.mixed_precision == "fp16":
            return torch.float16
        return torch.float32

    def _lock_run_dir(self) -> Any:
        """The main process locks the run directory; every rank fails together if another run holds it."""
        from omnisat_train.training.run_lock import RunDirectoryInUse, RunLock

        lock, error = RunLock(self.run_dir), None
        if self.main:
            try:
                lock.acquire()
            except RunDirectoryInUse as e:
                error = e
        failed = error is not None
        if self.world > 1:  # the other ranks must not go on into a barrier rank 0 never reaches
            flag = torch.tensor(float(failed), device=self.accelerator.device)
            failed = self.accelerator.reduce(flag, reduction="sum").item() > 0
        if failed:
            raise error or RunDirectoryInUse(f"{self.run_dir} is in use by another run (see rank 0's error)")
        return lock

    def _checkpoint_to_resume(self) -> Path | None:
        from omnisat_train.training.checkpoint import find_latest_checkpoint, list_checkpoints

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

    # ---- the loop --------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        from omnisat_train.training.checkpoint import PREEMPTED_EXIT_CODE, PreemptionHandler, TrainingProgress

        cfg, acc = self.cfg, self.accelerator
        self.progress = TrainingProgress(step=0)
        if self.checkpoint_to_resume is not None:
            self._resume(self.checkpoint_to_resume)
        self.logger = self._open_logger()
        self.progress.wandb_run_id = self.logger.run_id
        if self.main:
            save_config_json(cfg, self.run_dir / "train_config.json")
            self._log_run_start()
            log.info(
                "%s: %d steps (warmup %d, ~%d steps/epoch), %d rows x %d tokens per step (GA %d x micro %d x %d "
                "ranks), model %.2fM parameters, action vocab %d (+%d rows)",
                cfg.name, self.total_steps, self.warmup_steps, self.steps_per_epoch,
                cfg.train.micro_batch_size * self.ga * self.world, cfg.data.seq_len, self.ga,
                cfg.train.micro_batch_size, self.world, self.flops_model.n_params / 1e6, self.vocab.size,
                self.vocab.num_new,
            )  # fmt: skip

        result = TrainResult("completed", self.progress.step, [], self.run_dir, None)
        self.last_checkpoint: Path | None = self.checkpoint_to_resume
        self.last_eval: dict[str, float] = {}
        self.window = _Window(self.embodiments, self.loss_config)
        self.totals = {
            "tokens": 0,
            "capacity": 0,
            "seconds": 0.0,
            "steps": 0,
            "eval_s": 0.0,
            "checkpoint_s": 0.0,
        }
        self.t_loop = time.perf_counter()
        self.first_step = self.progress.step + 1
        bar = _progress_bar(self.main, self.progress.step, self.total_steps)
        batches = iter(self.loader)
        self.model.train()
        with PreemptionHandler() as preempt:
            while self.progress.step < self.total_steps:
                t0 = time.perf_counter()
                micro = [next(batches) for _ in range(self.ga)]
                out = train_step(
                    self.model, self.optimizer, self.scheduler, acc, micro, embodiments=self.embodiments,
                    loss_config=self.loss_config, clip_grad_norm=cfg.train.clip_grad_norm, flops_of=self._flops,
                )  # fmt: skip
                seconds = time.perf_counter() - t0
                result.losses.append(out.loss)
                stop = self._after_step(out, seconds, bar)
                if stop is not None:
                    result.status, result.message = "nonfinite", stop
                    break
                # Asked before the scheduled eval and checkpoint: a launcher's grace period (accelerate launch:
                # 5 s before SIGKILL) must go to the final checkpoint, not to an evaluation.
                preempted = preempt.should_stop(acc)
                if not preempted and out.applied:
                    self._scheduled_eval_and_checkpoint()
                if preempted:
                    result.status = "preempted"
                    result.message = (
                        f"{preempt.signal_name or 'a signal'} at step {self.progress.step}: checkpoint written, "
                        f"exit {PREEMPTED_EXIT_CODE} (resume with --resume)"
                    )
                    break
        bar.close()

        step = self.progress.step
        trained = self.totals["steps"] > 0  # False when resuming a run that had already finished
        if (
            result.status == "completed"
            and cfg.eval.every_steps
            and trained
            and self.last_eval.get("step") != step
        ):
            self._evaluate()
        if self.last_checkpoint is None or int(self.last_checkpoint.name) != step:
            self._save()
        result.step, result.checkpoint, result.eval = step, self.last_checkpoint, self.last_eval
        result.summary = self._summary(result)
        self.logger.finish()
        if self.main:
            for line in self._summary_lines(result):
                print(line, flush=True)
        return result

    def _after_step(self, out: StepOutput, seconds: float, bar: Any) -> str | None:
        """Counters and logging after one step attempt; a message when the run must stop."""
        cfg, p = self.cfg, self.progress
        if not out.applied:
            p.nonfinite_streak += 1
            p.nonfinite_total += 1
            log.warning("step %d: non-finite loss %s (grad norm %s), skipped (%d in a row)",
                        p.step + 1, out.loss, out.grad_norm, p.nonfinite_streak)  # fmt: skip
            self.logger.log({"health/nonfinite_steps": p.nonfinite_total}, step=p.step + 1)
            if self.on_step is not None:
                self.on_step(StepReport(p.step, out.loss, False, seconds, out.tokens))
            if p.nonfinite_streak >= cfg.train.nonfinite_patience:
                self._save()
                return (
                    f"stopped after {p.nonfinite_streak} non-finite steps in a row (train.nonfinite_patience="
                    f"{cfg.train.nonfinite_patience}) at step {p.step}; the last good weights are in "
                    f"{self.last_checkpoint}. Lower train.lr, check the data, or enable train.clip_grad_norm."
                )
            return None
        p.step += 1
        p.nonfinite_streak = 0
        p.tokens_seen += out.tokens
        p.samples_seen += out.samples
        p.epoch = (p.step - 1) // self.steps_per_epoch
        capacity = out.rows * cfg.data.seq_len
        self.window.add(out, seconds, capacity)
        for k, v in (("tokens", out.tokens), ("capacity", capacity), ("seconds", seconds), ("steps", 1)):
            self.totals[k] += v
        bar.update(1)
        bar.set_postfix(loss=f"{out.loss:.3f}")

        metrics: dict[str, float] = {}
        if p.step % cfg.logging.every_steps == 0 or p.step == 1 or p.step == self.total_steps:
            metrics = self._step_metrics()
            self.logger.log(metrics, step=p.step)
        if self.on_step is not None:
            self.on_step(StepReport(p.step, out.loss, True, seconds, out.tokens, metrics))
        return None

    def _scheduled_eval_and_checkpoint(self) -> None:
        cfg, step = self.cfg, self.progress.step
        if cfg.eval.every_steps and step % cfg.eval.every_steps == 0:
            self._evaluate()
        if step % cfg.checkpoint.every_steps == 0:
            self._save()

    # ---- metrics -------------------------------------------------------------------------------------------
    def _flops(self, batch: PackedBatch) -> float:
        from omnisat_train.training.flops import packed_attention_context

        lens = [n for row in batch.seq_lens for n in row]
        targets = int((batch.vis_mask[:, 1:] | batch.act_mask[:, 1:]).sum()) + len(batch.seq_lens)
        return self.flops_model.step_flops(sum(lens), packed_attention_context(lens), head_tokens=targets)

    def _step_metrics(self) -> dict[str, float]:
        from omnisat_train.training.metrics import perf_metrics

        w, p = self.window, self.progress
        metrics = w.loss_metrics()
        metrics.update(
            perf_metrics(
                step_seconds=w.seconds, tokens=w.tokens, samples=w.samples, capacity_tokens=w.capacity,
                flops=w.flops, n_devices=self.world, peak_flops=self.peak_flops,
                gpu_mem_bytes=torch.cuda.max_memory_allocated() if torch.cuda.is_available() else None,
            )
        )  # fmt: skip
        metrics["perf/step_s"] = w.seconds / w.steps
        metrics["optim/lr"] = self.scheduler.get_last_lr()[0]
        if w.grad_norm is not None:
            metrics["optim/grad_norm"] = w.grad_norm
        metrics["health/nonfinite_steps"] = p.nonfinite_total
        metrics.update(self._data_metrics())
        metrics["data/epoch"] = p.step / self.steps_per_epoch
        self.window = _Window(self.embodiments, self.loss_config)
        return metrics

    def _data_metrics(self) -> dict[str, float]:
        """Realized mixture over all ranks so far: ``data/ratio/<emb>`` (share of samples) and
        ``data/tokens/<emb>``."""
        loader = self.loader
        local = torch.tensor(
            [loader.samples.get(e, 0) for e in self.embodiments]
            + [loader.tokens.get(e, 0) for e in self.embodiments],
            dtype=torch.float64,
        )
        if self.world > 1:
            local = self.accelerator.reduce(local.to(self.accelerator.device), reduction="sum").cpu()
        e = len(self.embodiments)
        samples, tokens = local[:e].tolist(), local[e:].tolist()
        out = {}
        total = sum(samples) or 1.0
        targets = self.data.mixture.target_ratios()
        for name, s, t in zip(self.embodiments, samples, tokens):
            if name in targets:
                out[f"data/ratio/{name}"] = s / total
                out[f"data/target/{name}"] = targets[name]
                out[f"data/tokens/{name}"] = t
        return out

    def _log_run_start(self) -> None:
        """Tokenizer statistics and action-token usage, measured on (up to 256 of) each source's training
        episodes: tokenizer-agnostic, so FAST/BEAST/binning runs report the same numbers."""
        stats: dict[str, float] = {"vocab_size": float(self.vocab.size)}
        counts: dict[str, np.ndarray] = {}
        for src in self.loader.sources:
            emb = src.source.embodiment
            eps = [src[i] for i in range(min(256, len(src)))]
            packets = [np.asarray(f.action_ids) for ep in eps for f in ep.frames]
            if not packets:
                continue
            lengths = np.array([len(p) for p in packets], dtype=np.float64)
            stats[f"act_tokens_per_chunk/{emb}"] = float(lengths.mean())
            fps, steps = eps[0].meta.get("fps"), eps[0].meta.get("chunk_steps")
            if fps and steps:
                stats[f"act_tokens_per_s/{emb}"] = float(lengths.mean() / (steps / fps))
            ids = np.concatenate(packets).astype(np.int64)
            counts[f"action/{emb}"] = counts.get(f"action/{emb}", 0) + np.bincount(
                ids, minlength=self.vocab.size
            )
        self.logger.log_run_start(
            tokenizer_stats=stats, codebook_counts=counts,
            config={"launch": self.launch, "action_tokenizer_hash": self.vocab.content_hash,
                    "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps},
        )  # fmt: skip

    def _open_logger(self) -> Any:
        from omnisat_train.training.metrics import MetricsLogger

        cfg = self.cfg
        return MetricsLogger(
            self.run_dir, project=cfg.logging.project, entity=cfg.logging.entity,
            run_name=cfg.run_name or cfg.name, mode=cfg.logging.wandb_mode, config=config_to_dict(cfg),
            run_id=self.progress.wandb_run_id, enabled=self.main,
            resume_step=self.progress.step if self.checkpoint_to_resume is not None else None,
        )  # fmt: skip

    # ---- eval ----------------------------------------------------------------------------------------------
    def _evaluate(self) -> None:
        from omnisat_train.training.evaluate import evaluate
        from omnisat_train.training.metrics import trajectory_figure

        if not self.eval_episodes:
            return
        acc, step = self.accelerator, self.progress.step
        t0 = time.perf_counter()
        module = acc.unwrap_model(self.model)
        self.model.eval()
        report = evaluate(
            module, self.eval_episodes, builder=self.builder, collate=self.collate, seq_len=self.cfg.data.seq_len,
            rows_per_batch=self.cfg.train.micro_batch_size, loss_config=self.loss_config,
            action_tokenizer=self.action_tokenizer, device=acc.device, horizon=self.cfg.eval.horizon,
            plot_episodes=self.cfg.eval.plot_episodes, rank=acc.process_index, world=self.world,
            synced_gpus=self.zero3, autocast=acc.autocast, structured=self.cfg.eval.structured,
        )  # fmt: skip
        self.model.train()
        report.metrics["perf/eval_s"] = time.perf_counter() - t0
        self.totals["eval_s"] += report.metrics["perf/eval_s"]
        self.logger.log(report.metrics, step=step)
        if self.main:
            for traj in report.trajectories:
                dims = min(traj.true.shape[1], 8)  # a 60-D hand pose would need 60 panels: show the first 8
                fig = trajectory_figure(
                    traj.decoded[:, :dims], traj.true[:, :dims], fps=traj.fps,
                    title=f"{traj.embodiment} {traj.episode_id}: decoded (dashed) vs true, step {step}",
                )  # fmt: skip
                self.logger.log_figure(f"eval/trajectory/{traj.embodiment}", fig, step=step)
            log.info("eval at step %d: %s", step, _fmt(report.metrics))
        self.last_eval = {**report.metrics, "step": step}

    # ---- checkpoints ---------------------------------------------------------------------------------------
    def _save(self) -> None:
        from omnisat_train.training.checkpoint import save_checkpoint

        t0 = time.perf_counter()
        d, p = self.data, self.progress
        p.data_state = {"loader": self.loader.state_dict()}
        extra: dict[str, Any] = {
            "action_vocab.json": self.vocab.to_dict(),
            "action_tokenizer": lambda dest: self.action_tokenizer.save_pretrained(str(dest)),
            "text_tokenizer": lambda dest: d.text_tokenizer.save_pretrained(str(dest)),
            **{f"norm_stats/{emb}.json": Path(path) for emb, path in d.norm_stats.items()},
        }
        self.last_checkpoint = save_checkpoint(
            self.run_dir, accelerator=self.accelerator, model=self.model, progress=p, optimizer=self.optimizer,
            scheduler=self.scheduler, extra_files=extra, run_config=config_to_dict(self.cfg),
            action_tokenizer_hash=self.vocab.content_hash, keep_last=self.cfg.checkpoint.keep_last,
        )  # fmt: skip
        self.totals["checkpoint_s"] += time.perf_counter() - t0
        if self.main:
            log.info("checkpoint %s", self.last_checkpoint)

    def _resume(self, checkpoint: Path) -> None:
        from omnisat_train.training.checkpoint import load_training_state, read_manifest

        stored = read_manifest(checkpoint).get("action_tokenizer_content_hash")
        if stored != self.vocab.content_hash:
            raise ValueError(
                f"{checkpoint} was trained with action tokenizer {stored}, this run uses "
                f"{self.vocab.content_hash}"
            )
        changes = self._check_resume_config(checkpoint)
        self.progress = load_training_state(
            checkpoint, accelerator=self.accelerator, model=self.model, optimizer=self.optimizer,
            scheduler=self.scheduler, trust_deepspeed_state=self._trusts(checkpoint),
        )  # fmt: skip
        if changes:
            apply_optimizer_settings(self.optimizer, self.scheduler, self.cfg.train)
        self.loader.load_state_dict(self.progress.data_state["loader"])
        if self.main:
            log.info("resumed from %s at step %d", checkpoint, self.progress.step)

    def _check_resume_config(self, checkpoint: Path) -> list[Any]:
        """Refuse setting changes that break an exact resume; log the ones that are applied."""
        from omnisat_train.training.checkpoint import PRETRAINED_MODEL, RUN_CONFIG, read_json
        from omnisat_train.training.resume_check import check_resume_config

        saved_path = checkpoint / PRETRAINED_MODEL / RUN_CONFIG
        if not saved_path.is_file():
            log.warning(
                "%s has no %s: resuming without checking for changed settings", checkpoint, RUN_CONFIG
            )
            return []
        changes = check_resume_config(
            read_json(saved_path), config_to_dict(self.cfg), checkpoint=str(checkpoint)
        )
        changes = [c for c in changes if c.key not in ("resume", "resume_from")]
        if changes and self.main:
            log.warning(
                "resuming %s with changed settings (applied): %s", checkpoint, "; ".join(map(str, changes))
            )
        self.resume_changes = [str(c) for c in changes]
        return changes

    def _trusts(self, checkpoint: Path) -> bool:
        """DeepSpeed engine states load with pickle: trusted when this run directory wrote them (``--resume``),
        otherwise only with ``checkpoint.trust_foreign_deepspeed_state``."""
        own = checkpoint.resolve().parent.parent == self.run_dir.resolve()
        return own or self.cfg.checkpoint.trust_foreign_deepspeed_state

    # ---- the end -------------------------------------------------------------------------------------------
    def _summary(self, result: TrainResult) -> dict[str, float]:
        """Totals of this process's run (a resumed run counts from where it resumed)."""
        t = self.totals
        out = {
            "steps": float(result.step),
            "first_step": float(self.first_step),
            "wall_s": time.perf_counter() - self.t_start,
            "setup_s": self.t_loop - self.t_start,
            "train_s": t["seconds"],
            "eval_s": t["eval_s"],
            "checkpoint_s": t["checkpoint_s"],
            "tokens_per_s": t["tokens"] / t["seconds"] if t["seconds"] else 0.0,
            "packing_efficiency": t["tokens"] / t["capacity"] if t["capacity"] else 0.0,
            "nonfinite_steps": float(self.progress.nonfinite_total),
        }
        finite = [x for x in result.losses if math.isfinite(x)]
        if finite:
            k = min(5, len(finite))
            out.update(loss_start=finite[0], loss_end=finite[-1], loss_start_mean5=float(np.mean(finite[:k])),
                       loss_end_mean5=float(np.mean(finite[-k:])))  # fmt: skip
        return out

    def _summary_lines(self, result: TrainResult) -> list[str]:
        s, name = result.summary, f"[{self.cfg.name}]"
        kind = self.launch["distributed_type"]
        where = "1 process" if self.world == 1 and kind == "NO" else f"{self.world} process(es), {kind}"
        lines = [
            f"{name} {result.status}: step {result.step}/{self.total_steps} on {where} in {s['wall_s']:.1f} s "
            f"(setup incl. data {s['setup_s']:.1f} s, training {s['train_s']:.1f} s, eval {s['eval_s']:.1f} s, "
            f"checkpoints {s['checkpoint_s']:.1f} s)"
        ]
        if "loss_start" in s:
            lines.append(
                f"{name} loss: {s['loss_start']:.4f} at step {int(s['first_step'])} -> {s['loss_end']:.4f} "
                f"at step {result.step} (mean of the first / last 5 steps: {s['loss_start_mean5']:.4f} -> "
                f"{s['loss_end_mean5']:.4f})"
            )
        lines.append(
            f"{name} throughput: {s['tokens_per_s']:,.0f} tokens/s, packing efficiency "
            f"{s['packing_efficiency']:.3f}, non-finite steps skipped: {int(s['nonfinite_steps'])}"
        )
        ev = {k: v for k, v in result.eval.items() if k.startswith(("eval/mae", "eval/acc", "eval/invalid"))}
        if ev:
            lines.append(f"{name} eval (held-back episodes): {_fmt(ev)}")
        lines.append(f"{name} checkpoint: {result.checkpoint}")
        if result.message:
            lines.append(f"{name} {result.message}")
        return lines


class _Window:
    """Statistics of the steps since the last log line."""

    def __init__(self, embodiments: Sequence[str], loss_config: CoreLossConfig) -> None:
        self.loss = LossMetrics(embodiments, loss_config)
        self.losses: list[float] = []
        self.steps = 0
        self.tokens = self.samples = self.capacity = 0
        self.seconds = self.flops = 0.0
        self.grad_norm: float | None = None

    def add(self, out: StepOutput, seconds: float, capacity: int) -> None:
        self.loss.ce_sum += out.metrics.ce_sum
        self.loss.count += out.metrics.count
        self.loss.act_correct += out.metrics.act_correct
        self.losses.append(out.loss)
        self.steps += 1
        self.tokens += out.tokens
        self.samples += out.samples
        self.capacity += capacity
        self.seconds += seconds
        self.flops += out.flops
        self.grad_norm = out.grad_norm

    def loss_metrics(self) -> dict[str, float]:
        """``loss/total`` (mean of the steps' L), ``loss/{act,vis}/<emb>``, ``acc/act/<emb>``, target counts."""
        m = self.loss.compute()
        out = {"loss/total": float(np.mean(self.losses))}
        for k, v in m.items():
            if k.startswith(tuple(f"loss/{kind}/" for kind in KINDS)) or k.startswith("acc/act/"):
                out[k] = v
            elif k.startswith("tokens/"):
                out["data/targets/" + k.split("/", 1)[1]] = v
        return out


def _progress_bar(enabled: bool, initial: int, total: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=initial, desc="train", unit="step", disable=not enabled, dynamic_ncols=True
    )


def _fmt(metrics: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in sorted(metrics.items()) if isinstance(v, int | float))
