"""The logging interface: every logged dict goes to ``<run>/metrics.jsonl`` (tests assert on it) and to wandb.

Metric names are ``<section>/<name>[/<embodiment>]``; wandb's default workspace makes one panel section per
prefix, so each concern gets its own section:

    loss/total  loss/act/<emb>  loss/vis/<emb>          training loss, per type and embodiment
    acc/act/<emb>                                       action-token accuracy (teacher forced)
    eval/mae/<emb>  eval/acc/<emb>  eval/trajectory/<emb>   held-back episodes, original units; plots
    optim/lr  optim/grad_norm                           optimizer
    perf/tokens_per_s  perf/samples_per_s  perf/packing_efficiency  perf/mfu  perf/tflops_per_device
    perf/gpu_mem_gb  perf/step_s                        throughput and memory
    data/ratio/<emb>  data/tokens/<emb>                 realized mixture
    health/nonfinite_steps                              skipped NaN/inf steps
    tokenizer/<stat>  codebook/usage/<group>  codebook/perplexity/<group>   logged once at start

wandb runs offline unless asked otherwise or a key is present (``wandb sync <run>/wandb/offline-run-*`` uploads
later), writes under ``<run>/wandb``, and resumes the same run from the id stored in the checkpoint.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.atomic import atomic_write_text

log = logging.getLogger("omnisat_train.metrics")

#: Allowed first components of a metric name (one wandb panel section each).
METRIC_SECTIONS = ("loss", "acc", "eval", "optim", "perf", "data", "health", "tokenizer", "codebook")

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)+$")


def check_metric_name(name: str) -> str:
    """Return ``name`` if it is ``<section>/<name>...`` with a known section; raise ``ValueError`` otherwise."""
    if not _NAME.match(name) or name.split("/", 1)[0] not in METRIC_SECTIONS:
        raise ValueError(
            f"metric name {name!r} must look like '<section>/<name>[/<embodiment>]' with section in "
            f"{METRIC_SECTIONS} (characters: letters, digits, _ . -)"
        )
    return name


def per_embodiment(prefix: str, values: Mapping[str, float]) -> dict[str, float]:
    """``per_embodiment("loss/act", {"puma": 1.2})`` -> ``{"loss/act/puma": 1.2}`` (names checked)."""
    return {check_metric_name(f"{prefix}/{emb}"): value for emb, value in values.items()}


def resolve_wandb_mode(mode: str, env: Mapping[str, str] | None = None) -> str:
    """``auto`` -> ``WANDB_MODE`` if set, else ``online`` with ``WANDB_API_KEY``, else ``offline``."""
    env = os.environ if env is None else env
    if mode not in ("auto", "online", "offline", "disabled"):
        raise ValueError(f"wandb mode must be auto, online, offline or disabled, got {mode!r}")
    if mode != "auto":
        return mode
    if env.get("WANDB_MODE"):
        # wandb's own spellings: "dryrun" is an old name for offline, "run" for online.
        return {"dryrun": "offline", "run": "online"}.get(env["WANDB_MODE"], env["WANDB_MODE"])
    return "online" if env.get("WANDB_API_KEY") else "offline"


def perf_metrics(
    *,
    step_seconds: float,
    tokens: int,
    samples: int,
    capacity_tokens: int,
    flops: float | None = None,
    n_devices: int = 1,
    peak_flops: float | None = None,
    gpu_mem_bytes: int | None = None,
) -> dict[str, float]:
    """Throughput metrics of one optimizer step, summed over ranks.

    ``tokens``: real (non-padding) tokens trained; ``capacity_tokens``: rows × seq_len, so packing efficiency
    is the share of the row budget holding real tokens. ``flops`` from :meth:`flops.FlopsModel.step_flops`.
    ``perf/mfu`` appears only when the device's peak is known (never on CPU); achieved TFLOP/s always do.
    """
    if step_seconds <= 0:
        raise ValueError(f"step_seconds must be > 0, got {step_seconds}")
    out = {
        "perf/step_s": step_seconds,
        "perf/tokens_per_s": tokens / step_seconds,
        "perf/samples_per_s": samples / step_seconds,
        "perf/packing_efficiency": tokens / capacity_tokens if capacity_tokens else 0.0,
    }
    if flops is not None:
        out["perf/tflops_per_device"] = flops / step_seconds / n_devices / 1e12
        if peak_flops is not None:
            out["perf/mfu"] = flops / (step_seconds * n_devices * peak_flops)
    if gpu_mem_bytes is not None:
        out["perf/gpu_mem_gb"] = gpu_mem_bytes / 1e9  # decimal GB, peak allocated by torch on this rank
    return out


def codebook_usage_metrics(counts: Mapping[str, Any]) -> dict[str, float]:
    """For each codebook (name -> per-code use counts): the fraction of codes used and the perplexity
    ``exp(entropy)`` of the code distribution (= the number of codes if all are used equally)."""
    out = {}
    for name, c in counts.items():
        c = np.asarray(c, dtype=np.float64).reshape(-1)
        if c.size == 0 or (c < 0).any():
            raise ValueError(f"codebook {name!r}: counts must be a non-empty array of non-negative numbers")
        total = c.sum()
        p = c[c > 0] / total if total > 0 else np.zeros(0)
        out[check_metric_name(f"codebook/usage/{name}")] = float((c > 0).mean())
        out[f"codebook/perplexity/{name}"] = float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0
    return out


#: wandb refuses histograms with more bins than this (``wandb.Histogram.MAX_LENGTH``).
WANDB_MAX_BINS = 512


def histogram_bins(counts: Any, max_bins: int = WANDB_MAX_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Per-code use counts as ``(bin_counts, edges)`` with at most ``max_bins`` bins: one bin per code when the
    codebook fits, else consecutive codes summed into equal-width bins (a 2048-id action vocab -> 512 bins of 4
    ids), so the dashboard histogram of any vocabulary size is accepted by wandb and its total is unchanged."""
    c = np.asarray(counts, dtype=np.float64).reshape(-1)
    if c.size == 0:
        raise ValueError("histogram_bins: no counts")
    width = math.ceil(c.size / max_bins)
    n_bins = math.ceil(c.size / width)
    padded = np.zeros(n_bins * width)
    padded[: c.size] = c
    edges = np.minimum(np.arange(n_bins + 1) * width, c.size).astype(np.float64)
    return padded.reshape(n_bins, width).sum(1), edges


def trajectory_figure(
    decoded: Any,
    true: Any,
    *,
    dim_names: list[str] | None = None,
    title: str | None = None,
    fps: float | None = None,
) -> Any:
    """Decoded (dashed) vs true (solid) actions, one small panel per action dimension.

    ``decoded`` and ``true`` are ``[T, D]`` arrays in original units. Uses matplotlib's object-oriented API (an
    Agg canvas, no pyplot), so it never needs a display and never touches global state.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    decoded, true = np.asarray(decoded, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if decoded.ndim != 2 or decoded.shape != true.shape:
        raise ValueError(
            f"trajectory_figure: need two [T, D] arrays of one shape, got {decoded.shape}, {true.shape}"
        )
    steps, dims = true.shape
    if dim_names is not None and len(dim_names) != dims:
        raise ValueError(f"trajectory_figure: {len(dim_names)} dim_names for D={dims}")
    cols = min(dims, 4)
    rows = math.ceil(dims / cols)
    fig = Figure(figsize=(3.2 * cols, 2.2 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    t = np.arange(steps) / fps if fps else np.arange(steps)
    for d in range(dims):
        ax = fig.add_subplot(rows, cols, d + 1)
        ax.plot(t, true[:, d], color="black", lw=1.5, label="true")
        ax.plot(t, decoded[:, d], color="tab:orange", lw=1.5, ls="--", label="decoded")
        ax.set_title(dim_names[d] if dim_names else f"dim {d}", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.axes[0].legend(fontsize=7)
    fig.supxlabel("time (s)" if fps else "step", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def read_metrics_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All records of a metrics file, in order."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class MetricsLogger:
    """Writes each :meth:`log` call as one JSONL line and to wandb; a no-op where ``enabled`` is False
    (every rank but the main one).

    Args:
        run_dir: the run directory; ``metrics.jsonl``, ``media/`` and ``wandb/`` go here.
        project, entity, run_name, tags: wandb identity.
        mode: ``auto`` | ``online`` | ``offline`` | ``disabled`` (:func:`resolve_wandb_mode`).
        config: the resolved run config, stored as the wandb run config.
        run_id: resume this wandb run (the id stored in the checkpoint); None starts a new one.
        resume_step: on resume, the checkpoint's step; JSONL records after it (logged by the interrupted run
            after its last checkpoint) are dropped so the file has one record per step. wandb itself ignores
            (and warns about) re-logged steps at or below what it has already seen.
        enabled: False on non-main ranks.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        project: str = "omnisat-train",
        entity: str | None = None,
        run_name: str | None = None,
        tags: tuple[str, ...] = (),
        mode: str = "auto",
        config: Mapping[str, Any] | None = None,
        run_id: str | None = None,
        resume_step: int | None = None,
        enabled: bool = True,
    ) -> None:
        self.enabled = enabled
        self.run_dir = Path(run_dir)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        self.mode = resolve_wandb_mode(mode)
        self.run_id = run_id
        self._run: Any = None
        self._file: Any = None
        self.wandb_error: str | None = None
        """Why wandb was switched off mid-run (None while it works)."""
        if not enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.jsonl_path.exists():
            self._truncate_after(resume_step)
        # Open for the logger's lifetime (closed in finish); line-buffered, so a crash loses at most one line.
        self._file = open(self.jsonl_path, "a", buffering=1)  # noqa: SIM115
        if self.mode == "disabled":
            # Still a stable id, so a later resume with wandb on can pick the run up.
            self.run_id = run_id or _new_run_id()
            return
        if os.environ.get("WANDB_MODE") == "":
            # Exported but empty (`WANDB_MODE= python ...`): "not set" to resolve_wandb_mode, but wandb's own settings
            # read the variable and reject "" (a pydantic error from inside wandb.init), so it goes.
            del os.environ["WANDB_MODE"]
        import wandb

        self._run = wandb.init(
            project=project,
            entity=entity,
            name=run_name,
            tags=list(tags),
            dir=str(self.run_dir),
            mode=self.mode,
            id=run_id,
            resume="allow" if run_id else None,
            config=dict(config) if config is not None else None,
        )
        self.run_id = self._run.id

    # ---- logging ---------------------------------------------------------------------------------------------

    def log(self, metrics: Mapping[str, Any], step: int) -> None:
        """Log numbers (Python/numpy scalars or one-element tensors) at optimizer step ``step``.
        Non-finite values are written to JSONL as null (strict JSON) and to wandb as they are."""
        if not self.enabled:
            return
        values = {check_metric_name(k): _scalar(k, v) for k, v in metrics.items()}
        self._write(step, {k: (v if math.isfinite(v) else None) for k, v in values.items()})
        if self._run is not None:
            self._guarded(self._run.log, values, step=step)

    def log_video(self, key: str, path: str | Path, step: int) -> None:
        """Log a rollout video (gif / mp4 already on disk) as wandb media; the JSONL record holds its path."""
        if not self.enabled:
            return
        check_metric_name(key)
        self._write(step, {key: str(path)})
        if self._run is not None:
            import wandb

            fmt = Path(path).suffix.lstrip(".") or "gif"
            self._guarded(self._run.log, {key: wandb.Video(str(path), format=fmt)}, step=step)

    def log_figure(self, key: str, figure: Any, step: int) -> Path | None:
        """Save a matplotlib figure as ``media/<key>/<step>.png`` and log it as a wandb image; the JSONL record
        holds the PNG path relative to the run dir."""
        if not self.enabled:
            return None
        check_metric_name(key)
        path = self.run_dir / "media" / key.replace("/", "__") / f"{step:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=100)
        self._write(step, {key: path.relative_to(self.run_dir).as_posix()})
        if self._run is not None:
            import wandb

            self._guarded(self._run.log, {key: wandb.Image(str(path))}, step=step)
        return path

    def log_run_start(
        self,
        *,
        tokenizer_stats: Mapping[str, float] | None = None,
        codebook_counts: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
        step: int = 0,
    ) -> None:
        """Once at start: tokenizer statistics (``tokenizer/<stat>``), codebook usage and perplexity per
        codebook (plus a usage histogram on wandb), and config additions to the wandb run config."""
        if not self.enabled:
            return
        metrics = {f"tokenizer/{k}": v for k, v in (tokenizer_stats or {}).items()}
        metrics.update(codebook_usage_metrics(codebook_counts or {}))
        if metrics:
            self.log(metrics, step=step)
        if self._run is not None:
            import wandb

            if config:
                self._guarded(self._run.config.update, dict(config), allow_val_change=True)
            for name, c in (codebook_counts or {}).items():
                counts, edges = histogram_bins(c)
                hist = wandb.Histogram(np_histogram=(counts, edges))
                if self._run is not None:
                    self._guarded(self._run.log, {f"codebook/counts/{name}": hist}, step=step)

    def finish(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._run is not None:
            self._guarded(self._run.finish)
            self._run = None

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    # ---- internals -------------------------------------------------------------------------------------------

    def _guarded(self, call: Any, *args: Any, **kwargs: Any) -> None:
        """A wandb call that cannot take the run down. wandb talks to a service process; a launcher stopping the
        process tree (``accelerate launch`` on SIGTERM terminates every descendant) kills it first, and the next
        call raises ``ConnectionResetError`` -- which would lose the preemption checkpoint. On such an error wandb
        is switched off for the rest of the run with one warning; ``metrics.jsonl`` keeps every record."""
        import wandb

        try:
            call(*args, **kwargs)
        except (OSError, EOFError, wandb.Error) as e:
            self.wandb_error = f"{type(e).__name__}: {e}"
            self._run = None
            log.warning(
                "wandb stopped working (%s); metrics go on to %s only", self.wandb_error, self.jsonl_path
            )

    def _write(self, step: int, values: Mapping[str, Any]) -> None:
        record = {"step": int(step), "time": round(time.time(), 3), **values}
        self._file.write(json.dumps(record, allow_nan=False) + "\n")

    def _truncate_after(self, step: int) -> None:
        kept = [r for r in read_metrics_jsonl(self.jsonl_path) if r["step"] <= step]
        atomic_write_text(self.jsonl_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in kept))


def _scalar(key: str, value: Any) -> float | int:
    if hasattr(value, "item"):  # torch tensors, numpy scalars and 0-d arrays
        try:
            value = value.item()
        except (ValueError, RuntimeError) as e:
            raise TypeError(f"metric {key!r}: expected one number, got {type(value).__name__}: {e}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"metric {key!r}: expected a number, got {type(value).__name__} ({value!r})")
    return value


def _new_run_id() -> str:
    import secrets
    import string

    alphabet = string.ascii_lowercase + string.digits
    return "".join(secrets.choice(alphabet) for _ in range(8))
