"""The model card (``README.md``) of a checkpoint's ``pretrained_model/`` directory, in the Hugging Face format.

``pretrained_model/`` is what gets shared (``omnisat-train push``) and served: the card says, without loading
anything, which step it is, how training and held-back evaluation went (the run's own ``metrics.jsonl`` records
up to this step), what data mixture and action tokenizer it was trained with, and how to load it. YAML front matter
(``library_name``, ``tags``, ``base_model``) lets the Hub index it. Written by :func:`save_checkpoint` next to the
manifest; descriptive only, nothing reads it back.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from omnisat_train.atomic import atomic_write_text

CARD_FILE = "README.md"
LIBRARY_NAME = "omnisat-train"


def _last_records(run_dir: Path | None, step: int) -> tuple[dict[str, float], dict[str, float]]:
    """The newest training-loss record and the newest evaluation record at or before ``step``, from
    ``<run>/metrics.jsonl`` (empty when the run logs none)."""
    path = run_dir / "metrics.jsonl" if run_dir is not None else None
    if path is None or not path.is_file():
        return {}, {}
    train: dict[str, float] = {}
    ev: dict[str, float] = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line being written by another process: skip, the card is descriptive
        if not isinstance(rec, dict) or not isinstance(rec.get("step"), int) or rec["step"] > step:
            continue
        if "loss/total" in rec:
            train = rec
        if any(k.startswith("eval/") and isinstance(v, int | float) for k, v in rec.items()):  # not figure paths
            ev = rec
    return train, ev


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else str(v)


def checkpoint_card(
    *,
    step: int,
    run_config: Mapping[str, Any] | None = None,
    action_tokenizer_hash: str | None = None,
    run_dir: str | os.PathLike | None = None,
    files: list[str] | None = None,
) -> str:
    """The card text of the checkpoint of ``step``; metrics come from ``run_dir/metrics.jsonl`` when present."""
    cfg = dict(run_config or {})
    data, model = dict(cfg.get("data") or {}), dict(cfg.get("model") or {})
    train_rec, eval_rec = _last_records(Path(run_dir) if run_dir is not None else None, step)
    front: dict[str, Any] = {
        "library_name": LIBRARY_NAME,
        "tags": ["robotics", "vla", "emu3", "omnisat", LIBRARY_NAME],
        "pipeline_tag": "robotics",
    }
    if model.get("path"):
        front["base_model"] = str(model["path"])
    front["omnisat_train"] = {
        "artifact": "checkpoint",
        "step": step,
        "recipe": cfg.get("name"),
        "action_tokenizer_content_hash": action_tokenizer_hash,
        "data_mixture": data.get("mixture"),
    }
    out = [
        "---", yaml.safe_dump(front, sort_keys=False).rstrip(), "---", "",
        f"# {cfg.get('name') or 'omnisat-train'} policy, step {step}", "",
        "An Emu3 decoder fine-tuned as a vision-language-action policy on action ids of the action tokenizer in "
        "`action_tokenizer/` (camera frames as VQ codes, the instruction as text, then an action packet).", "",
        "```python",
        "from omnisat_train.policy import Policy",
        "",
        'policy = Policy.from_pretrained("path/to/pretrained_model")',
        "```", "",
        "Serve it: `omnisat-train serve path/to/pretrained_model`; evaluate it on held-back episodes: "
        "`omnisat-train eval path/to/pretrained_model --shard-dir SHARDS --mixture MIXTURE.yaml`.", "",
        "## Training data", "",
        f"- mixture: `{data.get('mixture')}`",
        f"- shards: `{data.get('shard_dir')}`",
        f"- sequence length: {data.get('seq_len')}",
        f"- action tokenizer content hash: `{action_tokenizer_hash}`",
        "",
        "## Metrics", "",
    ]  # fmt: skip
    if train_rec or eval_rec:
        out += ["| metric | value | at step |", "|---|---|---|"]
        for rec in (train_rec, eval_rec):
            keys = [k for k, v in rec.items() if k.startswith(("loss/", "acc/", "eval/")) and isinstance(v, int | float)]
            out += [f"| {k} | {_fmt(rec[k])} | {rec['step']} |" for k in sorted(keys)]
    else:
        out.append("No metrics were logged up to this step.")
    train = dict(cfg.get("train") or {})
    out += ["", "## Training", ""]
    out += [f"- {k}: {train[k]}" for k in ("max_steps", "global_batch_size", "micro_batch_size", "lr", "seed")
            if k in train]  # fmt: skip
    out += [f"- model: {model.get('path') or 'random init'} ({model.get('num_hidden_layers')} layers, width "
            f"{model.get('hidden_size')})"]  # fmt: skip
    if files:
        out += ["", "## Files", "", *[f"- `{f}`" for f in sorted(files)]]
    return "\n".join(out) + "\n"


def write_checkpoint_card(directory: str | os.PathLike, **facts: Any) -> Path:
    """Write ``directory/README.md``, listing the directory's top-level entries; ``facts`` as :func:`checkpoint_card`."""
    directory = Path(directory)
    files = [p.name + ("/" if p.is_dir() else "") for p in directory.iterdir() if p.name != CARD_FILE]
    return atomic_write_text(directory / CARD_FILE, checkpoint_card(files=files, **facts))
