"""``omnisat-train sim demos|build``: Meta-World expert demonstrations and the training data made from them.

    omnisat-train sim demos --tasks reach-v3,push-v3 --episodes 100 --out demos/      a LeRobot v3.0 dataset
    omnisat-train sim build --out runs/metaworld --tokenizer omnisat                  demos + VQ + tokenizer + shards

``build`` prints the training command; after training, ``omnisat-train eval RUN --mode sim`` measures success.
Needs the ``sim`` extra (``pip install 'omnisat-train[sim]'``).
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
from pathlib import Path
from typing import Any

from omnisat_train.cli.dataset import CLIError
from omnisat_train.sim.metaworld import EXPERT_AIMS
from omnisat_train.sim.pipeline import SimDataConfig


def add_parser(sub: Any) -> None:
    p = sub.add_parser("sim", help="Meta-World demonstrations and training data", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    actions = p.add_subparsers(dest="sim_action", required=True)
    d = actions.add_parser("demos", help="record expert demonstrations as a LeRobot dataset")
    d.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    d.add_argument("--no-frames", action="store_true",
                   help="record the state and actions only (for state-only runs: ~10x faster, no video)")
    d.set_defaults(func=demos)
    b = actions.add_parser("build", help="demos -> fitted VQ model -> action tokenizer -> shards")
    b.add_argument("--out", type=Path, default=Path("runs/metaworld"), help="work folder (reused: steps cached)")
    b.add_argument("--tokenizer", default="omnisat", help="omnisat | omnisat_paper | omnisat_place | fast | beast | binning")
    b.add_argument("--no-images", action="store_true", help="state-only observations")
    b.add_argument("--state-bins", type=int, default=256, help="bins per state dimension (0: no state input)")
    b.add_argument("--state-digits", action="store_true",
                   help="write the state as digits (pi0-FAST's way) instead of one <|state NNNN|> token per dimension")
    b.set_defaults(func=build)
    for q in (d, b):
        q.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3", help="Meta-World tasks, comma-separated")
        q.add_argument("--episodes", type=int, default=200, help="successful expert episodes per task")
        q.add_argument("--action-noise", type=float, default=0.0, help="DART noise on the executed expert action")
        q.add_argument("--tail-steps", type=int, default=16,
                       help="expert steps recorded after each success (at least the 16-step training chunk)")
        q.add_argument("--workers", type=int, default=None,
                       help="processes recording the demonstrations (default: the CPUs, at most 8; same data for any)")
        q.add_argument("--expert-aim", default=SimDataConfig.expert_aim, choices=EXPERT_AIMS,
                       help="where the experts steer on reach: the hand (Meta-World's experts) or the fingertips, "
                       "where success is measured")  # fmt: skip


def _need_sim() -> None:
    if importlib.util.find_spec("metaworld") is None:
        raise CLIError("the simulator is not installed: pip install 'omnisat-train[sim]'")


def demos(args: argparse.Namespace) -> int:
    _need_sim()
    from omnisat_train.sim.demos import default_workers, record_demos

    report = record_demos(args.tasks.split(","), args.episodes, args.out, action_noise=args.action_noise,
                          tail_steps=args.tail_steps, expert_aim=args.expert_aim,
                          frames=not args.no_frames, workers=args.workers or default_workers())  # fmt: skip
    for task, r in report.tasks.items():
        print(f"  {task}: {r['kept']} episodes ({r['dropped']} failed expert runs dropped), {r['mean_steps']:.0f} steps")
    print(f"wrote {args.out} (LeRobot v3.0, {report.seconds:.0f} s)")
    print("next: " + shlex.join(["omnisat-train", "tokenizer", "fit", str(args.out), "--out", "tokenizer/"]))
    return 0


def build(args: argparse.Namespace) -> int:
    _need_sim()
    from omnisat_train.sim.demos import default_workers
    from omnisat_train.sim.pipeline import build_sim_data

    cfg = SimDataConfig(tasks=tuple(args.tasks.split(",")), episodes_per_task=args.episodes,
                        action_noise=args.action_noise, use_images=not args.no_images, state_bins=args.state_bins,
                        state_tokens=not args.state_digits, tail_steps=args.tail_steps,
                        expert_aim=args.expert_aim)  # fmt: skip
    a = build_sim_data(args.out, cfg, tokenizer=args.tokenizer, demo_workers=args.workers or default_workers())
    print(f"wrote {a.shard_dir} ({a.info['episodes']} episodes, {a.info['steps']} steps)")
    cmd = ["accelerate", "launch", "recipes/emu3_finetune.py", "--config", "metaworld_cpu",
           "--data.shard_dir", str(a.shard_dir), "--data.mixture", str(a.mixture),
           "--action_tokenizer.path", str(a.action_tokenizer), "--model.tokenizer_path", str(a.text_tokenizer),
           "--output_dir", str(args.out / "runs")]  # fmt: skip
    if not cfg.state_token_bins:
        cmd += ["--data.state_jitter", "0"]  # the recipe jitters state tokens; digits (or no state) have none
    print("next: " + shlex.join(cmd))
    print("then: " + shlex.join(["omnisat-train", "eval", str(args.out / "runs" / "metaworld_cpu"), "--mode", "sim",
                                 "--tasks", args.tasks]))  # fmt: skip
    return 0
