"""Part 0: what the check runs on -- package versions (and which of the project's dependencies are missing), the
GPU, its peak bf16 FLOP/s as the project's FLOP accounting knows it, the attention path the other parts use, and
that every module the parts import imports."""

from __future__ import annotations

import importlib
import importlib.metadata
import platform
import sys
from pathlib import Path
from typing import Any

from benchmarks.gpu_check.harness import select_attn_implementation
from benchmarks.gpu_check.outcome import Deadline
from benchmarks.gpu_check.plan import Plan

#: Distributions the parts use (the device image has the first five; the rest travel as wheels).
PACKAGES = ("torch", "transformers", "accelerate", "tokenizers", "safetensors", "numpy", "deepspeed",
            "webdataset", "pydantic", "hjson", "flash-attn", "wandb", "datasets", "tyro")  # fmt: skip
#: Modules the parts import: a missing one is this part's failure, found in seconds instead of mid-run.
MODULES = ("omnisat_train.training.trainer", "omnisat_train.training.step", "omnisat_train.training.flops",
           "omnisat_train.core.packing", "omnisat_train.core.loss", "omnisat_train.tokenizer.omnisat",
           "omnisat_train.smoke.prepare", "omnisat_train.data.spec_episodes", "webdataset", "deepspeed")  # fmt: skip


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def device_info() -> dict[str, Any]:
    import torch

    from omnisat_train.training.flops import peak_flops_per_device

    info: dict[str, Any] = {"cuda_available": torch.cuda.is_available(), "torch_cuda": torch.version.cuda}
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        name = torch.cuda.get_device_name(0)
        info.update(
            name=name, capability=list(torch.cuda.get_device_capability(0)),
            memory_gb=round(props.total_memory / 1e9, 2), multiprocessors=props.multi_processor_count,
            peak_bf16_flops=peak_flops_per_device(name), count=torch.cuda.device_count(),
            matmul_tf32=torch.backends.cuda.matmul.allow_tf32, cudnn_tf32=torch.backends.cudnn.allow_tf32,
        )  # fmt: skip
    return info


def run(plan: Plan, deadline: Deadline, work: Path) -> dict[str, Any]:
    import torch

    device = "cuda" if torch.cuda.is_available() else "cpu"
    attn, why = select_attn_implementation(device)
    imports = {}
    for module in MODULES:
        try:
            importlib.import_module(module)
            imports[module] = "ok"
        except Exception as e:  # the report names what is missing; the parts that need it fail on their own
            imports[module] = f"{type(e).__name__}: {e}"
    failed = {m: e for m, e in imports.items() if e != "ok" and m not in ("deepspeed",)}
    return {
        "status": "failed" if failed else "ok",
        **({"error": f"imports failed: {failed}"} if failed else {}),
        "python": sys.version.split()[0], "platform": platform.platform(), "executable": sys.executable,
        "versions": versions(), "device": device_info(), "attn_implementation": attn, "attn_why": why,
        "imports": imports, "dry_run": plan.dry_run,
    }  # fmt: skip
