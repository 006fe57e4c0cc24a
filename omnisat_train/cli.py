"""``omnisat-train tokenizer fit|encode|decode|inspect|demo`` over ``.npz`` episode files.

The ``.npz`` layout is the one of the bundled data: per-step arrays of all episodes concatenated along axis 0,
plus ``episode_ends`` (exclusive end index of each episode). ``fit`` and ``demo`` fit OmniSAT; ``encode``,
``decode`` and ``inspect`` read a saved action tokenizer of any kind (OmniSAT or a baseline).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from omnisat_train.atomic import atomic_write_json
from omnisat_train.smoke import DATA_DIR
from omnisat_train.tokenizer.baselines.multi import PerEmbodimentTokenizer
from omnisat_train.tokenizer.config import PRESETS, preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer
from omnisat_train.tokenizer.registry import load_action_tokenizer, saved_kind

DEMO_NPZ = DATA_DIR / "robosuite_panda" / "panda_osc_pose.npz"


def parse_layout(spec: str, dim: int) -> ActionLayout:
    """``single_arm`` or ``"position=0,1,2;rotation=3,4,5;gripper=6;fingers=7-12;ignored=13"``."""
    if spec == "single_arm":
        return ActionLayout.single_arm(dim)
    groups: dict[str, tuple[int, ...]] = {}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        name, _, idx = part.partition("=")
        values: list[int] = []
        for tok in filter(None, idx.split(",")):
            lo, _, hi = tok.partition("-")
            values.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
        groups[name.strip()] = tuple(values)
    std = {k: groups.pop(k) for k in ("position", "rotation", "gripper", "ignored") if k in groups}
    return ActionLayout(dim=dim, extra=groups, **std)


def load_npz_episodes(path: str | Path, key: str = "action", layout: str = "single_arm") -> list[np.ndarray]:
    """The action arrays of every episode of an ``.npz`` file (read and validated by the episode reader)."""
    from omnisat_train.episodes.npz import read_npz

    with np.load(path) as arrays:  # the action width decides the layout; the reader checks the rest
        if key not in arrays:
            raise ValueError(f"{path}: no array {key!r} (has {sorted(arrays.keys())})")
        dim = int(np.prod(arrays[key].shape[1:]))
    episodes = read_npz(path, embodiment="cli", layout=parse_layout(layout, dim), action_keys=key)
    return [ep.actions.astype(np.float32) for ep in episodes]


def chunk_episodes(episodes: list[np.ndarray], t: int, stride: int) -> np.ndarray:
    chunks = [e[s : s + t] for e in episodes for s in range(0, len(e) - t + 1, stride)]
    if not chunks:
        raise ValueError(f"no episode has {t} steps")
    return np.stack(chunks)


def _fit(args: argparse.Namespace) -> OmniSATTokenizer:
    episodes = load_npz_episodes(args.npz, args.key, args.layout)
    layout = parse_layout(args.layout, episodes[0].shape[1])
    given = (("steps", args.steps), ("chunk_len", args.chunk_len), ("batch_size", args.batch_size))
    overrides = {k: v for k, v in given if v is not None}
    cfg = preset(args.preset, **overrides)
    tok = OmniSATTokenizer.fit(episodes, layout, cfg, embodiment=args.embodiment)
    tok.save_pretrained(args.out)
    return tok


def _print_report(tok: OmniSATTokenizer) -> None:
    rep = tok.fit_report
    print(
        f"fit: {rep['fit_seconds']} s, {rep['steps']} steps, vocab {tok.vocab_size}, hash {tok.content_hash[:12]}"
    )
    for name, e in rep["embodiments"].items():
        print(
            f"[{name}] {e['train_episodes']} train / {e['val_episodes']} held-out episodes; "
            f"{100 * e['train_outside_fraction']:.1f}% of train values outside [-1, 1] (not clipped)"
        )
        for split in ("train", "val"):
            if split in e:
                r = e[split]
                print(
                    f"  {split:5s} chunks={r['chunks']:5d}  codes/chunk={r['codes_per_chunk']}  "
                    f"tokens/chunk={r['tokens_mean']:.1f} (p99 {r['tokens_p99']:.0f})  values/token={r['values_per_token']:.2f}  "
                    f"MAE norm={r['mae_norm']:.4f} (spline fit alone {r['fit_mae_norm']:.4f})  MAE orig={r['mae_orig']:.5f}"
                )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="omnisat-train")
    sub = p.add_subparsers(dest="area", required=True)
    tk = sub.add_parser("tokenizer", help="fit / use an action tokenizer").add_subparsers(
        dest="cmd", required=True
    )

    f = tk.add_parser("fit", help="fit on an .npz episode file and save")
    f.add_argument("--npz", required=True)
    f.add_argument("--key", default="action", help="array holding the actions")
    f.add_argument(
        "--layout", default="single_arm", help="'single_arm' or 'position=0,1,2;rotation=3-5;gripper=6'"
    )
    f.add_argument("--embodiment", default="default")
    f.add_argument("--preset", default="default", choices=sorted(PRESETS))
    f.add_argument("--steps", type=int)
    f.add_argument("--chunk-len", type=int)
    f.add_argument("--batch-size", type=int)
    f.add_argument("--out", required=True)

    e = tk.add_parser("encode", help="encode every chunk of an .npz file to a json list of id lists")
    e.add_argument("--tokenizer", required=True)
    e.add_argument("--npz", required=True)
    e.add_argument("--key", default="action")
    e.add_argument("--embodiment")
    e.add_argument("--chunk-len", type=int, default=30)
    e.add_argument("--stride", type=int, default=30)
    e.add_argument("--out", required=True)

    d = tk.add_parser("decode", help="decode a json list of id lists to an .npz of actions")
    d.add_argument("--tokenizer", required=True)
    d.add_argument("--ids", required=True)
    d.add_argument("--horizon", type=int, required=True)
    d.add_argument("--embodiment")
    d.add_argument("--relaxed", action="store_true", help="repair malformed sequences and flag them")
    d.add_argument("--out", required=True)

    i = tk.add_parser("inspect", help="print a tokenizer's summary (json)")
    i.add_argument("--tokenizer", required=True)

    m = tk.add_parser(
        "demo", help="fit on the bundled robosuite Panda teleop data, print MAE and tokens per chunk"
    )
    m.add_argument("--npz", default=str(DEMO_NPZ))
    m.add_argument("--preset", default="default", choices=sorted(PRESETS))
    m.add_argument("--steps", type=int, default=200)
    m.add_argument("--batch-size", type=int, default=2048)
    m.add_argument("--out", default="outputs/omnisat-panda")
    args = p.parse_args(argv)

    if args.cmd == "fit":
        _print_report(_fit(args))
    elif args.cmd == "demo":
        args.key, args.layout, args.embodiment, args.chunk_len = "action", "single_arm", "panda", None
        tok = _fit(args)
        _print_report(tok)
        chunks = chunk_episodes(load_npz_episodes(args.npz), 30, 1)
        big = np.concatenate([chunks] * max(1, 4096 // len(chunks) + 1))[:4096]
        t0 = time.perf_counter()
        ids = tok.encode(big, "panda")
        t1 = time.perf_counter()
        tok.decode(ids, 30, "panda")
        t2 = time.perf_counter()
        print(
            f"throughput (batch 4096, 30x7): encode {4096 / (t1 - t0):,.0f} chunks/s, decode {4096 / (t2 - t1):,.0f} chunks/s"
        )
        print(f"saved to {args.out}")
    elif args.cmd == "encode":
        tok = load_action_tokenizer(args.tokenizer)
        chunks = chunk_episodes(load_npz_episodes(args.npz, args.key), args.chunk_len, args.stride)
        ids = tok.encode(chunks, args.embodiment)
        atomic_write_json(Path(args.out), {"content_hash": tok.content_hash, "horizon": args.chunk_len, "ids": ids},
                          indent=None)  # fmt: skip
        print(f"{len(ids)} chunks, {np.mean([len(r) for r in ids]):.1f} tokens/chunk -> {args.out}")
    elif args.cmd == "decode":
        tok = load_action_tokenizer(args.tokenizer)
        doc = json.loads(Path(args.ids).read_text())
        if doc.get("content_hash") not in (None, tok.content_hash):
            raise SystemExit(
                f"{args.ids} was encoded by a different tokenizer (hash {doc['content_hash'][:12]})"
            )
        res = tok.decode(doc["ids"], args.horizon, args.embodiment, strict=not args.relaxed)
        if args.relaxed:
            np.savez(args.out, actions=res.actions, valid=res.valid)
            print(f"{int((~res.valid).sum())} of {len(res.valid)} sequences repaired")
        else:
            np.savez(args.out, actions=res)
        print(f"-> {args.out}")
    elif args.cmd == "inspect":
        tok = load_action_tokenizer(args.tokenizer)
        if isinstance(tok, OmniSATTokenizer):
            info = tok.inspect()
            info["fit_report"] = {k: v for k, v in info["fit_report"].items() if k != "loss_history"}
        else:  # a baseline: what identifies it (its fitted state is in its files)
            info = {
                "kind": saved_kind(args.tokenizer),
                "content_hash": tok.content_hash,
                "vocab_size": tok.vocab_size,
                "embodiments": tok.embodiments,
            }
            if isinstance(tok, PerEmbodimentTokenizer):
                info["member_kind"] = tok.member_kind
        json.dump(info, sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
