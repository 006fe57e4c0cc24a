"""The benchmark's outputs: the markdown tables, the MAE and loss curves, and the files they are written to."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.ar_efficiency.summary import paper_targets
from benchmarks.common import pyplot, save_figure, write_results


def _fmt(x: Any, spec: str = ".3g") -> str:
    if x is None:
        return "–"
    return format(x, spec) if isinstance(x, float) else str(x)


def markdown(result: dict[str, Any]) -> str:
    recs, embs = result["records"], result["embodiments"]
    ref = result["reference"]
    m = result["model"]
    totals = ", ".join(f"{r['tokenizer']} {r['params']['total'] / 1e6:.2f} M" for r in recs)
    lines = [
        f"# AR efficiency ({result['mode']}): the training loop with each action tokenizer",
        "",
        f"`python -m benchmarks.ar_efficiency{'' if result['mode'] == 'full' else ' --mode ' + result['mode']}"
        f"{' --structured' if result['bench'].get('structured') else ''}` "
        f"on {result['machine']['device']} ({result['machine']['cpus']} CPUs, load average "
        f"{result['machine']['load_average_start']} at start); total {result['total_s']:.0f} s.",
        "",
        f"Model: random Emu3 decoder, hidden {m['hidden_size']}, {m['num_hidden_layers']} layers, "
        f"{m['num_attention_heads']} heads ({m['num_key_value_heads']} KV), MLP {m['intermediate_size']}: "
        f"{result['params_non_embedding'] / 1e6:.2f} M parameters without embeddings/head "
        f"({totals} in total). "
        f"Rows of {result['recipe']['data']['seq_len']} tokens, {result['recipe']['train']['global_batch_size']} "
        f"rows per step, {result['recipe']['train']['max_steps']} steps, evaluation every "
        f"{result['recipe']['eval']['every_steps']} steps on {result['recipe']['eval']['holdout_episodes']} "
        "held-back episodes per embodiment. Data: bundled real episodes (data/smoke): robot = Bridge WidowX, 1 s "
        "chunks of 5 steps + one 64x64 camera view (256 VQ tokens); human = MediaPipe hand, 1 s chunks of 30 steps "
        "x 60 values, no frames.",
        "",
        f"Ratios are to {ref} in the same run. `s/chunk` = step time / action chunks trained per step (the paper's "
        "time per batch of samples). `step s` is the median of each tokenizer's own run (the runs are sequential, so "
        "a shared machine's drifting load leaks into it); `interleaved` = medians of "
        f"{result.get('interleaved_timing', {}).get('rounds', 0)} round-robin rounds of one loop step per "
        "tokenizer (same load for all: the like-for-like ratio). MAE in original units (m / rad / gripper for robot, ≈ m for human) on the "
        "held-back episodes via generation + relaxed decode"
        + (
            " (structured: packets generated under each tokenizer's packet grammar, so every packet decodes strictly "
            "and `invalid` is 0 by construction)"
            if result["bench"].get("structured")
            else ""
        )
        + f"; `target` = {result['bench']['mae_target_fraction']} x the constant predictor's MAE.",
        "",
        "## Tokens and time",
        "",
        "| tokenizer | vocab | "
        + " | ".join(f"act tok/chunk {e} | act tok/s {e}" for e in embs)
        + " | sample len | tokens/step | chunks/step | step s | step ×ref | s/chunk ×ref | interleaved step ×ref"
        " | interleaved s/chunk ×ref | tokens/s | eval s | loss start → end |",
        "|---" * (2 + 2 * len(embs) + 11) + "|",
    ]
    for r in recs:
        s, t = r["summary"], r["tokenizer_stats"]
        cells = [r["tokenizer"], str(r["vocab_size"])]
        cells += [x for e in embs for x in (_fmt(t[e]["action_tokens_per_chunk"], ".1f"),
                                             _fmt(t[e]["action_tokens_per_s"], ".1f"))]  # fmt: skip
        cells += [_fmt(s["sample_len_mean"], ".0f"), _fmt(s["tokens_per_step"], ".0f"), _fmt(s["chunks_per_step"], ".1f"),
                  _fmt(s["step_time_median_s"], ".3f"), _fmt(s["step_time_ratio"], ".2f"), _fmt(s["s_per_chunk_ratio"], ".2f"),
                  _fmt(s.get("interleaved_step_ratio"), ".2f"), _fmt(s.get("interleaved_s_per_chunk_ratio"), ".2f"),
                  _fmt(s["tokens_per_s"], ",.0f"), _fmt(s["eval_s_mean"], ".0f"),
                  f"{s['loss_start']:.2f} → {s['loss_end']:.2f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Decoded actions on held-back episodes", ""]
    head = ["tokenizer"]
    for e in embs:
        head += [f"{e} MAE final", f"{e} best", f"{e} floor", f"{e} invalid", f"{e} steps to target"]
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in recs:
        cells = [r["tokenizer"]]
        for e in embs:
            s, t = r["summary"][e], r["tokenizer_stats"][e]
            cells += [_fmt(s["final_mae"], ".4f"), _fmt(s["best_mae"], ".4f"), _fmt(t["roundtrip_mae"], ".4f"),
                      _fmt(s["mean_invalid_frac"], ".2f"),
                      _fmt(s["steps_to_target"]) + ("" if s["steps_to_target"] else f" (> {r['summary_steps']})")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Targets: " + ", ".join(f"{e} {recs[0]['summary'][e]['mae_target']:.4g}" for e in embs)
              + "; constant predictor: "
              + ", ".join(f"{e} {recs[0]['tokenizer_stats'][e]['constant_predictor_mae']:.4g}" for e in embs)
              + ". `floor` = the tokenizer's own encode→decode MAE on the same chunks; `invalid` = mean fraction of "
              "generated packets the relaxed decode had to repair, over all evaluations. `eval s` = seconds per "
              "evaluation (teacher forcing + generating every held-back chunk's packet)."]  # fmt: skip
    if result.get("paper_targets"):
        lines += ["", "## The paper's targets on this run", "", "| target | ours | met |", "|---|---|---|"]
        for t in result["paper_targets"]:
            shown = t.get("all", t["value"])
            if isinstance(shown, dict):
                shown = ", ".join(f"{k} {_fmt(v, '.3g')}" for k, v in shown.items())
            lines.append(
                f"| {t['target']} | {_fmt(shown, '.3f')} | {t['met'] if isinstance(t['met'], str) else 'yes' if t['met'] else 'no'} |"
            )
    if result.get("plots"):
        lines += ["", "Curves: " + ", ".join(f"`{p}`" for p in result["plots"])]
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], out_dir: Path, stem: str) -> list[str]:
    """``<stem>_mae_vs_{step,wall}.png`` (a panel per embodiment, a line per tokenizer) and ``<stem>_loss.png``."""
    plt = pyplot()
    embs = result["embodiments"]
    paths = []

    def save(fig: Any, title: str, name: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        save_figure(fig, out_dir / name, dpi=110)
        paths.append(name)

    for xkey, xlabel, suffix in (
        ("step", "optimizer step", "step"),
        ("train_s", "training wall time (s)", "wall"),
    ):
        fig, axes = plt.subplots(1, len(embs), figsize=(5.2 * len(embs), 4), squeeze=False)
        for ax, e in zip(axes[0], embs):
            for r in result["records"]:
                pts = [(ev[xkey], ev[f"mae/{e}"]) for ev in r["evals"] if f"mae/{e}" in ev]
                if pts:
                    xs, ys = zip(*pts)
                    ax.plot(xs, ys, marker="o", ms=3, label=r["tokenizer"])
            ax.axhline(
                result["records"][0]["summary"][e]["mae_target"], color="gray", ls="--", lw=1, label="target"
            )
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(f"decoded-action MAE ({e}, original units)")
            ax.set_title(f"{e}: held-back episodes")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        save(fig, f"AR efficiency ({result['mode']}): MAE vs {xlabel}", f"{stem}_mae_vs_{suffix}.png")

    # Training loss (the loop's step-global L) against steps and training wall time.
    fig, axes = plt.subplots(1, 2, figsize=(10.4, 4))
    for ax, (xkey, xlabel) in zip(axes, (("step", "optimizer step"), ("train_s", "training wall time (s)"))):
        for r in result["records"]:
            ax.plot(
                [s[xkey] for s in r["steps"]], [s["loss"] for s in r["steps"]], lw=1, label=r["tokenizer"]
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("training loss")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, f"AR efficiency ({result['mode']}): training loss", f"{stem}_loss.png")
    return paths


def write(result: dict[str, Any], out_dir: Path, stem: str) -> dict[str, Any]:
    """Check the paper's targets, draw the plots, and write ``<stem>.json`` and ``<stem>.md`` into ``out_dir``."""
    result["paper_targets"] = paper_targets(result["records"], result["embodiments"])
    result["plots"] = plot(result, out_dir, stem)
    write_results(out_dir, stem, result, markdown(result))
    return result


def render(json_path: Path) -> dict[str, Any]:
    """Rewrite the table, the target checks and the plots of a results JSON (no training)."""
    return write(json.loads(json_path.read_text()), json_path.parent, json_path.stem)
