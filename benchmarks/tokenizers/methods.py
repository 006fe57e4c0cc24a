"""The methods and how each is fit: the baseline and OmniSAT grids, the synthetic FAST check, the sweeps' runs."""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from dataclasses import asdict
from typing import Any

import numpy as np

from benchmarks.tokenizers.measure import measure
from omnisat_train.tokenizer.baselines import BEASTConfig, FASTConfig
from omnisat_train.tokenizer.baselines.synthetic import synthetic_split
from omnisat_train.tokenizer.fit import EmbodimentData
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.registry import fit_action_tokenizer

#: The reference FAST processor (scale 10, vocab 2048) on :func:`synthetic_split`'s set (400/100 episodes of 300
#: steps, chunks of 30 at stride 5), as published: mean tokens per chunk and MAE in the set's normalized units.
REFERENCE_FAST = {"tokens_mean": 19.5, "mae_norm": 1.03e-2}


def baseline_grid(quick: bool, T: int) -> list[tuple[str, str, Any]]:
    """``(label, registry kind, config)`` of every baseline run (config ``None``: the kind's defaults)."""
    # Scales 2 and 3 reach the coarse errors (3e-2 and above) where spline+VQ tokenizers compete.
    fast_scales = [5, 10, 20] if quick else [2, 3, 5, 10, 20, 50, 100]
    vocabs = [2048] if quick else [1024, 2048]
    grid: list[tuple[str, str, Any]] = []
    for s in fast_scales:
        for v in vocabs:
            grid.append((f"FAST s{s} v{v}", "fast", FASTConfig(scale=s, vocab_size=v)))
    grid.append(
        ("FAST-refsplit s10 v2048", "fast", FASTConfig(scale=10, vocab_size=2048, word_split="reference"))
    )
    if not quick:
        for s in (2, 3, 5, 10, 20):
            grid.append(
                (f"FAST-dofmajor s{s} v2048", "fast", FASTConfig(scale=s, vocab_size=2048, order="dof"))
            )
    for n in [5, 10] if quick else [5, 8, 10]:
        if n <= T:
            grid.append((f"BEAST N{n}", "beast", BEASTConfig(num_basis=n)))
    grid.append(("Binning 256", "binning", None))
    return grid


def fit_baseline(kind: str, name: str, chunks: Any, layout: ActionLayout, cfg: Any) -> Any:
    """A baseline of ``kind`` fit on ready chunks ``[N, T, D]`` (``chunk_len=None``: the array is not cut again)
    of one embodiment, through the registry; the member for ``name``."""
    tok = fit_action_tokenizer(kind, [EmbodimentData(name, chunks, layout)], cfg, chunk_len=None)
    return tok.members[name]


def omnisat_grid(quick: bool, steps: int, T: int) -> list[tuple[str, Any]]:
    """OmniSAT configurations per dataset: the N x L grid (paper Table 5) plus one-factor variations around N8 L4."""
    from omnisat_train.tokenizer.config import GroupConfig, OmniSATConfig, preset

    fast = _omnisat_fit_settings(steps)
    if quick:
        return [("OmniSAT default", OmniSATConfig(**fast)), ("OmniSAT paper", preset("paper", **fast))]

    def cfg(n: int = 8, lv: int = 4, pos: int = 256, grip: GroupConfig | None = None, **kw) -> Any:
        groups = {
            "position": GroupConfig(pos, 3),
            "rotation": GroupConfig(pos, 3),
            "gripper": grip or GroupConfig(64, 0),
        }
        return OmniSATConfig(num_ctrl=n, num_levels=lv, groups=groups, **{**fast, "residual_tol": None, **kw})

    def grip_t(n: int, lv: int, **kw) -> Any:  # gripper: one degree-0 segment per step (N = T), one level
        return cfg(n, lv, grip=GroupConfig(64, 0, num_ctrl=T, num_levels=1), **kw)

    # First the configurations the defaults are picked from (a run cut short still has them), then the sweeps.
    grid = [("OmniSAT paper", preset("paper", **fast)), ("OmniSAT default", OmniSATConfig(**fast))]
    grid += [
        (f"OmniSAT N{n} L{lv} grip-N{T} grip-L1", grip_t(n, lv))
        for n, lv in ((8, 4), (12, 4), (12, 8), (12, 2))
    ]
    # Variable rate (residual_tol): stop coding a DoF once its control-point residual is within tol.
    grid += [(f"OmniSAT N{n} L8 grip-N{T} grip-L1 tol{t:g}", grip_t(n, 8, residual_tol=t))
             for n in (12, 16) for t in (0.01, 0.02, 0.04)]  # fmt: skip
    grid += [(f"OmniSAT N{n} L{lv}", cfg(n, lv)) for n in (4, 6, 8, 10, 12) for lv in (1, 2, 4, 8)]
    grid += [(f"OmniSAT N{n} L4 grip-N{T} grip-L1 mlp", grip_t(n, 4, encoder="mlp")) for n in (8, 12)]
    grid += [("OmniSAT N8 L4 mlp", cfg(encoder="mlp"))]
    # Codebook size per level (paper Table 6); 1024 needs a larger BPE vocab for its 2112-symbol alphabet.
    grid += [
        (f"OmniSAT N8 L4 K{k}", cfg(pos=k, bpe_vocab_size=2048 if k < 1024 else 4096))
        for k in (64, 128, 512, 1024)
    ]
    grid += [(f"OmniSAT N8 L{lv} level_major", cfg(lv=lv, order="level_major", end_of_dof=False)) for lv in (4, 8)]
    grid += [("OmniSAT N8 L2 group_level", cfg(lv=2, symbol_map="group_level")),
             ("OmniSAT N8 L4 group_level v4096", cfg(symbol_map="group_level", bpe_vocab_size=4096)),
             ("OmniSAT N8 L4 v4096", cfg(bpe_vocab_size=4096))]  # fmt: skip
    # 512 is below the 576-symbol alphabet of 256/256/64 codes: halve the codebooks to fit it.
    grid += [("OmniSAT N8 L4 bpe-off", cfg(bpe_vocab_size=None)), ("OmniSAT N8 L4 v1024", cfg(bpe_vocab_size=1024)),
             ("OmniSAT N8 L4 K128 v512", cfg(pos=128, bpe_vocab_size=512))]  # fmt: skip
    grid += [(f"OmniSAT N8 L4 grip-N{T // 2}", cfg(grip=GroupConfig(64, 0, num_ctrl=T // 2)))]
    # Training length: 5x the steps (convergence check).
    grid += [("OmniSAT N8 L4 5x steps", cfg(steps=5 * steps))]
    # The old protocol: fit on the stride-10 train chunks only (10x fewer windows), the control for "more data".
    grid += [("OmniSAT N8 L4 stride10-fit", cfg())]
    return grid


#: The rate knob of the ``klt`` quantizer (normalized units) and the control points of the KLT grid.
KLT_STEPS = (0.02, 0.035, 0.06, 0.1, 0.17, 0.3)
KLT_NUM_CTRL = (12, 20, 30)
#: The fine end of the default's family (N30, 1024 symbols, the spline's ridge at 1e-6): MAE 1e-2 to ~3e-3.
FINE_STEPS = (0.012, 0.02, 0.035, 0.06)
#: The coarse end of the same spline at 512 symbols (round 6).
COARSE_STEPS = (0.06, 0.1, 0.17, 0.3)


def klt_cfg(n: int | str, step: float, T: int, steps: int, symbols: int = 1024, vocab: int = 2048,
            space: str = "control", ridge: float | None = None) -> Any:  # fmt: skip
    """B-spline control points -> KLT (orthonormal in ``space``: control points or the decoded trajectory) ->
    scalar quantization at ``step`` (position, rotation and any other continuous group), the default's gripper (one
    degree-0 segment per step, one 64-code level) unchanged; ``ridge`` replaces the spline fit's (the config's
    default where None)."""
    from omnisat_train.tokenizer.config import DEFAULT_CONTINUOUS, GroupConfig, OmniSATConfig

    rounding = DEFAULT_CONTINUOUS.scalar_rounding if space == "trajectory" else 0.5  # the default's family
    klt = GroupConfig(symbols, 3, num_ctrl=n, scalar_step=step, klt_space=space, scalar_rounding=rounding)
    groups = {"position": klt, "rotation": klt, "gripper": GroupConfig(64, 0, num_ctrl=T, num_levels=1)}
    extra = {} if ridge is None else {"ridge": ridge}
    return OmniSATConfig(groups=groups, default_group=klt, bpe_vocab_size=vocab, **extra,
                         **_omnisat_fit_settings(steps))  # fmt: skip


def klt_grid(steps: int, T: int) -> list[tuple[str, Any]]:
    """The ``klt`` quantizer's fronts: the step (rate knob) at each number of control points."""
    grid = [(f"OmniSAT klt N{n} s{st:g}", klt_cfg(n, st, T, steps)) for n in KLT_NUM_CTRL for st in KLT_STEPS]
    # Half the symbols (more room for merges; the finest steps clip the largest component).
    return grid + [(f"OmniSAT klt N20 s{st:g} K512", klt_cfg(20, st, T, steps, symbols=512)) for st in KLT_STEPS]


def klt_traj_grid(steps: int, T: int) -> list[tuple[str, Any]]:
    """The default's family: the KLT orthonormal in the decoded trajectory's space, 512 symbols, at N20 and N30."""
    grid = [(f"OmniSAT klt-traj N{n} s{st:g}", klt_cfg(n, st, T, steps, symbols=512, space="trajectory"))
            for n in (20, 30) for st in KLT_STEPS]  # fmt: skip
    # The fine end with twice the symbols: at 512 the finest steps clip the largest components (round 4).
    grid += [(f"OmniSAT klt-traj N30 s{st:g} K1024", klt_cfg(30, st, T, steps, symbols=1024, space="trajectory"))
             for st in (0.01, 0.02, 0.035)]  # fmt: skip
    # ... and with a spline that can interpolate: at N = T = 30 the default ridge (1e-3) shrinks the chunk's
    # high-frequency part, a fit floor of 4e-3 on robosuite (round 5). The trajectory-space KLT does not need the
    # ridge's conditioning (it quantizes in the decoded trajectory's metric), so 1e-6 leaves only the rounding.
    grid += [(f"OmniSAT klt-traj N30 s{st:g} K1024 ridge1e-6",
              klt_cfg(30, st, T, steps, symbols=1024, space="trajectory", ridge=1e-6))
             for st in FINE_STEPS]  # fmt: skip
    # ... and the coarse end of that spline at the default's 512 symbols (round 6: the default is N = T, 1e-6).
    return grid + [(f"OmniSAT klt-traj N30 s{st:g} ridge1e-6",
                    klt_cfg(30, st, T, steps, symbols=512, space="trajectory", ridge=1e-6))
                   for st in COARSE_STEPS]  # fmt: skip


def _omnisat_fit_settings(steps: int) -> dict[str, Any]:
    """Fit settings of every benchmark OmniSAT run (moderate batch: 2 shared cores); the fit report is skipped."""
    return {
        "steps": steps,
        "batch_size": 2048,
        "kmeans_init_chunks": 4096,
        "kmeans_iters": 10,
        "val_fraction": 0.0,
        "bpe_train_chunks": 20_000,
    }


def fit_omnisat(data: dict, cfg: Any, *, stride10: bool = False) -> tuple[Any, float]:
    """Fit on the train split's *episodes* (windows drawn at every start, stride 1) or, as the old protocol, on its
    stride-10 chunks only (``stride10``)."""
    episodes = list(data["train_chunks"]) if stride10 else [e.actions for e in data["train"]]
    t0 = time.perf_counter()
    tok = fit_action_tokenizer("omnisat", [EmbodimentData(data["name"], episodes, data["layout"])], cfg,
                               progress=False)  # fmt: skip
    return tok, time.perf_counter() - t0


def fit_pooled(datas: list[dict], cfg: Any) -> tuple[Any, float]:
    """One tokenizer over every dataset (the unified token space): shared group codebooks, per-dataset stats."""
    t0 = time.perf_counter()
    tok = fit_action_tokenizer(
        "omnisat", [EmbodimentData(d["name"], [e.actions for e in d["train"]], d["layout"]) for d in datas], cfg,
        progress=False,
    )  # fmt: skip
    return tok, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------------------
# Synthetic check of the FAST baseline against the reference processor's published numbers


def synthetic_fast_check() -> list[dict[str, Any]]:
    train, test = synthetic_split()
    lay = ActionLayout.single_arm(7)
    out = []
    for label, cfg in [
        ("FAST-refsplit s10 v2048", FASTConfig(scale=10, vocab_size=2048, word_split="reference")),
        ("FAST s10 v2048", FASTConfig(scale=10, vocab_size=2048)),
    ]:
        t0 = time.perf_counter()
        tok = fit_baseline("fast", "synthetic", train, lay, cfg)
        fit_s = time.perf_counter() - t0
        ids = tok.encode(test)
        lengths = np.array([len(i) for i in ids])
        mae = float(np.abs(tok.decode(ids, 30) - test).mean())
        rec = {
            "dataset": "synthetic",
            "method": label,
            "config": asdict(cfg),
            "horizon": 30,
            "stride": 5,
            "split": "400/100 episodes, 22000/5500 chunks",
            "tokens_mean": float(lengths.mean()),
            "tokens_p99": float(np.percentile(lengths, 99)),
            "tokens_max": int(lengths.max()),
            "values_per_token": float(210 / lengths.mean()),
            "steps_per_token": float(30 / lengths.mean()),
            "mae_norm": mae,
            "mae_orig": mae,
            "max_err": float(np.abs(tok.decode(ids, 30) - test).max()),
            "fit_s": fit_s,
            "reference_tokens_mean": REFERENCE_FAST["tokens_mean"],
            "reference_mae_norm": REFERENCE_FAST["mae_norm"],
            "tokens_vs_reference": float(lengths.mean() / REFERENCE_FAST["tokens_mean"] - 1),
        }
        out.append(rec)
        print(f"synthetic {label}: {rec['tokens_mean']:.2f} tokens ({rec['tokens_vs_reference']:+.1%} vs reference 19.5), "
              f"MAE {mae:.3g} (reference 1.03e-2)", flush=True)  # fmt: skip
    return out


def run_baselines(data: dict, quick: bool, methods: set[str], only: set[str] | None = None) -> list[dict]:
    out = []
    for label, kind, cfg in baseline_grid(quick, data["T"]):
        if label.split()[0].split("-")[0].lower() not in methods or (only is not None and label not in only):
            continue
        t0 = time.perf_counter()
        try:
            tok = fit_baseline(kind, data["name"], data["train_chunks"], data["layout"], cfg)
        except ValueError as e:  # e.g. FAST: alphabet larger than the vocab at this scale
            print(f"  {label}: not fitted ({e})", flush=True)
            continue
        rec = measure(data, label, cfg, tok, time.perf_counter() - t0)
        out.append(rec)
        print(f"  {label} T{data['T']}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
              f"MAE {rec['mae_norm']:.3g}, clip {rec['clipped_fraction']:.1%}, "
              f"enc {rec['encode_chunks_per_s']:.0f}/s", flush=True)  # fmt: skip
    return out


def omnisat_record(data: dict, label: str, cfg: Any, tok: Any, fit_s: float) -> dict:
    rec = measure(data, label, cfg, tok, fit_s, omnisat=True)
    print(f"  {label} T{data['T']}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
          f"MAE {rec['mae_norm']:.3g} (fit {rec['fit_mae_norm']:.3g}, train {rec['train_mae_norm']:.3g}), "
          f"max {rec['max_err']:.2f}, fit {fit_s:.0f}s, enc {rec['encode_chunks_per_s']:.0f}/s", flush=True)  # fmt: skip
    return rec


def run_omnisat_grid(
    data: dict, quick: bool, steps: int, only: set[str] | None = None, grid: list | None = None
) -> list[dict]:
    out = []
    grid = grid if grid is not None else omnisat_grid(quick, steps, data["T"])
    labels = {label for label, _ in grid}
    for label, cfg in grid:
        if only is not None and label not in only:
            continue
        without_grip = " ".join(w for w in label.split() if not w.startswith("grip-"))
        if "gripper" not in data["layout"].groups and without_grip != label and without_grip in labels:
            continue  # no gripper: the same tokenizer as the grid's entry without the gripper setting
        try:
            tok, fit_s = fit_omnisat(data, cfg, stride10=label.endswith("stride10-fit"))
        except ValueError as e:  # e.g. an alphabet larger than the BPE vocab
            print(f"  {label}: not fitted ({e})", flush=True)
            continue
        out.append(omnisat_record(data, label, cfg, tok, fit_s))
    return out


THROUGHPUT_ROUNDS, THROUGHPUT_REPEATS = 4, 3  # rounds over the three modes in turn, batches per mode per round


def throughput_run(data: dict) -> list[dict]:
    """Encode/decode rates of FAST and OmniSAT back to back in one process, in the user's default environment
    (torch's and OpenBLAS's default thread counts: run it alone, ``--sweeps throughput``, which leaves torch's
    threads as they are).

    Every OmniSAT tokenizer gets three rows: as shipped (the tokenizer limits BLAS to one thread inside encode /
    decode, ``omnisat_train.tokenizer.threads``), ``[limit off]`` (that limit disabled: the environment's BLAS
    threads, what earlier versions did) and ``[1 BLAS thread env]`` (the whole measurement under
    ``threadpool_limits(1, "blas")``, like ``OPENBLAS_NUM_THREADS=1``). The ids of the three are asserted equal.
    The modes take turns (``THROUGHPUT_ROUNDS`` rounds of ``THROUGHPUT_REPEATS`` batches each; a row is its best
    batch and the median of its rounds' medians): measured one after the other, whichever came first ran next to
    the fit's still-spinning threads, and identical configs differed by up to 1.4x (round 5).
    OmniSAT is fitted briefly (50 steps): the rates depend on the configuration and on the token counts, which
    the short fit gets close to (the records carry their own tokens and MAE)."""
    from threadpoolctl import threadpool_limits

    from benchmarks.tokenizers.data import throughput_batch
    from benchmarks.tokenizers.measure import rates
    from omnisat_train.tokenizer import threads
    from omnisat_train.tokenizer.config import OmniSATConfig, preset

    out = []
    for label, kind, cfg in baseline_grid(False, data["T"]):
        if label in ("FAST s10 v2048", "FAST-dofmajor s10 v2048"):
            tok = fit_baseline(kind, data["name"], data["train_chunks"], data["layout"], cfg)
            rec = measure(data, f"{label} (throughput run)", cfg, tok, 0.0)
            out.append({**rec, **rates(data, tok, repeats=THROUGHPUT_ROUNDS * THROUGHPUT_REPEATS)})
    fast = _omnisat_fit_settings(50)
    batch = throughput_batch(data)
    modes = {"": nullcontext, " [limit off]": threads.limit_off,
             " [1 BLAS thread env]": lambda: threadpool_limits(1, "blas")}  # fmt: skip
    for label, cfg in [("OmniSAT default", OmniSATConfig(**fast)), ("OmniSAT paper", preset("paper", **fast)),
                       ("OmniSAT N20 L8", OmniSATConfig(num_ctrl=20, residual_tol=None, **fast))]:  # fmt: skip
        tok, fit_s = fit_omnisat(data, cfg)
        rec = omnisat_record(data, f"{label} (throughput run)", cfg, tok, fit_s)
        ids = tok.encode(batch, data["name"])
        rounds: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
        for _ in range(THROUGHPUT_ROUNDS):
            for mode, limit in modes.items():
                with limit():
                    rounds[mode].append(rates(data, tok, omnisat=True, repeats=THROUGHPUT_REPEATS))
                    assert tok.encode(batch, data["name"]) == ids, f"ids differ{mode}"
        for mode, rs in rounds.items():
            merged = {k: (max if k.endswith("_per_s") else np.median)([r[k] for r in rs]) for k in rs[0]}
            out.append({**rec, "method": rec["method"] + mode, **{k: float(v) for k, v in merged.items()}})
    for r in out:
        print(
            f"  {r['method']}: encode {r['encode_chunks_per_s']:.0f}/s, decode {r['decode_chunks_per_s']:.0f}/s"
        )
    return out


#: Chunk lengths a tokenizer fitted at the dataset's T encodes in the consistency sweep (each decoded at its length).
CONSISTENCY_STEPS = (5, 10, 20, 25)


def consistency_run(data: dict, root: Any, steps: int) -> list[dict]:
    """The consistency encoding, measured: the default fitted at the dataset's T encodes held-out chunks of
    :data:`CONSISTENCY_STEPS` steps (each decoded at its own length), and every other step of a held-out
    ``2T - 1``-step window (decoded at ``2T - 1``: the steps between the fitted ones are new to it). Next to it the
    same configuration with the uniform knots of round 6 and earlier (``knots="uniform"``)."""
    import dataclasses

    from benchmarks.tokenizers.data import load_split
    from benchmarks.tokenizers.measure import _errors
    from omnisat_train.tokenizer.config import OmniSATConfig

    T, name = data["T"], data["name"]
    test, long = data["test_chunks"], load_split(name, root, horizon=2 * T - 1)["test_chunks"]
    cases = [(f"{k} of {T} steps", test[:, :k], test[:, :k], k) for k in CONSISTENCY_STEPS if k < T]
    cases.append((f"{T} steps decoded at {2 * T - 1}", long[:, ::2], long, 2 * T - 1))
    cfg = OmniSATConfig(**_omnisat_fit_settings(steps))
    out = []
    for label, c in (("OmniSAT default", cfg), ("OmniSAT default knots-uniform", dataclasses.replace(cfg, knots="uniform"))):
        tok, fit_s = fit_omnisat(data, c)
        rows = []
        for case, x, truth, h in cases:
            ids = tok.encode_report(x, embodiment=name).ids
            err = _errors(data, truth, tok.decode(ids, h, embodiment=name))
            rows.append({"case": case, "encoded_steps": int(x.shape[1]), "decoded_steps": h, "chunks": len(ids),
                         "tokens_mean": float(np.mean([len(i) for i in ids])), "mae_norm": err["mae_norm"],
                         "max_err": err["max_err"]})  # fmt: skip
            print(f"  {label} [{case}]: {rows[-1]['tokens_mean']:.1f} tok, MAE {err['mae_norm']:.3g}", flush=True)
        out.append({"dataset": name, "method": f"{label} (consistency)", "kind": "consistency", "horizon": T,
                    "split": data["split"], "config": dataclasses.asdict(c), "fit_s": fit_s, "rows": rows})  # fmt: skip
    return out


def fit_speed(data: dict) -> dict:
    """Fit the default configuration on 1M sampled chunks (batch 8192) and measure it like every other record."""
    from omnisat_train.tokenizer.config import OmniSATConfig

    cfg = OmniSATConfig(steps=math.ceil(1_000_000 / 8192), batch_size=8192)
    tok, fit_s = fit_omnisat(data, cfg)  # the full fit: k-means init, EMA steps, BPE, the fit report
    rec = omnisat_record(data, "OmniSAT default fit-1M", cfg, tok, fit_s)
    rec["fit_chunks"] = cfg.steps * cfg.batch_size
    return rec
