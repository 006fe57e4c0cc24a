"""The markdown of ``gpu_check.md``: one table per part, the failures' errors, and a line per part for the log."""

from __future__ import annotations

from typing import Any


def _f(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return (
            f"{x:.{digits}g}" if abs(x) < 1e-2 or abs(x) >= 1e5 else f"{x:.{digits}f}".rstrip("0").rstrip(".")
        )
    return str(x)


def _cases(part: dict[str, Any]) -> list[dict[str, Any]]:
    return part.get("cases", []) or []


def one_line(name: str, part: dict[str, Any]) -> str:
    status = part["status"]
    extra = part.get("reason") or (part.get("error") or "").splitlines()[-1:] or ""
    if isinstance(extra, list):
        extra = extra[0] if extra else ""
    cases = ", ".join(f"{c['name']}={c['status']}" for c in _cases(part))
    return f"{name}: {status} ({part.get('wall_s', '?')} s){' ' + cases if cases else ''}{' — ' + extra if extra else ''}"


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(_f(v) for v in row) + " |" for row in rows]
    return lines


def _packed(part: dict[str, Any]) -> list[str]:
    rows = [[c["name"], c["status"], c.get("target_tokens"), c.get("max_abs_diff"), c.get("tolerance"),
             c.get("bf16_vs_fp32_max_abs_diff"), c.get("leak_control_max_abs_diff"),
             c.get("vla_loss_ce_sum_max_rel_diff")] for c in _cases(part)]  # fmt: skip
    return _table(["case", "status", "targets", "max abs Δ CE (packed vs alone)", "tolerance",
                   "bf16 vs fp32 floor", "leaking-mask control", "vla_loss CE-sum rel Δ"], rows)  # fmt: skip


def _mfu(part: dict[str, Any]) -> list[str]:
    lines = [f"Device {_f(part.get('device_name') or part.get('device'))}, peak "
             f"{_f((part.get('peak_flops_per_device') or 0) / 1e12 or None)} TFLOP/s bf16, attention "
             f"`{part.get('attn_implementation')}` ({part.get('attn_why')}), rows of {part.get('seq_len')} tokens.", ""]  # fmt: skip
    rows = []
    for c in _cases(part):
        best = c.get("best") or {}
        mem = best.get("memory_gb") or {}
        rows.append([c["name"], c["status"], _f((c.get("params_decoder") or 0) / 1e9 or None),
                     _f((c.get("params_total") or 0) / 1e9 or None), c.get("largest_fitting_micro_batch"),
                     c.get("smallest_failing_micro_batch"), best.get("tokens_per_s"), best.get("achieved_tflops"),
                     best.get("mfu"), mem.get("max_allocated"), c.get("search_stopped")])  # fmt: skip
    return lines + _table(["config", "status", "N decoder (B)", "params (B)", "largest micro-batch", "first OOM",
                           "tokens/s", "TFLOP/s", "MFU", "peak alloc GB", "search stopped"], rows)  # fmt: skip


def _memory(part: dict[str, Any]) -> list[str]:
    lines = []
    readme = next((c for c in _cases(part) if c["name"] == "readme_arithmetic"), None)
    if readme and readme["status"] == "ok":
        lines += [f"README arithmetic (8.5B): ZeRO-2 8/16 GPUs {readme['zero2_8gpu_model_state_gb']} / "
                  f"{readme['zero2_16gpu_model_state_gb']} GB, ZeRO-3 {readme['zero3_8gpu_model_state_gb']} / "
                  f"{readme['zero3_16gpu_model_state_gb']} GB model state; activations of an 8k row "
                  f"{readme['activations_8k_row_gb']} GB, {readme['checkpointed_8k_row_gb']} GB checkpointed.", ""]  # fmt: skip
    comps = [c for c in _cases(part) if c["name"] != "readme_arithmetic"] + part.get("comparisons", [])
    rows = [[c.get("config", c.get("name")), c.get("status", "ok"), (c.get("predicted_gb") or {}).get("total"),
             c.get("measured_max_allocated_gb"), c.get("ratio"), c.get("within_tolerance"),
             c.get("implied_activation_bytes_per_token_layer"), c.get("reason")] for c in comps]  # fmt: skip
    lines += _table(["config", "status", "predicted GB", "max allocated GB", "ratio", "within 10%",
                     "implied act. bytes/token/layer", "note"], rows)  # fmt: skip
    if part.get("corrections_needed"):
        lines += ["", "**Off by more than 10% (correct launch/README.md):** "
                  + "; ".join(f"{c['config']}: predicted {c['predicted_gb']} GB, measured {c['measured_gb']} GB"
                              for c in part["corrections_needed"])]  # fmt: skip
    return lines


def _zero(part: dict[str, Any]) -> list[str]:
    rows = [[c["name"], c["status"], c.get("steps"), c.get("checkpoint_step"),
             None if "losses_straight" not in c else c["losses_straight"] == c.get("losses_resumed"),
             c.get("max_abs_loss_diff"), len(c.get("deepspeed_state_files", [])) or None, c.get("reason")]
            for c in _cases(part)]  # fmt: skip
    return _table(["case", "status", "steps", "resumed at", "loss trace identical", "max abs Δ",
                   "engine state files", "note"], rows)  # fmt: skip


def _tokenizer(part: dict[str, Any]) -> list[str]:
    lines = [f"Default-size OmniSAT (vocab {part.get('vocab_size')}), fitted in {part.get('fit_s')} s; batch "
             f"{part.get('batch')} chunks.", ""]  # fmt: skip
    rows = []
    for c in _cases(part):
        for dev in ("cpu", "cuda"):
            d = c.get(dev) or {}
            ids = c.get("ids") or {}
            rows.append([c["name"], dev, d.get("status", c["status"]), d.get("encode_codes_per_s"),
                         d.get("encode_chunks_per_s"), d.get("decode_chunks_per_s"), d.get("tokens_per_chunk"),
                         d.get("reconstruction_mae"), ids.get("fraction_equal") if dev == "cuda" else None,
                         d.get("reason") or c.get("reason")])  # fmt: skip
    return lines + _table(["chunks", "device", "status", "codes/s (pre-BPE)", "encode chunks/s", "decode chunks/s",
                           "tokens/chunk", "MAE", "ids equal to CPU", "note"], rows)  # fmt: skip


SECTIONS = {"packed_attention": ("1. Packed attention is exact", _packed), "mfu": ("2. MFU", _mfu),
            "memory": ("3. Memory vs launch/README.md's arithmetic", _memory),
            "zero_resume": ("4. DeepSpeed checkpoint and resume", _zero),
            "tokenizer": ("5. OmniSAT on CUDA", _tokenizer)}  # fmt: skip


def markdown(result: dict[str, Any]) -> str:
    parts = result["parts"]
    env = parts.get("environment", {})
    dev = env.get("device", {}) or {}
    versions = env.get("versions", {}) or {}
    title = "dry run (CPU, tiny sizes)" if result["dry_run"] else dev.get("name", "GPU")
    lines = [f"# GPU check: {title}", "",
             f"{result['timestamp']}, commit `{result['code']['commit'][:12]}`, {result['wall_s']} s of a "
             f"{result['total_budget_s']} s budget. Python {env.get('python')}, "
             + ", ".join(f"{k} {v}" for k, v in versions.items() if v) + ".",
             "", "`python -m benchmarks.gpu_check` (`launch/gpu_check.sh`); the JSON beside this file has every number.", ""]  # fmt: skip
    lines += _table(["part", "status", "seconds", "cases"],
                    [[name, p["status"], p.get("wall_s"), ", ".join(f"{c['name']}: {c['status']}" for c in _cases(p))
                      or p.get("reason")] for name, p in parts.items()])  # fmt: skip
    for name, (heading, render) in SECTIONS.items():
        if name in parts:
            lines += ["", f"## {heading}", ""]
            try:
                lines += render(parts[name])
            except Exception as e:  # a report must never lose the results it renders
                lines.append(f"(could not render: {type(e).__name__}: {e})")
    failures = [(f"{name}/{c['name']}", c.get("error")) for name, p in parts.items() for c in _cases(p)
                if c["status"] == "failed"] + [(name, p.get("error")) for name, p in parts.items()
                                               if p["status"] == "failed" and not _cases(p)]  # fmt: skip
    if failures:
        lines += ["", "## Failures", ""]
        for where, error in failures:
            lines += [f"**{where}**", "", "```", (error or "").strip()[-1500:], "```", ""]
    return "\n".join(lines).rstrip() + "\n"
