"""Round 10 of issue 14: what 1.5x FAST would have to come from, by high-rate arithmetic over measured numbers.

No fitting: it reads two results the repository holds, the tokenizer benchmark's fronts (``tokenizers.json``: FAST's
values/token at each error, T = 30) and the positional study's points (``tokenizer_positional.json``: the default
family's BPE tokens and the ideal token counts, entropy / 11 bits, of coders that know each symbol's stream place,
alone or with the previous code). Per dataset and matched error it says:

- **what 1.5x allows**: FAST's tokens / 1.5, next to the default's BPE tokens and the better of the two ideal coders;
- **active values**: how many bits more the ideal coder spends per halving of the error, between the two steps that
  bracket it. A value whose rounding error is below its spread costs one bit more per halving; once every value of
  the chunk does, the coding is in the high-rate regime, where any two coders of the same source differ by a fixed
  number of bits per value, so their token ratio falls towards 1 as the error does;
- **bits per active value to save** beyond the ideal coder to reach 1.5x, against the most any quantizer can add to
  uniform rounding at high rate, the space-filling gain (1.53 dB = 0.254 bits per value, for MSE, reached only in
  unbounded dimension; the E8 lattice reaches 0.108, the Leech lattice 0.171), and against what knowing the previous
  code bought the ideal coder. What a row needs beyond both would have to come from statistical dependence between
  the KLT components that a linear transform and a first-order context do not see.

    python -m benchmarks.tokenizers.high_rate        # reads benchmarks/results/, writes tokenizer_high_rate.{json,md}

``--results DIR`` reads the two files from elsewhere, ``--out DIR`` writes elsewhere.
"""

from __future__ import annotations

import argparse
import json
import math
from itertools import pairwise
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, RunInfo
from benchmarks.tokenizers.data import DATASETS
from benchmarks.tokenizers.entropy_bound import BITS_PER_TOKEN, MATCHED_MAE, _at
from benchmarks.tokenizers.report import _on_front, at_mae_value, family

TARGET = 1.5
#: The space-filling gain: what an ideal vector quantizer adds to uniform scalar rounding at high rate, bits per value.
SPACE_FILLING_BITS = 0.5 * math.log2(math.pi * math.e / 6)
IDEAL = ("ideal: memoryless per place", "ideal: per place, previous code")
DEFAULT = "default family"


def fast_tokens(records: list[dict[str, Any]], dataset: str, mae: float) -> tuple[float | None, int | None]:
    """(FAST's tokens per chunk at ``mae`` on its front, values per chunk); None where its front does not reach it
    (or its coarsest point is already below it)."""
    horizon = DATASETS[dataset]["T"]
    rows = [r for r in records if r["dataset"] == dataset and r["horizon"] == horizon and _on_front(r)
            and family(r["method"]) == "FAST"]  # fmt: skip
    if not rows:
        return None, None
    values = round(rows[0]["values_per_token"] * rows[0]["tokens_mean"])
    kind, vpt = at_mae_value([(r["values_per_token"], r["mae_norm"]) for r in rows], mae)
    return (values / vpt if kind == "=" else None), values


def active_values(points: list[tuple[float, float]], mae: float) -> float | None:
    """Bits the coder spends more per halving of the error, between the two ``(MAE, tokens)`` points that bracket
    ``mae`` (None outside them)."""
    for (m0, t0), (m1, t1) in pairwise(sorted(points)):
        if m0 <= mae <= m1 and m1 > m0:
            return BITS_PER_TOKEN * (t0 - t1) / math.log2(m1 / m0)
    return None


def dataset_rows(dataset: str, per_step: dict[str, dict[str, Any]], records: list[dict[str, Any]]) -> list[dict]:
    """One row per matched error that FAST's front and the study's points both reach."""
    def curve(coder: str) -> list[tuple[float, float]]:
        return [(p[coder]["mae_norm"], p[coder]["tokens"]) for p in per_step.values()]

    out = []
    for mae in MATCHED_MAE:
        fast, values = fast_tokens(records, dataset, mae)
        ideal = {k: _at(curve(k), mae) for k in IDEAL}
        bpe = _at(curve(DEFAULT), mae)
        if fast is None or bpe is None or None in ideal.values():
            continue
        best = min(IDEAL, key=lambda k: ideal[k])
        active = active_values(curve(best), mae)
        save = BITS_PER_TOKEN * (ideal[best] - fast / TARGET)
        context = BITS_PER_TOKEN * (ideal[IDEAL[0]] - ideal[IDEAL[1]])
        out.append({
            "dataset": dataset, "mae": mae, "fast_tokens": fast, "bpe_tokens": bpe, "ideal_tokens": ideal[best],
            "ideal_coder": best, "allowed_tokens": fast / TARGET, "values": values, "active_values": active,
            "save_bits_per_active_value": save / active if active else None,
            "context_bits_per_active_value": context / active if active else None,
        })  # fmt: skip
    return out


def verdict(row: dict[str, Any]) -> str:
    """Where the bits 1.5x needs would have to come from."""
    save = row["save_bits_per_active_value"]
    if save is None:
        return "-"
    if save <= 0:
        return "an ideal coder over the default's symbols reaches it"
    if save <= SPACE_FILLING_BITS:
        return "within what a vector quantizer can add (needs one near the bound, and an ideal coder)"
    return "beyond any quantizer: only dependence the KLT and a first-order context miss"


def _table(result: dict[str, Any]) -> str:
    f = lambda v, p=1: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    out = [f"What {TARGET:g}x FAST's values/token needs, per dataset and matched test MAE (tokens per chunk; ideal: "
           "the better of the positional study's two ideal coders; active: bits more per halving of the error; save: "
           f"the bits per active value a coder must save beyond the ideal one; a vector quantizer adds at most "
           f"{SPACE_FILLING_BITS:.3f} at high rate):", "",
           "| dataset | MAE | FAST | default BPE (FAST / it) | ideal (FAST / it) | 1.5x allows | values | active | "
           "save / active value | context bought / active value | so |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in result["rows"]:
        out.append(f"| {r['dataset']} | {r['mae']:g} | {f(r['fast_tokens'])} | {f(r['bpe_tokens'])} "
                   f"({r['fast_tokens'] / r['bpe_tokens']:.2f}x) | {f(r['ideal_tokens'])} "
                   f"({r['fast_tokens'] / r['ideal_tokens']:.2f}x) | {f(r['allowed_tokens'])} | {r['values']} | "
                   f"{f(r['active_values'], 0)} | {f(r['save_bits_per_active_value'], 2)} | "
                   f"{f(r['context_bits_per_active_value'], 2)} | {verdict(r)} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.tokenizers.levers import write_study

    p = argparse.ArgumentParser(prog="python -m benchmarks.tokenizers.high_rate", description=__doc__.split("\n")[0])
    p.add_argument("--results", type=Path, default=RESULTS, help="folder with tokenizers.json and "
                   "tokenizer_positional.json (default: benchmarks/results)")  # fmt: skip
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args(argv)
    records = json.loads((a.results / "tokenizers.json").read_text())
    positional = json.loads((a.results / "tokenizer_positional.json").read_text())
    if positional.get("quick"):
        raise SystemExit(f"{a.results / 'tokenizer_positional.json'} is a --quick run: too few steps to bracket errors")
    rows = [r for ds, per_step in positional["points"].items() for r in dataset_rows(ds, per_step, records)]
    inputs = {"tokenizers.json": f"{len(records)} records", "tokenizer_positional.json": positional["timestamp"]}
    result = {**RunInfo.start().metadata(), "inputs": inputs, "target": TARGET,
              "space_filling_bits": SPACE_FILLING_BITS, "rows": rows}  # fmt: skip
    return write_study(a.out, "tokenizer_high_rate", result, _table(result))


if __name__ == "__main__":
    main()
