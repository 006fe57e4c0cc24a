"""The model card (``README.md``) of a saved action tokenizer directory, in the Hugging Face model-card format.

A tokenizer directory is an artifact people share (``omnisat-train push``): whoever opens it on the Hub or on disk
should see, without loading it, which embodiments and action layouts it covers, the normalization it applies (it
decides the units of every decoded action), what data it was fit on and how well it reconstructs. YAML front matter
(``library_name``, ``tags``) lets the Hub index it. The card is descriptive only: it is not part of the content
hash and loading never reads it.

Works on every kind by duck typing (OmniSAT: ``layouts`` / ``stats`` dicts and a ``fit_report``; a baseline: one
``layout`` / ``stats``; a per-embodiment wrapper: ``members``), so this module imports no tokenizer class.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from omnisat_train.atomic import atomic_write_text

CARD_FILE = "README.md"
LIBRARY_NAME = "omnisat-train"
#: Dims shown per embodiment in the normalization table (all of them are in ``norm_stats.json``).
MAX_TABLE_DIMS = 32


def _kind(tok: Any) -> str:
    return str(getattr(tok, "kind", None) or "omnisat")


def _embodiments(tok: Any) -> dict[str, tuple[Any, Any]]:
    """``{embodiment: (layout, NormStats)}`` for any kind."""
    if hasattr(tok, "members"):
        out: dict[str, tuple[Any, Any]] = {}
        for member in tok.members.values():
            out.update(_embodiments(member))
        return out
    if isinstance(getattr(tok, "layouts", None), Mapping):
        return {n: (tok.layouts[n], tok.stats[n]) for n in tok.embodiments}
    return {str(tok.embodiment): (tok.layout, tok.stats)}


def _layout_rows(layout: Any) -> list[str]:
    d = layout.to_dict()
    groups = {g: d[g] for g in ("position", "rotation", "gripper") if d[g]}
    groups.update({g: list(v) for g, v in d["extra"].items()})
    if d["ignored"]:
        groups["ignored (not coded)"] = d["ignored"]
    return [f"| {g} | {', '.join(map(str, dims))} |" for g, dims in groups.items()]


def _stats_rows(stats: Any) -> list[str]:
    s = stats.to_dict()
    n = len(s["mean"])
    rows = [
        f"| {i} | {s['q01'][i]:.4g} | {s['q99'][i]:.4g} | {s['mean'][i]:.4g} | {s['std'][i]:.4g} |"
        for i in range(min(n, MAX_TABLE_DIMS))
    ]
    if n > MAX_TABLE_DIMS:
        rows.append(f"| ... | {n - MAX_TABLE_DIMS} more dims in `norm_stats` | | | |")
    return rows


def _metrics_lines(report: Mapping[str, Any]) -> list[str]:
    """The fit report's held-out reconstruction numbers, one table row per embodiment and split."""
    if not report.get("embodiments"):
        return ["No fit report was saved with this tokenizer."]
    lines = [
        f"Fit: {report.get('steps', '?')} steps in {report.get('fit_seconds', '?')} s.",
        "",
        "| embodiment | split | episodes | chunks | tokens/chunk (mean, p99) | MAE normalized | MAE original units |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, e in report["embodiments"].items():
        for split in ("train", "val"):
            r = e.get(split)
            if not r:
                continue
            eps = e.get(f"{split}_episodes", "?")
            lines.append(
                f"| {name} | {split} | {eps} | {r['chunks']} | {r['tokens_mean']:.1f}, {r['tokens_p99']:.0f} | "
                f"{r['mae_norm']:.4f} | {r['mae_orig']:.5f} |"
            )
        if "note" in e:
            lines.append(f"| {name} | - | | | {e['note']} | | |")
    return lines


def tokenizer_card(tok: Any, training_data: Mapping[str, Any] | None = None) -> str:
    """The card text for ``tok``; ``training_data`` (path, format, episodes, ...) is listed when given."""
    kind = _kind(tok)
    member = getattr(tok, "member_kind", None)
    embodiments = _embodiments(tok)
    front = {
        "library_name": LIBRARY_NAME,
        "tags": ["robotics", "action-tokenizer", "vla", LIBRARY_NAME, member or kind],
        "omnisat_train": {
            "artifact": "action_tokenizer",
            "kind": kind,
            **({"member_kind": member} if member else {}),
            "content_hash": tok.content_hash,
            "vocab_size": int(tok.vocab_size),
            "embodiments": sorted(embodiments),
        },
    }
    title = f"{member} (one per embodiment)" if member else kind
    out = [
        "---",
        yaml.safe_dump(front, sort_keys=False).rstrip(),
        "---",
        "",
        f"# Action tokenizer: {title}",
        "",
        f"Maps action chunks of {len(embodiments)} embodiment(s) to {int(tok.vocab_size)} discrete ids and back "
        f"(content hash `{tok.content_hash}`; a model trained on its ids checks this hash on load).",
        "",
        "```python",
        "from omnisat_train.tokenizer.registry import load_action_tokenizer",
        "",
        'tok = load_action_tokenizer("path/to/this/folder")  # any kind, read from tokenizer_config.json',
        'ids = tok.encode(chunks, "EMBODIMENT")                 # chunks: [N, T, D] in the units below',
        'actions = tok.decode(ids, T, "EMBODIMENT")',
        "```",
    ]
    for name, (layout, stats) in embodiments.items():
        out += ["", f"## Embodiment `{name}`: {layout.dim}-D actions", "", "Layout:", "",
                "| group | action dims |", "|---|---|", *_layout_rows(layout), "",
                "Normalization (percentiles q01..q99 map to -1..1; decoded actions are in these units):", "",
                "| dim | q01 | q99 | mean | std |", "|---|---|---|---|---|", *_stats_rows(stats)]  # fmt: skip
    out += ["", "## Training data", ""]
    if training_data:
        out += [f"- {k}: {v}" for k, v in training_data.items()]
    else:
        out.append("Not recorded (fit through the Python API; see the fit report).")
    out += ["", "## Metrics", "", *_metrics_lines(getattr(tok, "fit_report", None) or {})]
    config = getattr(tok, "config", None)
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        out += ["", "## Config", "", "```json", json.dumps(dataclasses.asdict(config), indent=1, default=str), "```"]
    return "\n".join(out) + "\n"


def write_tokenizer_card(
    tok: Any, directory: str | os.PathLike, training_data: Mapping[str, Any] | None = None
) -> Path:
    """Write ``directory/README.md`` (atomically: also safe to call again on a finished directory)."""
    return atomic_write_text(Path(directory) / CARD_FILE, tokenizer_card(tok, training_data))
