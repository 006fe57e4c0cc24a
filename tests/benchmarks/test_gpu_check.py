"""The GPU check's CPU dry run: the very command the GPU machine runs (``launch/gpu_check.sh OUT``), at tiny sizes,
so the one GPU run cannot fail on an import, a path or a shape. Every part must report ok, every case ok or skipped
for a GPU-only reason, with the numbers the report promises."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PARTS = ["environment", "packed_attention", "mfu", "memory", "zero_resume", "tokenizer"]
GPU_ONLY = ("no CUDA device", "flash-attn not installed")


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check")
    # The smoke build the training tests make, when they ran in this session (built here otherwise).
    smoke = tmp_path_factory.getbasetemp() / "omnisat_smoke"
    env = {**os.environ, "PYTHON": sys.executable}
    cmd = [
        "bash",
        "launch/gpu_check.sh",
        str(out),
        "--dry-run",
        "--work",
        str(out / "work"),
        "--smoke-dir",
        str(smoke),
    ]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, env=env)
    result = json.loads((out / "gpu_check.json").read_text()) if (out / "gpu_check.json").is_file() else None
    return proc, out, result


def cases(result, part):
    return {c["name"]: c for c in result["parts"][part]["cases"]}


@pytest.mark.slow
def test_dry_run_reports_every_part_ok(dry_run):
    proc, out, result = dry_run
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert result["dry_run"] is True and list(result["parts"]) == PARTS
    assert result["statuses"] == dict.fromkeys(PARTS, "ok")
    for name, part in result["parts"].items():
        assert part["wall_s"] <= part["budget_s"] + 20, name
        for case in part.get("cases", []):
            assert case["status"] in ("ok", "skipped"), (name, case)
            if case["status"] == "skipped":
                assert case["reason"].startswith(GPU_ONLY), (name, case)
    # What benchmarks/common.py's writer promises, and the log the shell script tees.
    assert result["code"].keys() == {"commit", "modified"} and result["machine"]["cpus"]
    md = (out / "gpu_check.md").read_text()
    for heading in ("# GPU check: dry run", "## 1. Packed attention", "## 2. MFU", "## 3. Memory", "## 4. DeepSpeed",
                    "## 5. OmniSAT on CUDA"):  # fmt: skip
        assert heading in md
    assert "[gpu_check] environment: ok" in (out / "gpu_check.log").read_text()
    env = result["parts"]["environment"]
    assert set(env["imports"].values()) == {"ok"} and env["attn_implementation"] == "sdpa"


@pytest.mark.slow
def test_packed_rows_give_the_loss_of_each_sample_alone(dry_run):
    _, _, result = dry_run
    got = cases(result, "packed_attention")
    for name in ("cpu-float32-sdpa", "cpu-float32-eager", "cpu-bfloat16-sdpa"):
        c = got[name]
        assert c["status"] == "ok" and c["target_tokens"] > 100
        assert c["max_abs_diff"] <= c["tolerance"] < c["leak_control_max_abs_diff"]
        assert c["vla_loss_packed"] == pytest.approx(c["vla_loss_alone"], rel=1e-3)
    assert got["cpu-float32-sdpa"]["tolerance"] == 1e-4
    # bf16 is held to its own noise floor, measured against the same weights in fp32.
    bf16 = got["cpu-bfloat16-sdpa"]
    assert bf16["tolerance"] == max(bf16["bf16_vs_fp32_max_abs_diff"], 1e-3)
    assert got["cuda-bfloat16-sdpa"]["reason"] == "no CUDA device"


@pytest.mark.slow
def test_mfu_search_and_memory_predictions(dry_run):
    _, _, result = dry_run
    mfu = result["parts"]["mfu"]
    assert mfu["peak_flops_per_device"] is None  # CPU: achieved FLOP/s only
    for c in mfu["cases"]:
        assert c["largest_fitting_micro_batch"] == 2 and c["search_stopped"].startswith(
            "reached the plan's cap"
        )
        best = c["best"]
        assert (
            best["tokens"] > 0 and best["tokens_per_s"] > 0 and best["step_flops"] > 0 and best["mfu"] is None
        )
        assert best["applied"] and 0 < best["loss"] < 20
    memory = result["parts"]["memory"]
    assert memory["measured"] == 0 and memory["note"] == "no GPU measurement: predictions only"
    assert len(memory["comparisons"]) == sum(len(c["probes"]) for c in mfu["cases"])
    assert all(c["predicted_gb"]["total"] > 0 for c in memory["comparisons"])


@pytest.mark.slow
def test_memory_function_reproduces_launch_readme(dry_run):
    """The function the GPU run compares with max_memory_allocated is the README's arithmetic, number for number."""
    _, _, result = dry_run
    r = cases(result, "memory")["readme_arithmetic"]
    readme = (REPO / "launch" / "README.md").read_text()
    assert f"= **{r['zero2_8gpu_model_state_gb']:.1f} GB**" in readme  # 17.0 + 17.0 = **34.0 GB**
    assert f"= **{r['zero2_16gpu_model_state_gb']:.1f} GB**" in readme  # 17.0 + 8.5
    assert f"**{r['zero3_8gpu_model_state_gb']:.1f} GB** (+ ≤ 2 GB" in readme
    assert f"**{r['zero3_16gpu_model_state_gb']:.1f} GB** (+ ≤ 2 GB)" in readme
    assert (
        f"**{r['activations_8k_row_gb']:.1f} GB**" in readme
        and f"**{r['checkpointed_8k_row_gb']:.1f} GB**" in readme
    )
    assert f"{r['recomputed_layer_gb']:.2f} GB: one layer recomputed" in readme
    assert f"{r['logits_chunk_fp32_gb']:.1f} GB of fp32 logits" in readme
    assert r["activation_bytes_per_token_layer"] == 201_352


@pytest.mark.slow
def test_zero_resume_and_tokenizer(dry_run):
    _, _, result = dry_run
    for stage in (2, 3):
        c = cases(result, "zero_resume")[f"zero{stage}"]
        assert c["status"] == "ok" and c["statuses"] == ["completed"] * 3
        assert c["losses_resumed"] == c["losses_straight"] and len(c["losses_straight"]) == c["steps"]
        assert any(name.endswith("optim_states.pt") for name in c["deepspeed_state_files"])
    tok = result["parts"]["tokenizer"]
    assert tok["vocab_size"] > 256 and len(tok["content_hash"]) == 64
    for name in ("robot-T5", "human-T30"):
        c = cases(result, "tokenizer")[name]
        assert c["cpu"]["chunks"] == tok["batch"] and c["cpu"]["encode_chunks_per_s"] > 0
        assert c["cpu"]["decode_chunks_per_s"] > 0 and c["cpu"]["reconstruction_mae"] < 0.5
        assert c["cuda"] == {"status": "skipped", "reason": "no CUDA device"}


def test_the_full_check_refuses_to_run_without_a_gpu(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "benchmarks.gpu_check", "--out", str(tmp_path)], cwd=REPO,
                          capture_output=True, text=True, timeout=120, env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})  # fmt: skip
    assert proc.returncode == 2 and "no CUDA device here" in proc.stderr
    assert not list(tmp_path.iterdir())


def test_carried_wheels_match_the_ci_stack():
    """The wheels prepared for the GPU machine are the versions CI tests (one version of each package)."""
    listed = subprocess.run(["bash", "launch/prepare_gpu_wheels.sh", "--list"], cwd=REPO, capture_output=True,
                            text=True, check=True).stdout.split()  # fmt: skip
    pins = dict(line.split("==") for line in listed)
    assert len(pins) == len(listed) and {"deepspeed", "webdataset", "pydantic", "hjson"} <= pins.keys()
    ci = dict(re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", (REPO / "requirements-ci.txt").read_text(), re.M))
    for name in pins.keys() & ci.keys():
        assert pins[name] == ci[name], name
