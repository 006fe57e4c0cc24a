"""Round 9 of issue 14: the place coder (``OmniSATConfig.coder = "place"``) against the BPE, over the same symbols.

Round 8 measured that BPE spends 1.10-1.41x the tokens of an ideal memoryless coder that knows each symbol's stream
position. The place coder (:mod:`omnisat_train.tokenizer.place_coder`) is such a coder: per stream place a
dictionary of words (every valid symbol, then the most probable strings under one categorical per place: Tunstall's
rule), ids ranked per place, the longest word taken. This study fits the default family (the shipped configuration at
steps 0.02-0.17) twice, with ``coder="bpe"`` (shipped) and ``coder="place"``: the same seed, so the same codes and the
same error, and the tokens differ by the coder only. Beside them, the ideal tokens (entropy / 11 bits) of a
memoryless per-place model and of one that also knows whether the previous code was its position's most common.
At the default step it also times both coders' encode and decode (best of 3, the throughput batch).

    python -m benchmarks.tokenizers.positional           # robosuite, PUMA (choose), Adroit, MyoDM hand (report)
    python -m benchmarks.tokenizers.positional --quick   # robosuite, two steps

Writes ``tokenizer_positional.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from benchmarks.common import RunInfo
from benchmarks.tokenizers.entropy_bound import BITS_PER_TOKEN, MATCHED_MAE, cross_entropy_bits
from benchmarks.tokenizers.levers import (
    DEFAULT_STEP,
    QUICK_STEPS,
    STEPS,
    _fit,
    coder_windows,
    family_config,
    finish_study,
    sweep,
)

PLACE = "place coder"


def _ids_point(data: dict, tok: Any) -> dict[str, float]:
    from benchmarks.tokenizers.measure import _errors

    ids = tok.encode(data["test_chunks"], data["name"], clip=True)
    decoded = tok.decode(ids, data["T"], data["name"])
    return {"tokens": float(np.mean([len(i) for i in ids])),
            "mae_norm": _errors(data, data["test_chunks"], decoded)["mae_norm"]}  # fmt: skip


def coder_points(data: dict, step: float, timing: bool = False) -> dict[str, dict[str, float]]:
    """At ``step``: the default family (its BPE), the same fit with the place coder, and the ideal coders."""
    from benchmarks.tokenizers.measure import rates

    emb = data["name"]
    cfg = family_config(step)
    bpe_tok = _fit(data, cfg)
    out = {"default family": _ids_point(data, bpe_tok)}
    place_tok = _fit(data, dataclasses.replace(cfg, coder="place"))
    out[PLACE] = {**_ids_point(data, place_tok), "words": sum(d.words for d in place_tok.place.values())}
    # What a coder that knows the place could reach: the entropy of the test codes under one categorical per stream
    # position (memoryless), and split by whether the previous code was its position's most common one (round 3's
    # context), in 11-bit tokens; fitted on the same stride-1 windows as round 8's coders.
    train = bpe_tok.encode_codes(coder_windows(data), emb, clip=True)
    test = bpe_tok.encode_codes(data["test_chunks"], emb, clip=True)
    same_error = {"mae_norm": out["default family"]["mae_norm"]}
    for label, context in (("ideal: memoryless per place", False), ("ideal: per place, previous code", True)):
        out[label] = {"tokens": cross_entropy_bits(train, test, context=context) / BITS_PER_TOKEN, **same_error}
    if timing:  # the benchmark's own throughput measurement (best of 3, the throughput batch)
        for label, tok in (("default family", bpe_tok), (PLACE, place_tok)):
            out[label].update(rates(data, tok, omnisat=True, clip=True))
    return out


def _table(result: dict[str, Any]) -> str:
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    out = ["Default family's tokens (its own BPE) over the coder's at matched test MAE (above 1: the coder wins):",
           "", "| dataset | coder | steps | " + " | ".join(f"{m:g}" for m in MATCHED_MAE) + " |",
           "|---|---|---|" + "---|" * len(MATCHED_MAE)]  # fmt: skip
    for r in result["matched"]:
        out.append(f"| {r['dataset']} | {r['lever']} | {r['steps']} | "
                   + " | ".join(f(r["ratio"][f"{m:g}"]) for m in MATCHED_MAE) + " |")  # fmt: skip
    out += ["", "Every point (tokens per test chunk; words: the place dictionaries' entries; chunks/s: best of 3, "
            "the throughput batch, default step only):", "",
            "| dataset | step | coder | tokens | default / coder | words | encode chunks/s | decode chunks/s | MAE |",
            "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    g = lambda v: "-" if v is None else f"{v / 1e3:.1f}k"  # noqa: E731
    for ds, per_step in result["points"].items():
        for step, coders in per_step.items():
            ref = coders["default family"]["tokens"]
            for k, v in coders.items():
                out.append(f"| {ds} | {step} | {k} | {v['tokens']:.2f} | {ref / v['tokens']:.3f} | "
                           f"{v.get('words', '-')} | {g(v.get('encode_chunks_per_s'))} | "
                           f"{g(v.get('decode_chunks_per_s'))} | {v['mae_norm']:.4g} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.tokenizers.data import study_parser, study_splits

    p = study_parser("positional", __doc__, "robosuite,puma,adroit_door,myodm_hand", "robosuite only, two steps")
    a = p.parse_args(argv)
    info, t0 = RunInfo.start(), time.perf_counter()
    steps = QUICK_STEPS if a.quick else STEPS
    points: dict[str, dict[str, Any]] = {}
    matched: list[dict[str, Any]] = []
    for ds, data in study_splits(a):
        points[ds], rows = sweep(ds, data, steps, lambda d, st: coder_points(d, st, timing=st == DEFAULT_STEP))
        matched += rows
    fields = {"default_step": DEFAULT_STEP, "points": points, "matched": matched}
    return finish_study(a, "tokenizer_positional", info, t0, fields, _table)


if __name__ == "__main__":
    main()
