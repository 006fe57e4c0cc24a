"""Round 8 of issue 14: six more levers on the default's pipeline, each measured against the default's own family.

The default family is the shipped configuration at several steps (KLT in the trajectory's space, N = T, dead zone
0.4, 512 symbols; 1024 below step 0.06, as the benchmark's fine end). Each lever changes one thing:

- ``spatial KLT``: the group's DoFs rotated by the eigenvectors of their covariance (train split, normalized)
  before the spline, and back after it: a KLT across DoFs in front of the per-DoF KLT over time;
- ``centroid decode``: a nonzero component decodes at the mean of the training values that rounded to it (one
  offset per group and component) instead of at the multiple of the step; the ids do not change;
- ``tail dead zone``: a DoF's last nonzero component is dropped while it is +-1 and its value rounds to it with
  less than ``1 - TAIL_ROUNDING`` steps to spare (an encode-side rate-distortion choice: a trailing +-1 costs the
  symbols up to it); with the centroid decode;
- ``alphabet 256``: 256 symbols instead of 512, more of the 2048-word vocabulary left to merges (where nothing
  clips: from step 0.06 up);
- ``Unigram``: HF ``tokenizers``' Unigram model instead of BPE over the same symbol strings (default step only);
- ``class alphabets``: the nonzero values of the higher KLT components written with their own (narrow) symbols, so
  the coder knows a component's class as the per-position entropy model does (default step only), next to the
  ideal tokens of memoryless models that know the position, the (group, class) or the group only.

At matched error the table gives the default family's tokens over the lever's (above 1: the lever wins; each
ratio multiplies the default's ratio to FAST). The levers that change the coder only keep the error, so their
ratio is the token ratio at the default step.

    python -m benchmarks.tokenizers.levers             # robosuite, PUMA (chose the defaults), Adroit, MyoDM hand
    python -m benchmarks.tokenizers.levers --quick     # robosuite, two steps

Writes ``tokenizer_levers.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import RunInfo, write_results
from benchmarks.tokenizers.entropy_bound import BITS_PER_TOKEN, MATCHED_MAE, _at, cross_entropy_bits
from omnisat_train.tokenizer.klt import ScalarKLT
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

STEPS = (0.02, 0.035, 0.06, 0.1, 0.17)
QUICK_STEPS = (0.06, 0.1)
#: The default's step: the levers that refit the coder run there only (a Unigram fit takes ~30 s).
DEFAULT_STEP = 0.1
TAIL_ROUNDING = 0.3
#: ``class alphabets``: (first component of the class, largest |value| written with the class's own symbols).
CLASSES = ((4, 15), (12, 7))
CODER_WINDOWS = 20_000


class SpatialKLTTokenizer(OmniSATTokenizer):
    """The tokenizer with each group's normalized DoFs rotated by ``rotations[(embodiment, group)]`` (``[|g|, |g|]``
    orthonormal) before the spline fit and rotated back after the decode's spline evaluation."""

    def __init__(self, *args: Any, rotations: dict[tuple[str, str], np.ndarray] | None = None, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.rotations = dict(rotations or {})

    @classmethod
    def builder(cls, rotations: dict[tuple[str, str], np.ndarray]) -> Callable[..., SpatialKLTTokenizer]:
        """What ``fit_tokenizer`` calls to make the untrained tokenizer, with these rotations."""
        return lambda *args, **kw: cls(*args, rotations=rotations, **kw)

    def control_points(self, x_norm: torch.Tensor, embodiment: str) -> dict[str, torch.Tensor]:
        out = {}
        for g, dims in self.layouts[embodiment].groups.items():
            xg = x_norm[:, :, list(dims)]
            rot = self.rotations.get((embodiment, g))
            if rot is not None:
                xg = torch.from_numpy((xg.numpy().astype(np.float64) @ rot).astype(np.float32))
            out[g] = self.splines[g].fit(xg)
        return out

    def _reconstruct(self, codes: np.ndarray, embodiment: str, horizon: int) -> torch.Tensor:
        x = super()._reconstruct(codes, embodiment, horizon).numpy()
        for g, dims in self.layouts[embodiment].groups.items():
            rot = self.rotations.get((embodiment, g))
            if rot is not None:
                x[:, :, list(dims)] = x[:, :, list(dims)] @ rot.T
        return torch.from_numpy(x)


def dof_rotations(data: dict) -> dict[tuple[str, str], np.ndarray]:
    """Per continuous group of two or more DoFs: eigenvectors of the normalized train actions' covariance."""
    lay = data["layout"]
    xn = np.asarray(data["stats"].normalize(data["train_chunks"]), dtype=np.float64).reshape(-1, lay.dim)
    out = {}
    for g, dims in lay.groups.items():
        if g != "gripper" and len(dims) > 1:
            w, v = np.linalg.eigh(np.cov(xn[:, list(dims)].T))
            out[(data["name"], g)] = v[:, np.argsort(-w)]
    return out


def family_config(step: float, symbols: int | None = None) -> Any:
    from benchmarks.tokenizers.methods import klt_cfg

    return klt_cfg("chunk_len", step, 30, steps=50, symbols=symbols or (1024 if step < 0.06 else 512),
                   space="trajectory")  # fmt: skip


def _fit(data: dict, cfg: Any) -> OmniSATTokenizer:
    """The benchmark's OmniSAT fit (:func:`~benchmarks.tokenizers.methods.fit_omnisat`: the train episodes)."""
    from benchmarks.tokenizers.methods import fit_omnisat

    return fit_omnisat(data, cfg)[0]


def _fit_spatial(data: dict, cfg: Any) -> SpatialKLTTokenizer:
    """The same fit, of the tokenizer with the DoFs rotated (``fit_tokenizer`` builds it with the rotations)."""
    from omnisat_train.tokenizer.fit import EmbodimentData, fit_tokenizer

    return fit_tokenizer([EmbodimentData(data["name"], [e.actions for e in data["train"]], data["layout"])], cfg,
                         SpatialKLTTokenizer.builder(dof_rotations(data)), progress=False)  # fmt: skip


# -- the quantizer's values and codes, outside the tokenizer (for the decode and encode levers) ---------------------
def scaled_components(tok: OmniSATTokenizer, emb: str, chunks: np.ndarray) -> dict[str, np.ndarray]:
    """Per KLT group: every DoF's components in steps (before rounding), ``[B * |g|, N]``; chunks clipped to the
    encodable range as ``encode_report`` clips them."""
    ((rows, x),) = tok._normalized_batches(chunks, emb, clip=True)[0]  # one chunk length: one part, in order
    assert (rows == np.arange(len(chunks))).all()
    out = {}
    for g, ctrl in tok.control_points(x, emb).items():
        q = tok.quantizers[g]
        if isinstance(q, ScalarKLT):
            items = ctrl.reshape(-1, ctrl.shape[-1]).double().numpy()
            out[g] = (items - q.mean.numpy()) @ q.basis.numpy() / q.step
    return out


def drop_trailing_ones(codes: np.ndarray, comps: np.ndarray, half: int, rounding: float) -> np.ndarray:
    """``codes`` ``[M, N]`` (zero symbol ``half``) with each row's last nonzero dropped while it is +-1 and its value
    ``comps`` (in steps) is below ``1 - rounding``: repeated, so a tail of such ones goes together."""
    k = codes.astype(np.int64) - half
    rows = np.arange(len(k))
    while True:
        nz = k != 0
        last = k.shape[1] - 1 - np.argmax(nz[:, ::-1], axis=1)
        drop = nz.any(1) & (np.abs(k[rows, last]) == 1) & (np.abs(comps[rows, last]) < 1 - rounding)
        if not drop.any():
            return k + half
        k[rows[drop], last[drop]] = 0


def centroid_offsets(comps: np.ndarray, codes: np.ndarray, half: int) -> np.ndarray:
    """Per component: mean of ``|value| - |integer|`` (steps) over the items whose integer is nonzero."""
    k = codes.astype(np.int64) - half
    nz = k != 0
    return np.where(nz, np.abs(comps) - np.abs(k), 0.0).sum(0) / np.maximum(nz.sum(0), 1)


def group_codes(tok: OmniSATTokenizer, emb: str, chunks: np.ndarray, tail: float | None) -> dict[str, Any]:
    """Stream codes ``[B, S]`` of ``chunks`` (the tail rule applied where ``tail``), and per KLT group its values."""
    codes = tok.encode_codes(chunks, emb, clip=True)
    stream, comps = tok._streams[emb], scaled_components(tok, emb, chunks)
    b = len(codes)
    for g, r in comps.items():
        q = tok.quantizers[g]
        c = codes[:, stream.index[g]].reshape(b * len(tok.layouts[emb].groups[g]), -1)
        if tail is not None:
            c = drop_trailing_ones(c, r, q.num_symbols // 2, tail)
        codes[np.arange(b)[:, None, None], stream.index[g][None]] = c.reshape(b, -1, c.shape[1])
    return {"codes": codes, "comps": comps}


def decode_codes(tok: OmniSATTokenizer, emb: str, codes: np.ndarray, horizon: int,
                 offsets: dict[str, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """Stream codes -> actions in original units, a KLT component decoding at ``(|k| + offset) step`` where given."""
    lay, stream = tok.layouts[emb], tok._streams[emb]
    b = len(codes)
    xn = np.zeros((b, horizon, lay.dim), dtype=np.float32)
    for g, dims in lay.groups.items():
        q, c = tok.quantizers[g], codes[:, stream.index[g]].reshape(b * len(dims), -1)
        if offsets and g in offsets:
            k = (c - q.num_symbols // 2).astype(np.float64)
            ctrl = ((k + np.sign(k) * offsets[g]) * q.step) @ q.synthesis.numpy() + q.mean.numpy()
        else:
            ctrl = q.decode_np(c)
        xn[:, :, list(dims)] = tok.splines[g].evaluate_np(ctrl.astype(np.float32).reshape(b, len(dims), -1), horizon)
    return tok.stats[emb].denormalize(xn)


def point(data: dict, tok: OmniSATTokenizer, codes: np.ndarray, decoded: np.ndarray) -> dict[str, float]:
    """Tokens per test chunk (the tokenizer's BPE over ``codes``) and the normalized test MAE of ``decoded``."""
    from benchmarks.tokenizers.measure import _errors

    ids = tok.bpe.encode(tok.codes_to_symbols(codes, data["name"]))
    return {"tokens": float(np.mean([len(i) for i in ids])),
            "mae_norm": _errors(data, data["test_chunks"], decoded)["mae_norm"]}  # fmt: skip


def quantizer_levers(data: dict, step: float) -> dict[str, dict[str, float]]:
    """The default family's point at ``step`` and the encode / decode levers on the same fitted tokenizer."""
    emb, test, horizon = data["name"], data["test_chunks"], data["T"]
    tok = _fit(data, family_config(step))
    out = {}
    plain = group_codes(tok, emb, test, tail=None)
    out["default family"] = point(data, tok, plain["codes"], decode_codes(tok, emb, plain["codes"], horizon))
    for label, tail in (("centroid decode", None), ("tail dead zone + centroid", TAIL_ROUNDING)):
        train = group_codes(tok, emb, data["train_chunks"], tail)
        stream = tok._streams[emb]
        offsets = {g: centroid_offsets(r, train["codes"][:, stream.index[g]].reshape(len(r), -1),
                                       tok.quantizers[g].num_symbols // 2)
                   for g, r in train["comps"].items()}  # fmt: skip
        codes = plain["codes"] if tail is None else group_codes(tok, emb, test, tail)["codes"]
        out[label] = point(data, tok, codes, decode_codes(tok, emb, codes, horizon, offsets))
    return out


def refit_levers(data: dict, step: float) -> dict[str, dict[str, float]]:
    """The levers that fit a different tokenizer: the KLT across DoFs, and the smaller alphabet (no clipping)."""
    emb, test, horizon = data["name"], data["test_chunks"], data["T"]
    out = {}
    spatial = _fit_spatial(data, family_config(step))
    codes = spatial.encode_codes(test, emb, clip=True)
    out["spatial KLT"] = point(data, spatial, codes, spatial.decode(spatial.bpe.encode(
        spatial.codes_to_symbols(codes, emb)), horizon, emb))
    if step >= 0.06:
        small = _fit(data, family_config(step, symbols=256))
        codes = small.encode_codes(test, emb, clip=True)
        out["alphabet 256"] = point(data, small, codes, decode_codes(small, emb, codes, horizon))
    return out


def class_symbols(tok: OmniSATTokenizer, emb: str, codes: np.ndarray) -> tuple[np.ndarray, int]:
    """The BPE's symbols with the nonzero values of the KLT components in :data:`CLASSES` moved to narrow ranges of
    their own (appended after the alphabet); a value beyond its class's range keeps the shared symbol."""
    sym = tok.codes_to_symbols(codes, emb).copy()
    stream = tok._streams[emb]
    base = tok.alphabet_size
    # The component of each symbol: the stream position it spells. With end_of_dof a row is shorter than the stream,
    # so positions are recomputed by skipping each DoF's trailing zeros as symbols() does.
    comp_of = np.full(sym.shape, -1)
    half = {g: tok.quantizers[g].num_symbols // 2 for g in tok.group_names if isinstance(tok.quantizers[g], ScalarKLT)}
    for i, row in enumerate(codes):
        col = 0
        for g in tok.layouts[emb].groups:
            for idx in stream.index[g]:
                seg = row[idx]
                if g in half:
                    nz = np.flatnonzero(seg != half[g])
                    n = nz[-1] + 1 if len(nz) else 0
                    comp_of[i, col : col + n] = np.arange(n)
                    col += n + (n < len(seg))  # the end-of-DoF symbol
                else:
                    col += len(seg)
    value = sym - tok.symbol_offset(next(iter(half)), 0) - next(iter(half.values()))
    for first, r in CLASSES:
        cls = (comp_of >= first) & (np.abs(value) <= r) & (value != 0)
        last = [f for f, _ in CLASSES if f > first]
        if last:
            cls &= comp_of < last[0]
        sym[cls] = base + value[cls] + r
        base += 2 * r + 1
    return sym, base


def coder_windows(data: dict) -> np.ndarray:
    """What a coder is fitted on: up to :data:`CODER_WINDOWS` stride-1 windows of the train episodes (a fixed pick)."""
    from benchmarks.tokenizers.data import chunk_episodes

    windows, _ = chunk_episodes(data["train"], data["T"], 1)
    return windows[np.random.default_rng(0).permutation(len(windows))[:CODER_WINDOWS]]


def coder_levers(data: dict) -> dict[str, dict[str, float]]:
    """At the default step: a fresh BPE, Unigram and the class alphabets over the same training symbol strings."""
    from tokenizers import Tokenizer, models, trainers

    from omnisat_train.tokenizer.bpe import CodeBPE, symbols_to_strings

    emb = data["name"]
    tok = _fit(data, family_config(DEFAULT_STEP))
    tr_codes, te_codes = (tok.encode_codes(x, emb, clip=True) for x in (coder_windows(data), data["test_chunks"]))
    tr, te = (tok.codes_to_symbols(c, emb) for c in (tr_codes, te_codes))
    a = tok.alphabet_size
    bpe = CodeBPE.train([tr], a, 2048)
    out = {"BPE (refit on these strings)": {"tokens": float(np.mean([len(i) for i in bpe.encode(te)]))}}
    base = 0xE000
    uni = Tokenizer(models.Unigram())
    uni.train_from_iterator(symbols_to_strings(tr, a), trainer=trainers.UnigramTrainer(
        vocab_size=2048, initial_alphabet=[chr(base + i) for i in range(a)], special_tokens=[], max_piece_length=16,
        show_progress=False))  # fmt: skip
    encs = uni.encode_batch(symbols_to_strings(te, a), add_special_tokens=False)
    out["Unigram"] = {"tokens": float(np.mean([len(e.ids) for e in encs]))}
    (ctr, a2), (cte, _) = class_symbols(tok, emb, tr_codes), class_symbols(tok, emb, te_codes)
    cbpe = CodeBPE.train([ctr], a2, 2048)
    out["class alphabets"] = {"tokens": float(np.mean([len(i) for i in cbpe.encode(cte)]))}
    # What the class alphabets try to hand the coder, as ideal (entropy) tokens of a memoryless model over the codes:
    # one categorical per stream position, per (group, component class), and per group only.
    out["ideal: per position"] = {"tokens": cross_entropy_bits(tr_codes, te_codes, context=False) / BITS_PER_TOKEN}
    groups = np.array([g for g, _, _ in tok._streams[emb].entries])
    comp = np.array([lvl for _, _, lvl in tok._streams[emb].entries])
    klass = np.digitize(comp, [first for first, _ in CLASSES])
    pool = np.char.add(groups, klass.astype(str))
    out["ideal: per group and class"] = {"tokens": pooled_bits(tr_codes, te_codes, pool) / BITS_PER_TOKEN}
    out["ideal: per group"] = {"tokens": pooled_bits(tr_codes, te_codes, groups) / BITS_PER_TOKEN}
    return out


def pooled_bits(train: np.ndarray, test: np.ndarray, pool: np.ndarray) -> float:
    """Mean bits per test row ``[B, S]`` under one categorical per value of ``pool`` ``[S]`` (its positions'
    symbols pooled; add-1/2 over the two splits' range, as :func:`cross_entropy_bits`)."""
    lo = int(min(train.min(), test.min()))
    k = int(max(train.max(), test.max())) - lo + 1
    bits = 0.0
    for c in np.unique(pool):
        cols = pool == c
        p = np.bincount((train[:, cols] - lo).ravel(), minlength=k) + 0.5
        bits -= np.log2(p / p.sum())[test[:, cols] - lo].sum(1).mean()
    return float(bits)


def matched_rows(name: str, per_step: dict[float, dict[str, dict[str, float]]]) -> list[dict[str, Any]]:
    """Per lever swept over the steps: the default family's tokens over the lever's at each matched error."""
    family = [(p["default family"]["mae_norm"], p["default family"]["tokens"]) for p in per_step.values()]
    levers = sorted({k for p in per_step.values() for k in p} - {"default family"})
    rows = []
    for lever in levers:
        pts = [(p[lever]["mae_norm"], p[lever]["tokens"]) for p in per_step.values() if lever in p]
        ratios = {}
        for m in MATCHED_MAE:
            a, b = _at(family, m), _at(pts, m)
            ratios[f"{m:g}"] = a / b if a and b else None
        rows.append({"dataset": name, "lever": lever, "steps": len(pts), "ratio": ratios})
    return rows


def sweep(name: str, data: dict, steps: tuple[float, ...],
          measure: Callable[[dict, float], dict[str, dict[str, float]]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:  # fmt: skip
    """``measure(data, step)`` at each step (each printed as it comes): the points by step, and the default family's
    tokens over each lever's at matched error (:func:`matched_rows`)."""
    per_step = {}
    for step in steps:
        per_step[step] = measure(data, step)
        print(json.dumps({"dataset": name, "step": step, **per_step[step]}), flush=True)
    return {f"{s:g}": v for s, v in per_step.items()}, matched_rows(name, per_step)


def write_study(out: str | Path, name: str, result: dict[str, Any], table: str) -> dict[str, Any]:
    """Write ``name.{json,md}`` to ``out``, print the table, return the result."""
    write_results(Path(out), name, result, table)
    print(table)
    return result


def finish_study(args: Any, name: str, info: RunInfo, t0: float, fields: dict[str, Any],
                 table: Callable[[dict[str, Any]], str]) -> dict[str, Any]:  # fmt: skip
    """A study's result (the run's metadata, seconds since ``t0``, ``--quick`` and ``fields``) written as ``name``
    (``_quick`` appended on a quick run) to ``--out`` with its ``table(result)``: :func:`write_study`."""
    result = {**info.metadata(), "seconds": round(time.perf_counter() - t0, 1), "quick": args.quick, **fields}
    return write_study(args.out, name + ("_quick" if args.quick else ""), result, table(result))


def _table(result: dict[str, Any]) -> str:
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    out = ["Default family's tokens over the lever's at matched test MAE (above 1: the lever wins):", "",
           "| dataset | lever | steps | " + " | ".join(f"{m:g}" for m in MATCHED_MAE) + " |",
           "|---|---|---|" + "---|" * len(MATCHED_MAE)]  # fmt: skip
    for r in result["matched"]:
        out.append(f"| {r['dataset']} | {r['lever']} | {r['steps']} | "
                   + " | ".join(f(r["ratio"][f"{m:g}"]) for m in MATCHED_MAE) + " |")  # fmt: skip
    out += ["", f"Coders over the same symbols at step {DEFAULT_STEP:g} (same error; refit BPE tokens over the "
            "coder's):", "", "| dataset | coder | tokens | BPE / coder |", "|---|---|---|---|"]  # fmt: skip
    for ds, coders in result["coders"].items():
        ref = coders["BPE (refit on these strings)"]["tokens"]
        for k, v in coders.items():
            out.append(f"| {ds} | {k} | {v['tokens']:.2f} | {ref / v['tokens']:.3f} |")
    out += ["", "Every point (tokens per test chunk, normalized test MAE):", "", "| dataset | step | lever | tokens | MAE |",
            "|---|---|---|---|---|"]  # fmt: skip
    for ds, per_step in result["points"].items():
        for step, levers in per_step.items():
            for k, v in levers.items():
                out.append(f"| {ds} | {step} | {k} | {v['tokens']:.2f} | {v['mae_norm']:.4g} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.tokenizers.data import study_parser, study_splits

    p = study_parser("levers", __doc__, "robosuite,puma,adroit_door,myodm_hand", "robosuite only, two steps")
    a = p.parse_args(argv)
    info, t0 = RunInfo.start(), time.perf_counter()
    steps = QUICK_STEPS if a.quick else STEPS
    points: dict[str, dict[str, Any]] = {}
    coders: dict[str, Any] = {}
    matched: list[dict[str, Any]] = []
    for ds, data in study_splits(a):
        points[ds], rows = sweep(ds, data, steps, lambda d, st: {**quantizer_levers(d, st), **refit_levers(d, st)})
        matched += rows
        coders[ds] = coder_levers(data)
        print(json.dumps({"dataset": ds, "coders": coders[ds]}), flush=True)
    fields = {"tail_rounding": TAIL_ROUNDING, "classes": CLASSES, "points": points, "matched": matched,
              "coders": coders}  # fmt: skip
    return finish_study(a, "tokenizer_levers", info, t0, fields, _table)


if __name__ == "__main__":
    main()
