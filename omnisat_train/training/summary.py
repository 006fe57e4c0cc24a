"""The closing lines a run prints: what it did, how fast, and what its numbers mean."""

from __future__ import annotations

from typing import Any


def summary_lines(
    name: str, result: Any, *, total_steps: int, world: int, distributed_type: str
) -> list[str]:
    """Human-readable lines for a :class:`~omnisat_train.training.trainer.TrainResult`."""
    s, tag = result.summary, f"[{name}]"
    where = (
        "1 process" if world == 1 and distributed_type == "NO" else f"{world} process(es), {distributed_type}"
    )
    lines = [
        f"{tag} {result.status}: step {result.step}/{total_steps} on {where} in {s['wall_s']:.1f} s "
        f"(setup incl. data {s['setup_s']:.1f} s, training {s['train_s']:.1f} s, eval {s['eval_s']:.1f} s, "
        f"checkpoints {s['checkpoint_s']:.1f} s)"
    ]
    if "loss_start" in s:
        lines.append(
            f"{tag} loss: {s['loss_start']:.4f} at step {int(s['first_step'])} -> {s['loss_end']:.4f} "
            f"at step {result.step} (mean of the first / last 5 steps: {s['loss_start_mean5']:.4f} -> "
            f"{s['loss_end_mean5']:.4f})"
        )
    lines.append(
        f"{tag} throughput: {s['tokens_per_s']:,.0f} tokens/s, packing efficiency "
        f"{s['packing_efficiency']:.3f}, non-finite steps skipped: {int(s['nonfinite_steps'])}"
    )
    ev = {k: v for k, v in result.eval.items() if k.startswith(("eval/mae", "eval/acc", "eval/invalid"))}
    if ev:
        lines.append(f"{tag} eval (held-back episodes): {_fmt(ev)}")
        invalid = [v for k, v in ev.items() if k.startswith("eval/invalid_frac")]
        if invalid and max(invalid) > 0.5:
            lines.append(
                f"{tag} reading it: invalid_frac is the share of generated action packets that do not decode "
                "strictly (the model has not learned the packet format yet: expected after a few hundred steps of "
                "a tiny model; --eval.structured constrains generation to well-formed packets). mae is in the "
                "data's units (repaired packets included), acc is teacher-forced next-token accuracy on actions."
            )
    lines.append(f"{tag} checkpoint: {result.checkpoint}")
    if result.message:
        lines.append(f"{tag} {result.message}")
    return lines


def _fmt(metrics: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in sorted(metrics.items()) if isinstance(v, int | float))
