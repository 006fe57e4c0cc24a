"""One part of the check in a process of its own (``__main__`` starts it):

    python -m benchmarks.gpu_check.worker PART --work DIR --budget-s SECONDS [--dry-run]

It writes ``DIR/parts/PART.json`` (atomically) whatever happens inside the part; only a crash of the interpreter
itself (or the parent's timeout) leaves no file, and the parent records that instead.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import time
from pathlib import Path
from typing import Any

from benchmarks.gpu_check.outcome import Deadline, error_text
from benchmarks.gpu_check.plan import PARTS, plan_for

MODULES = {
    "environment": "benchmarks.gpu_check.environment",
    "packed_attention": "benchmarks.gpu_check.packed_attention",
    "mfu": "benchmarks.gpu_check.mfu",
    "memory": "benchmarks.gpu_check.memory",
    "zero_resume": "benchmarks.gpu_check.zero_resume",
    "tokenizer": "benchmarks.gpu_check.tokenizer_speed",
}
assert tuple(MODULES) == PARTS


def jsonable(value: Any) -> Any:
    """numpy scalars/arrays, tensors and paths as JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serializable: {type(value).__name__}")


def result_path(work: Path, part: str) -> Path:
    return work / "parts" / f"{part}.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=PARTS)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--budget-s", type=float, required=True)
    parser.add_argument("--dry-run", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    from omnisat_train.atomic import atomic_write_text

    t0 = time.perf_counter()
    plan = plan_for(args.dry_run)
    try:
        module = importlib.import_module(MODULES[args.part])
        result = module.run(plan, Deadline(args.budget_s), args.work)
    except Exception as e:
        result = {"status": "failed", "error": error_text(e)}
    result["seconds"] = round(time.perf_counter() - t0, 2)
    atomic_write_text(
        result_path(args.work, args.part), json.dumps(result, indent=1, default=jsonable) + "\n"
    )


if __name__ == "__main__":
    main()
