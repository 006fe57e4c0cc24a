"""Part 5: OmniSAT encode/decode throughput at batch 65k, CPU vs CUDA, and whether the two give the same ids.

The tokenizer has the default (paper-size) codebooks -- 256 codes per level for arm position/rotation and the
hand's finger group, 64 for the gripper, 8 residual levels, 12 control points, a 2048-symbol BPE -- fitted briefly
on the bundled real episodes (Bridge WidowX, 7 DoF; MediaPipe hand keypoints, 60 DoF): the codebook sizes set the
cost of the nearest-codeword search, the fit's quality does not matter here. Chunks are sliding windows of those
episodes drawn with replacement up to the batch size.

The same tokenizer object runs on both devices (``.to("cuda")``). Its CPU path is numpy (float32 blocked distance
search, spline fits as BLAS calls); on CUDA the nearest codeword is one fused ``addmm`` + ``argmin``. Both compute the
same squared distances in float32 but round differently, so a code whose two nearest codewords are within rounding
of each other can differ: the part counts such chunks and measures what they cost in reconstruction error instead
of demanding equality. BPE runs on the CPU in both cases (``tokenizers``), so CUDA speeds up only the numeric part;
``encode_codes`` (before BPE) is timed separately.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.gpu_check.outcome import CheckFailed, Deadline, Skip, guarded, overall
from benchmarks.gpu_check.plan import Plan

#: (embodiment, chunk length in steps) measured; the robot's bundled episodes are 10 steps long.
CHUNKS = (("robot", 5), ("human", 30))
CODES_TIMING_CHUNKS = 8192


def fit_tokenizer(plan: Plan) -> tuple[Any, dict[str, list[np.ndarray]]]:
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.episodes import Episode
    from omnisat_train.smoke.build import SMOKE_SPECS
    from omnisat_train.tokenizer.config import OmniSATConfig
    from omnisat_train.tokenizer.fit import EmbodimentData
    from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

    specs = load_embodiment_specs(SMOKE_SPECS)
    episodes = {
        n: [e.actions for e in read_spec_episodes(s) if isinstance(e, Episode)] for n, s in specs.items()
    }
    config = OmniSATConfig(
        chunk_len=5, extra_chunk_lens=(30,), steps=plan.tokenizer.fit_steps, batch_size=1024,
        kmeans_init_chunks=4096, kmeans_iters=4, bpe_train_chunks=4000, seed=0,
    )  # fmt: skip
    data = [EmbodimentData(n, episodes[n], specs[n].layout) for n in specs]
    return OmniSATTokenizer.fit(data, config=config, progress=False), episodes


def chunk_batch(episodes: list[np.ndarray], steps: int, batch: int, seed: int = 0) -> np.ndarray:
    from omnisat_train.episodes.episode import chunk_episodes

    windows, _ = chunk_episodes(episodes, steps, 1)
    return windows[np.random.default_rng(seed).integers(0, len(windows), size=batch)]


def speed(tok: Any, chunks: np.ndarray, emb: str, steps: int, device: str) -> dict[str, Any]:
    """Warm up on a small batch, then time encode_codes, encode and decode at the full batch."""
    tok.to(device)
    tok.decode(tok.encode(chunks[:256], emb, clip=True), steps, emb)
    sub = chunks[:CODES_TIMING_CHUNKS]  # the numeric half of encode (no BPE), on part of the batch
    t0 = time.perf_counter()
    tok.encode_codes(sub, emb, clip=True)
    t_codes = time.perf_counter() - t0
    t0 = time.perf_counter()
    ids = tok.encode(chunks, emb, clip=True)
    t_encode = time.perf_counter() - t0
    t0 = time.perf_counter()
    actions = tok.decode(ids, steps, emb)
    t_decode = time.perf_counter() - t0
    n = len(chunks)
    return {
        "device": device, "chunks": n,
        "encode_codes_per_s": round(len(sub) / t_codes), "encode_chunks_per_s": round(n / t_encode),
        "decode_chunks_per_s": round(n / t_decode),
        "encode_s": round(t_encode, 3), "decode_s": round(t_decode, 3),
        "tokens_per_chunk": round(float(np.mean([len(x) for x in ids])), 2),
        "_ids": ids, "_actions": actions,
    }  # fmt: skip


def measure(tok: Any, chunks: np.ndarray, emb: str, steps: int, deadline: Deadline) -> dict[str, Any]:
    import torch

    cpu = speed(tok, chunks, emb, steps, "cpu")
    record: dict[str, Any] = {"embodiment": emb, "steps": steps, "dof": chunks.shape[2],
                              "cpu": {k: v for k, v in cpu.items() if not k.startswith("_")}}  # fmt: skip
    err_cpu = np.abs(cpu["_actions"] - chunks).mean()
    record["cpu"]["reconstruction_mae"] = float(err_cpu)
    if not torch.cuda.is_available():
        record["cuda"] = {"status": "skipped", "reason": "no CUDA device"}
        return record
    deadline.require(2 * (cpu["encode_s"] + cpu["decode_s"]) / 4 + 5, f"{emb} on CUDA")
    try:
        cuda = speed(tok, chunks, emb, steps, "cuda")
        # The same ids decoded on both devices: what differs is float rounding only.
        cross = tok.decode(cpu["_ids"], steps, emb)
    finally:
        tok.to("cpu")
    same = np.array([a == b for a, b in zip(cpu["_ids"], cuda["_ids"])])
    record["cuda"] = {k: v for k, v in cuda.items() if not k.startswith("_")}
    record["cuda"]["reconstruction_mae"] = float(np.abs(cuda["_actions"] - chunks).mean())
    diff_rows = ~same
    record["ids"] = {
        "chunks_equal": int(same.sum()), "chunks_different": int(diff_rows.sum()),
        "fraction_equal": round(float(same.mean()), 6),
        "decode_same_ids_max_abs_diff": float(np.abs(cross - cpu["_actions"]).max()),
        "mae_on_differing_cpu": float(np.abs(cpu["_actions"][diff_rows] - chunks[diff_rows]).mean())
        if diff_rows.any() else None,
        "mae_on_differing_cuda": float(np.abs(cuda["_actions"][diff_rows] - chunks[diff_rows]).mean())
        if diff_rows.any() else None,
    }  # fmt: skip
    record["speedup_encode"] = round(
        record["cuda"]["encode_chunks_per_s"] / record["cpu"]["encode_chunks_per_s"], 2
    )
    record["speedup_decode"] = round(
        record["cuda"]["decode_chunks_per_s"] / record["cpu"]["decode_chunks_per_s"], 2
    )
    # Near-ties are rare: a real disagreement (wrong device math, a dtype slip) shows up in most chunks.
    if same.mean() < 0.99:
        raise CheckFailed(f"only {same.mean():.1%} of chunks get the same ids on CPU and CUDA", **record)
    return record


def run(plan: Plan, deadline: Deadline, work: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    tok, episodes = fit_tokenizer(plan)
    info = {"fit_s": round(time.perf_counter() - t0, 2), "content_hash": tok.content_hash,
            "vocab_size": tok.vocab_size, "batch": plan.tokenizer.batch}  # fmt: skip
    cases = []
    for emb, steps in CHUNKS:

        def one(emb: str = emb, steps: int = steps) -> dict[str, Any]:
            if emb not in tok.embodiments:
                raise Skip(f"the tokenizer has no embodiment {emb!r}")
            deadline.require(5, f"{emb} chunks")
            return measure(tok, chunk_batch(episodes[emb], steps, plan.tokenizer.batch), emb, steps, deadline)

        cases.append(guarded(f"{emb}-T{steps}", one))
    return {"status": overall(cases), **info, "cases": cases}
