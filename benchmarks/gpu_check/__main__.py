"""The check's command line: run every part in its own process within its time budget, then write
``OUT/gpu_check.json`` and ``OUT/gpu_check.md``.

    python -m benchmarks.gpu_check --out OUT [--dry-run] [--parts mfu,memory] [--work DIR] [--smoke-dir DIR]

Exit status 0 when no part failed (skipped parts have their reason in the report), 1 otherwise, 2 on bad usage.
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run the check as `python -m benchmarks.gpu_check` from the repository root")

import argparse
import json
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RunInfo, write_results
from benchmarks.gpu_check.plan import PARTS, plan_for
from benchmarks.gpu_check.report import markdown, one_line
from benchmarks.gpu_check.worker import result_path

ROOT = Path(__file__).resolve().parents[2]
#: Seconds a part's process gets beyond its budget (interpreter start, imports, teardown) before it is killed.
GRACE_S = 20


def child_env(dry_run: bool, part: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("ACCELERATE_USE_CPU", None)  # it turns DeepSpeed into DDP without a word
    env.update(PYTHONUNBUFFERED="1", TOKENIZERS_PARALLELISM="false", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               WANDB_MODE="disabled", DS_BUILD_OPS="0")  # fmt: skip
    if dry_run:
        env.update(CUDA_VISIBLE_DEVICES="", DS_ACCELERATOR="cpu")
    else:
        env.pop("DS_ACCELERATOR", None)  # let DeepSpeed find the GPU
        if part == "zero_resume":
            env["CUBLAS_WORKSPACE_CONFIG"] = ":4096:8"  # deterministic cuBLAS for an exact loss comparison
    return env


def tail(path: Path, chars: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def run_part(part: str, budget: float, work: Path, dry_run: bool) -> dict[str, Any]:
    """The part's result (its JSON), or a failure saying why there is none (timeout, crash)."""
    log = work / "logs" / f"{part}.log"
    out = result_path(work, part)
    out.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "benchmarks.gpu_check.worker", part, "--work", str(work), "--budget-s",
           f"{budget:.0f}", *(["--dry-run"] if dry_run else [])]  # fmt: skip
    t0 = time.monotonic()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(dry_run, part), stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip
        try:
            code = proc.wait(timeout=budget + GRACE_S)
            why = None if code == 0 else f"the part's process exited with status {code}"
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            why = f"timed out: killed after {budget + GRACE_S:.0f} s"
    seconds = round(time.monotonic() - t0, 2)
    if out.is_file() and why is None:
        result = json.loads(out.read_text())
    else:
        result = {"status": "failed", "error": why or "no result written", "log_tail": tail(log)}
    result["wall_s"] = seconds
    result["budget_s"] = round(budget)
    result["log"] = str(log)
    if result["status"] == "failed" and "log_tail" not in result:
        result["log_tail"] = tail(log, 2000)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="GPU validation in one command (benchmarks/gpu_check).")
    parser.add_argument("--out", type=Path, required=True, help="folder for gpu_check.json and gpu_check.md")
    parser.add_argument("--dry-run", action="store_true", help="tiny sizes on CPU (CI)")
    parser.add_argument(
        "--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}"
    )
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a new temp dir)")
    parser.add_argument(
        "--smoke-dir",
        type=Path,
        default=None,
        help="an existing (or shared) smoke build to reuse instead of building one in the work dir",
    )
    args = parser.parse_args(argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {unknown}; known: {', '.join(PARTS)}")

    import torch

    if not args.dry_run and not torch.cuda.is_available():
        parser.error("no CUDA device here: the full check needs a GPU (use --dry-run for the CPU dry run)")
    plan = plan_for(args.dry_run)
    info = RunInfo.start()
    work = (args.work or Path(tempfile.mkdtemp(prefix="gpu_check_"))).resolve()
    (work / "parts").mkdir(parents=True, exist_ok=True)
    (work / "logs").mkdir(parents=True, exist_ok=True)
    if args.smoke_dir is not None and not (work / "smoke").exists():
        args.smoke_dir.mkdir(parents=True, exist_ok=True)
        (work / "smoke").symlink_to(args.smoke_dir.resolve(), target_is_directory=True)
    print(f"[gpu_check] {'dry run' if args.dry_run else 'GPU run'}: parts {','.join(parts)}, "
          f"budget {plan.total_budget:.0f} s, work dir {work}", flush=True)  # fmt: skip

    t_start = time.monotonic()
    end = t_start + plan.total_budget
    results: dict[str, Any] = {}
    banked = 0.0  # time earlier parts did not use
    for part in parts:
        left = end - time.monotonic() - GRACE_S
        if left < 5:
            results[part] = {"status": "skipped", "reason": "the check's total time budget is spent"}
        else:
            budget = min(plan.budgets[part] + banked, left)
            results[part] = run_part(part, budget, work, args.dry_run)
            banked = max(0.0, budget - results[part]["wall_s"])
        print(f"[gpu_check] {one_line(part, results[part])}", flush=True)
        if results[part]["status"] == "failed":
            print(results[part].get("log_tail", results[part].get("error", ""))[-1500:], flush=True)

    statuses = {p: r["status"] for p, r in results.items()}
    result = {
        "name": "gpu_check", "dry_run": args.dry_run, "wall_s": round(time.monotonic() - t_start, 1),
        "total_budget_s": plan.total_budget, "work_dir": str(work), "statuses": statuses,
        "parts": results, "plan_notes": plan.notes, **info.metadata(),
    }  # fmt: skip
    json_path, md_path = write_results(args.out, "gpu_check", result, markdown(result))
    print(f"[gpu_check] {result['wall_s']} s; wrote {json_path} and {md_path}", flush=True)
    return 1 if "failed" in statuses.values() else 0


if __name__ == "__main__":
    sys.exit(main())
