"""Policy server latency and throughput on CPU: the tiny smoke model served over loopback to N clients.

A 2-step cpu_smoke checkpoint (trained here, in a temp dir, unless ``--checkpoint`` names one) is served by a real
``python -m omnisat_train.serving`` process; N = 1, 2, 4 client threads (one connection each) send the robot
embodiment's observation (a real bundled Bridge frame + instruction) back to back. Per request the client measures
the round trip (msgpack encode, loopback, queue, VQ encode, generate with the packet grammar, decode, reply);
the table gives p50 / p99 of it, requests per second over all clients, and the server's mean micro-batch size.
Two servers: ``--max-batch 1`` (requests strictly serial) and the default micro-batching (``--max-batch 8``).

    python -m benchmarks.serving [--requests 30] [--clients 1 2 4] [--checkpoint RUN] [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.serving` from the repository root")

import argparse
import os
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, RunInfo, write_results
from omnisat_train.serving import PolicyClient
from omnisat_train.serving.entry import READY_PREFIX
from omnisat_train.smoke.build import SMOKE_DATA_DIR

ROOT = Path(__file__).resolve().parents[2]
WARMUP = 3


def train_checkpoint(base: Path) -> Path:
    """The 2-step cpu_smoke run the serving tests use (tests/policy/conftest.py), in ``base``."""
    from omnisat_train.smoke.prepare import with_smoke_data
    from omnisat_train.training import trainer
    from omnisat_train.training.registry import parse_cli

    cfg = with_smoke_data(parse_cli([
        "--output_dir", str(base / "runs"), "--run_name", "tiny", "--data.shard_dir", str(base / "smoke"),
        "--train.max_steps", "2", "--train.micro_batch_size", "2", "--train.global_batch_size", "4",
        "--train.warmup_steps", "1", "--eval.every_steps", "0", "--eval.holdout_episodes", "1",
        "--checkpoint.every_steps", "2", "--logging.wandb_mode", "offline", "--data.seq_len", "512",
    ]))  # fmt: skip
    result = trainer.train(cfg)
    if result.status != "completed":
        raise RuntimeError(f"training the benchmark checkpoint failed: {result.status} {result.message}")
    return result.run_dir


def start_server(checkpoint: Path, max_batch: int, threads: int) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "omnisat_train.serving", str(checkpoint), "--port", "0", "--max-batch",
           str(max_batch), "--threads", str(threads), "--log-level", "WARNING"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith(READY_PREFIX):
            return proc, int(line.rsplit(":", 1)[1])
    raise RuntimeError(f"the server exited with {proc.wait()} before listening")


def observation() -> dict[str, Any]:
    with np.load(SMOKE_DATA_DIR / "bridge_widowx_images.npz") as z:
        frame = z["image_0"][0]
    return {"embodiment": "robot", "instruction": "put the spoon in the pot", "images": {"image_0": frame}}


def measure(port: int, clients: int, requests: int) -> dict[str, Any]:
    """``clients`` threads, each ``WARMUP`` + ``requests`` back-to-back requests; latencies of the timed ones."""
    obs = observation()
    latencies: list[float] = []
    batch_sizes: list[int] = []
    invalid: list[int] = []
    errors: list[BaseException] = []
    barrier = threading.Barrier(clients + 1)
    lock = threading.Lock()

    def client() -> None:
        try:
            with PolicyClient("127.0.0.1", port, timeout_s=120) as c:
                for _ in range(WARMUP):
                    c.infer(obs)
                barrier.wait()
                for _ in range(requests):
                    t0 = time.perf_counter()
                    r = c.infer(obs)
                    dt = time.perf_counter() - t0
                    with lock:
                        latencies.append(dt)
                        batch_sizes.append(int(r["server_timing"]["batch_size"]))
                        invalid.append(0 if r["valid"] else 1)
        except BaseException as e:
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"a client failed: {errors[0]!r}")
    ms = np.asarray(latencies) * 1e3
    return {
        "clients": clients, "requests": len(latencies), "wall_s": round(wall, 3),
        "requests_per_s": round(len(latencies) / wall, 2), "latency_ms_p50": round(float(np.percentile(ms, 50)), 1),
        "latency_ms_p99": round(float(np.percentile(ms, 99)), 1), "latency_ms_mean": round(float(ms.mean()), 1),
        "mean_batch_size": round(float(np.mean(batch_sizes)), 2), "invalid": int(sum(invalid)),
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.serving", description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=30, help="timed requests per client")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument(
        "--max-batch", type=int, nargs="+", default=[1, 8], help="server micro-batch limits to compare"
    )
    p.add_argument("--threads", type=int, default=1, help="the server's torch intra-op threads")
    p.add_argument("--checkpoint", type=Path, help="serve this run / checkpoint instead of training one")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args()
    os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    info = RunInfo.start()
    rows = []
    with tempfile.TemporaryDirectory(prefix="serving-bench-") as tmp:
        checkpoint = a.checkpoint or train_checkpoint(Path(tmp))
        for max_batch in a.max_batch:
            proc, port = start_server(checkpoint, max_batch, a.threads)
            try:
                for n in a.clients:
                    row = {"max_batch": max_batch, **measure(port, n, a.requests)}
                    print(row, flush=True)
                    rows.append(row)
            finally:
                proc.terminate()
                proc.wait(timeout=60)
    report = {**info.metadata(), "requests_per_client": a.requests, "warmup_per_client": WARMUP,
              "server_torch_threads": a.threads, "checkpoint": str(a.checkpoint) if a.checkpoint else "trained here",
              "rows": rows,
              "model": "2-step cpu_smoke checkpoint (tiny Emu3 decoder, tiny VQ-VAE, smoke OmniSAT)",
              "request": "robot: one 64x64 Bridge frame + instruction -> [5, 7] chunk, structured decoding"}  # fmt: skip
    lines = [
        "# Policy server on CPU (tiny smoke model, loopback)",
        "",
        f"`python -m benchmarks.serving`, {info.timestamp}, {os.cpu_count()} CPUs, load at start "
        f"{info.load_average_start}. Each client: {WARMUP} warm-up + {a.requests} timed back-to-back requests "
        "(robot: one 64x64 Bridge frame + instruction -> a [5, 7] chunk, packet grammar on). Latency is the "
        f"client's round trip; `batch` is the server's mean micro-batch size. Server: torch threads {a.threads}. "
        "The machine is shared with other work: its load average (start and end in the json) moves every number, "
        "so compare rows of one run; with one client both servers run the same path (batches of 1).",
        "",
        "| server max_batch | clients | p50 ms | p99 ms | requests/s | batch | invalid |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *(f"| {r['max_batch']} | {r['clients']} | {r['latency_ms_p50']} | {r['latency_ms_p99']} | "
          f"{r['requests_per_s']} | {r['mean_batch_size']} | {r['invalid']} |" for r in rows),
    ]  # fmt: skip
    json_path, md_path = write_results(a.out, "serving", report, "\n".join(lines))
    print(f"wrote {json_path} and {md_path}")


if __name__ == "__main__":
    main()
