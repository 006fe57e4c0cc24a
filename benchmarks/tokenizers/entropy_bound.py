"""How few tokens could any coder spend on a tokenizer's symbol stream? An entropy bound for issue 14's 1.5x.

FAST and the OmniSAT KLT default are both *transform + uniform rounding + BPE*. BPE is the entropy coder: it maps
runs of symbols to one of ``V`` tokens. A token from a ``V``-word vocabulary carries at most ``log2 V`` bits, so a
chunk whose symbols cost ``H`` bits under the best model of a class needs at least ``H / log2 V`` tokens from any
coder using that model (a Tunstall / arithmetic coder approaches it). This module measures ``H`` as the
**cross-entropy of the held-out symbols** under models fitted on the train symbols:

- ``pos``: one categorical per stream position (what a memoryless coder can know; Krichevsky-Trofimov add-1/2
  over the train alphabet);
- ``pos+prev``: the same, conditioned on whether the previous stream symbol was that position's most common one
  (the run structure BPE exploits: after a zero coefficient, the next is likely zero too).

and reports, per tokenizer point: actual BPE tokens per chunk, the two ideal token counts, and the error. At
matched error it answers: can *any* coder over the KLT symbols reach 1.5x FAST's values/token?

    python -m benchmarks.tokenizers.entropy_bound            # robosuite, PUMA, MyoDM wrist at T = 30
    python -m benchmarks.tokenizers.entropy_bound --quick    # one dataset, three points per family

Writes ``tokenizer_entropy_bound.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import json
import time
from itertools import pairwise, product
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RunInfo, write_results

FAST_SCALES = (2, 3, 5, 10, 20, 50)
#: (control points, step) of each KLT family's points: N20 for the coarse errors, N30 (lower fit floor) for the fine.
KLT_POINTS = ((20, 0.3), (20, 0.17), (20, 0.1), (30, 0.06), (30, 0.035), (30, 0.02))
KLT_SPACES = {"control": "OmniSAT KLT", "trajectory": "OmniSAT KLT-traj"}
MATCHED_MAE = (3e-2, 2e-2, 1e-2, 5e-3)
#: Bits one id of the 2048-word vocabulary carries at most: ideal tokens = bits / this.
BITS_PER_TOKEN = float(np.log2(2048))


def cross_entropy_bits(train: np.ndarray, test: np.ndarray, *, context: bool) -> float:
    """Mean bits per chunk of ``test`` ``[B, S]`` symbols under per-position categoricals fitted on ``train``
    (add-1/2 over every value in the two splits' range, so a symbol train never saw at a position costs what the
    smoothing leaves it). ``context``: each position's categorical split by whether the previous symbol was the
    previous position's most common one."""
    lo, hi = int(min(train.min(), test.min())), int(max(train.max(), test.max()))
    k = hi - lo + 1
    tr, te = train - lo, test - lo
    s = tr.shape[1]
    mode = np.array([np.bincount(tr[:, j], minlength=k).argmax() for j in range(s)])
    bits = np.zeros(len(te))
    for j in range(s):
        ctx_tr = (tr[:, j - 1] == mode[j - 1]) if (context and j) else np.zeros(len(tr), bool)
        ctx_te = (te[:, j - 1] == mode[j - 1]) if (context and j) else np.zeros(len(te), bool)
        for c in (False, True):
            counts = np.bincount(tr[ctx_tr == c, j], minlength=k) + 0.5
            p = counts / counts.sum()
            rows = ctx_te == c
            bits[rows] -= np.log2(p[te[rows, j]])
    return float(bits.mean())


def _record(name: str, family: str, data: dict, tok: Any, emb: str | None, train_sym: np.ndarray,
            test_sym: np.ndarray) -> dict[str, Any]:  # fmt: skip
    """One point: the tokenizer's real BPE tokens and error on the test chunks, and the ideal tokens of its symbol
    streams (``train_sym`` / ``test_sym``, ``[B, S]``) under both models."""
    from benchmarks.tokenizers.measure import _errors

    test = data["test_chunks"]
    rep = tok.encode_report(test, embodiment=emb)  # held-out chunks beyond the fitted range clip, as they encode
    mae = _errors(data, test, tok.decode(rep.ids, data["T"], embodiment=emb))["mae_norm"]
    log_v = np.log2(tok.vocab_size)
    h_pos = cross_entropy_bits(train_sym, test_sym, context=False)
    h_ctx = cross_entropy_bits(train_sym, test_sym, context=True)
    rec = {"dataset": data["name"], "method": name, "family": family, "mae_norm": mae,
           "tokens_bpe": float(np.mean([len(i) for i in rep.ids])), "bits_pos": h_pos, "bits_pos_prev": h_ctx,
           "tokens_ideal_pos": h_pos / log_v, "tokens_ideal_pos_prev": h_ctx / log_v,
           "symbols_per_chunk": int(test_sym.shape[1]), "values": data["T"] * len(data["layout"].coded_dims),
           "vocab_size": int(tok.vocab_size)}  # fmt: skip
    print(json.dumps({k: rec[k] for k in ("method", "mae_norm", "tokens_bpe", "tokens_ideal_pos_prev")}))
    return rec


def _fast_points(data: dict, scales: tuple[int, ...]) -> list[dict[str, Any]]:
    from benchmarks.tokenizers.methods import fit_baseline
    from omnisat_train.tokenizer.baselines.fast import FASTConfig

    out = []
    for s in scales:
        tok = fit_baseline("fast", data["name"], data["train_chunks"], data["layout"],
                           FASTConfig(scale=s, vocab_size=2048, order="dof"))  # fmt: skip
        sym_tr, sym_te = (np.clip(tok._ints(tok.normalize(data[k])), tok.min_token, tok.max_token)  # as encode clips
                          for k in ("train_chunks", "test_chunks"))  # fmt: skip
        out.append(_record(f"FAST-dofmajor s{s}", "FAST", data, tok, None, sym_tr, sym_te))
    return out


def _klt_points(data: dict, points: tuple[tuple[int, float], ...], space: str) -> list[dict[str, Any]]:
    from benchmarks.tokenizers.methods import fit_omnisat, klt_cfg

    out = []
    emb = data["name"]
    for n, step in points:
        tok, _ = fit_omnisat(data, klt_cfg(n, step, data["T"], steps=200, symbols=512, space=space))
        sym_tr, sym_te = (tok.encode_codes(data[k], emb, clip=True) for k in ("train_chunks", "test_chunks"))
        label = f"OmniSAT klt{'-traj' if space == 'trajectory' else ''} N{n} s{step:g}"
        out.append(_record(label, KLT_SPACES[space], data, tok, emb, sym_tr, sym_te))
    return out


def _front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The ``(error, tokens)`` points no other point beats on both (fewer tokens at a lower error)."""
    out: list[tuple[float, float]] = []
    for e, t in sorted(points):
        if not out or t < out[-1][1]:
            out.append((e, t))
    return out


def _at(points: list[tuple[float, float]], mae: float) -> float | None:
    """Tokens at ``mae`` on a family's front, interpolated log-log (None outside its range)."""
    for (e0, t0), (e1, t1) in pairwise(_front(points)):
        if e0 <= mae <= e1:
            w = (np.log(mae) - np.log(e0)) / (np.log(e1) - np.log(e0)) if e1 > e0 else 0.0
            return float(np.exp(np.log(t0) + w * (np.log(t1) - np.log(t0))))
    return None


def matched(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per dataset, KLT family and error: FAST's BPE tokens vs the KLT's BPE and ideal tokens (ratios = values/token
    gain)."""
    def fam(ds: str, family: str, key: str) -> list[tuple[float, float]]:
        return [(r["mae_norm"], r[key]) for r in records if r["dataset"] == ds and r["family"] == family]

    rows = []
    for ds, klt_family, mae in product(sorted({r["dataset"] for r in records}), KLT_SPACES.values(), MATCHED_MAE):
        if fam(ds, klt_family, "tokens_bpe"):
            fast = _at(fam(ds, "FAST", "tokens_bpe"), mae)
            row: dict[str, Any] = {"dataset": ds, "family": klt_family, "mae": mae, "fast_bpe": fast}
            for key in ("tokens_bpe", "tokens_ideal_pos", "tokens_ideal_pos_prev"):
                klt = _at(fam(ds, klt_family, key), mae)
                row[f"klt_{key}"] = klt
                row[f"gain_{key}"] = fast / klt if fast and klt else None
            row["fast_ideal_pos_prev"] = _at(fam(ds, "FAST", "tokens_ideal_pos_prev"), mae)
            rows.append(row)
    return rows


def _f(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _gain_cell(row: dict[str, Any], key: str) -> str:
    return f"{_f(row['klt_' + key], '.1f')} ({_f(row['gain_' + key])}x)"


def _table(records: list[dict[str, Any]], rows: list[dict[str, Any]]) -> str:
    out = ["| dataset | method | MAE | BPE tokens | ideal tokens (pos) | ideal tokens (pos+prev) | BPE / ideal |",
           "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in records:
        out.append(f"| {r['dataset']} | {r['method']} | {r['mae_norm']:.2e} | {r['tokens_bpe']:.1f} | "
                   f"{r['tokens_ideal_pos']:.1f} | {r['tokens_ideal_pos_prev']:.1f} | "
                   f"{r['tokens_bpe'] / r['tokens_ideal_pos_prev']:.2f} |")  # fmt: skip
    out += ["", "Matched error: FAST-dofmajor's BPE tokens over the KLT's (values/token gain; 1.5 is the target):", "",
            "| dataset | KLT family | MAE | FAST BPE tokens | KLT BPE (gain) | KLT ideal pos (gain) | "
            "KLT ideal pos+prev (gain) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        out.append(f"| {r['dataset']} | {r['family']} | {r['mae']:.0e} | {_f(r['fast_bpe'], '.1f')} | {_gain_cell(r, 'tokens_bpe')} | "
                   f"{_gain_cell(r, 'tokens_ideal_pos')} | {_gain_cell(r, 'tokens_ideal_pos_prev')} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.tokenizers.data import study_parser, study_splits

    p = study_parser("entropy_bound", __doc__, "robosuite,puma,myodm_wrist", "robosuite only, three points per family")
    p.add_argument("--report-only", action="store_true", help="rewrite the tables from --out's JSON, fit nothing")
    a = p.parse_args(argv)
    info, t0 = RunInfo.start(), time.perf_counter()
    fast = FAST_SCALES[2:5] if a.quick else FAST_SCALES
    klt = KLT_POINTS[2:5] if a.quick else KLT_POINTS
    name = "tokenizer_entropy_bound" + ("_quick" if a.quick else "")
    records: list[dict[str, Any]] = []
    meta: dict[str, Any] = {}
    if a.report_only:  # the saved run's records and metadata, the tables made again
        meta = json.loads((Path(a.out) / f"{name}.json").read_text())
        records = meta.pop("records")
        meta.pop("matched", None)
    for _, data in study_splits(a) if not a.report_only else ():
        records += _fast_points(data, fast)
        for space in KLT_SPACES:
            records += _klt_points(data, klt, space)
    rows = matched(records)
    if not a.report_only:
        meta = {**info.metadata(), "seconds": round(time.perf_counter() - t0, 1)}
    result = {**meta, "quick": a.quick, "records": records, "matched": rows}
    table = _table(records, rows)
    write_results(Path(a.out), name, result, table)
    print(table)
    return result


if __name__ == "__main__":
    main()
