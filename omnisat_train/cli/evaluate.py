"""``omnisat-train eval CHECKPOINT``: evaluate a saved checkpoint, no training.

``--mode sim`` runs the policy in closed loop in Meta-World (:mod:`omnisat_train.sim.closed_loop`).

Offline mode (the default): the held-back episodes of a pretokenized dataset -- the same split training held back
(stable hash of the episode id, ``--holdout-episodes`` per embodiment; the run's own setting by default) -- through
:mod:`omnisat_train.training.evaluate`: teacher-forced loss and accuracy, then every keyframe's packet generated,
decoded and compared with the true chunk in original units (``eval/mae/<emb>``, ``eval/invalid_frac/<emb>``).
Each mode is one function of :data:`MODES`; a closed-loop simulator mode is one more entry.
"""

from __future__ import annotations

import argparse
import json
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omnisat_train.atomic import atomic_write_json
from omnisat_train.cli.dataset import CLIError

MANIFEST = "omnisat_checkpoint.json"
PRETRAINED_MODEL = "pretrained_model"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("eval", help="evaluate a saved checkpoint on held-back episodes (no training)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("checkpoint", type=Path, help="run dir (newest checkpoint), checkpoint dir or its pretrained_model/")
    p.add_argument("--mode", default="offline", choices=sorted(MODES), help="what to evaluate (default offline)")
    p.add_argument("--shard-dir", help="pretokenized shards (default: the run's data.shard_dir)")
    p.add_argument("--mixture", help="mixture table (default: the run's data.mixture)")
    p.add_argument("--holdout-episodes", type=int, help="held-back episodes per embodiment (default: the run's)")
    p.add_argument("--horizon", type=int, help="action steps compared per chunk (default: the whole chunk)")
    p.add_argument("--structured", action=argparse.BooleanOptionalAction, default=True,
                   help="decode under the packet grammar, as a deployed policy does (default on)")
    p.add_argument("--device", default="cpu")
    sim = p.add_argument_group("--mode sim (closed loop in Meta-World)")
    sim.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3", help="Meta-World tasks, comma-separated")
    sim.add_argument("--episodes", type=int, default=50, help="seeded evaluation episodes per task")
    sim.add_argument("--execute-steps", type=int, help="actions run per predicted chunk (default: half the chunk)")
    sim.add_argument("--max-steps", type=int, default=200, help="step limit per episode")
    sim.add_argument("--embodiment", help="the policy's embodiment to act as (default: its first)")
    sim.add_argument("--videos", type=Path, help="GIF folder (default: <checkpoint>/closed_loop_videos)")
    p.add_argument("--out", type=Path, help="write the metrics json here (default: <pretrained_model>/../eval.json)")
    p.set_defaults(func=run)


def pretrained_dir(path: Path) -> Path:
    """``pretrained_model/`` of a run directory (its newest checkpoint), a checkpoint directory, or itself."""
    from omnisat_train.training.checkpoint import find_latest_checkpoint

    if not path.exists():
        raise CLIError(f"{path}: no such checkpoint")
    for cand in (path, path / PRETRAINED_MODEL):
        if (cand / MANIFEST).is_file():
            return cand
    latest = find_latest_checkpoint(path)
    if latest is not None and (latest / PRETRAINED_MODEL / MANIFEST).is_file():
        return latest / PRETRAINED_MODEL
    raise CLIError(f"{path}: not a run directory, a checkpoint directory or a pretrained_model/ (no {MANIFEST})")


def _episode_bar(total: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="eval (decoded actions)", unit="episode", dynamic_ncols=True)


def offline_metrics(args: argparse.Namespace, root: Path) -> dict[str, float]:
    """Teacher-forced and decoded-action metrics of the checkpoint in ``root`` on the held-back episodes."""
    import torch
    from transformers import AutoTokenizer, Emu3ForCausalLM

    from omnisat_train.core.packing import PackingCollator
    from omnisat_train.core.sequence import SampleBuilder, SampleConfig
    from omnisat_train.core.vision import ImageLayout
    from omnisat_train.core.vocab import ActionVocab
    from omnisat_train.data.mixing import SourceIndex
    from omnisat_train.tokenizer.registry import load_action_tokenizer
    from omnisat_train.training import data as rundata
    from omnisat_train.training.config import load_config_json
    from omnisat_train.training.evaluate import decoded_action_metrics, teacher_forced_metrics

    cfg = load_config_json(root / "train_config.json")
    shard_dir = args.shard_dir or cfg.data.shard_dir
    mixture = args.mixture or cfg.data.mixture
    if not Path(shard_dir).is_dir():
        raise CLIError(f"--shard-dir {shard_dir}: no such directory")
    action = load_action_tokenizer(root / "action_tokenizer")
    data = rundata.prepare_data(shard_dir=shard_dir, mixture=mixture, action_tokenizer=action,
                                text_tokenizer_path=root / "text_tokenizer")  # fmt: skip
    sources = [SourceIndex(s, data.data_root) for s in data.mixture.sources]
    per = cfg.eval.holdout_episodes if args.holdout_episodes is None else args.holdout_episodes
    held = rundata.split_holdout(sources, per)
    if not held:
        raise CLIError(f"no held-back episode (holdout {per} per embodiment); pass --holdout-episodes N")
    episodes = rundata.load_episodes(sources, held)
    device = torch.device(args.device)
    model = Emu3ForCausalLM.from_pretrained(root, attn_implementation=cfg.model.attn_implementation).to(device).eval()
    text = AutoTokenizer.from_pretrained(root / "text_tokenizer")
    vocab = ActionVocab.from_pretrained(root, action_tokenizer=action, model=model)
    builder = SampleBuilder(vocab, ImageLayout.from_tokenizer(text, data.codebook_size),
                            SampleConfig(max_length=cfg.data.seq_len, bos_id=text.bos_token_id,
                                         max_frames=cfg.data.max_frames, targets=cfg.loss.sample_targets()))  # fmt: skip
    collate = PackingCollator(cfg.data.seq_len, text.pad_token_id, attn_implementation=cfg.model.attn_implementation,
                              mask_dtype=model.dtype)  # fmt: skip
    metrics = teacher_forced_metrics(model, episodes, builder=builder, collate=collate, seq_len=cfg.data.seq_len,
                                     rows_per_batch=cfg.train.micro_batch_size, loss_config=cfg.loss, device=device)
    # Decoded actions one episode at a time (a progress bar with ETA); the per-episode means are combined
    # weighted by their chunk counts, which gives exactly the all-episodes mean.
    sums: dict[str, list[float]] = {}
    with _episode_bar(len(episodes)) as bar:
        for ep in episodes:
            m = decoded_action_metrics(model, [ep], builder=builder, vocab=vocab, action_tokenizer=action,
                                       horizon=args.horizon, plot_episodes=0, structured=args.structured).metrics
            emb = ep.embodiment
            n = m.get(f"eval/chunks/{emb}", 0.0)
            if n:
                s = sums.setdefault(emb, [0.0, 0.0, 0.0])
                s[0] += m[f"eval/mae/{emb}"] * n
                s[1] += m[f"eval/invalid_frac/{emb}"] * n
                s[2] += n
            bar.update(1)
    for emb, (mae, invalid, n) in sums.items():
        metrics.update({f"eval/mae/{emb}": mae / n, f"eval/invalid_frac/{emb}": invalid / n, f"eval/chunks/{emb}": n})
    metrics["eval/episodes"] = float(len(episodes))
    return metrics


def sim_metrics(args: argparse.Namespace, root: Path) -> dict[str, float]:
    """Closed loop in Meta-World (the ``sim`` extra): ``eval/success/<task>`` over ``--episodes`` unseen seeded
    layouts per task, chunks executed ``--execute-steps`` at a time, GIFs of the first episodes."""
    import importlib.util

    if importlib.util.find_spec("metaworld") is None:
        raise CLIError("--mode sim needs the simulator: pip install 'omnisat-train[sim]'")
    from omnisat_train.policy import Policy
    from omnisat_train.sim.closed_loop import ClosedLoopConfig, evaluate_closed_loop

    policy = Policy.from_pretrained(root, device=args.device, structured=args.structured)
    embodiment = args.embodiment or next(iter(policy.embodiments))
    io = policy.embodiments[embodiment]
    cfg = ClosedLoopConfig(tasks=tuple(args.tasks.split(",")), episodes=args.episodes,
                           execute_steps=args.execute_steps or max(1, io.horizon // 2), max_steps=args.max_steps,
                           image_size=io.image_size[0] if io.image_size else 64)  # fmt: skip
    videos = args.videos or root.parent / "closed_loop_videos"
    report = evaluate_closed_loop(policy, cfg, embodiment=embodiment, video_dir=videos)
    metrics = report.metrics()
    for name, r in report.tasks.items():
        metrics[f"eval/tokens_per_chunk/{name}"] = r.tokens_per_chunk
        metrics[f"eval/invalid_frac/{name}"] = r.invalid_frac
        metrics[f"eval/control_hz/{name}"] = r.control_hz
    print(f"videos: {videos}")
    return metrics


#: Evaluation modes: ``name -> fn(args, pretrained_dir) -> metrics``.
MODES: dict[str, Callable[[argparse.Namespace, Path], dict[str, float]]] = {
    "offline": offline_metrics,
    "sim": sim_metrics,
}


def run(args: argparse.Namespace) -> int:
    root = pretrained_dir(args.checkpoint)
    manifest = json.loads((root / MANIFEST).read_text())
    metrics = MODES[args.mode](args, root)
    out = args.out or root.parent / f"eval_{args.mode}.json"
    atomic_write_json(out, {"checkpoint": str(root), "step": manifest.get("step"), "mode": args.mode,
                            "structured": args.structured, "metrics": metrics})  # fmt: skip
    width = max(map(len, metrics), default=0)
    for k in sorted(metrics):
        print(f"  {k:<{width}}  {metrics[k]:.5g}")
    print(f"wrote {out} (step {manifest.get('step')}, {args.mode})")
    print("next: " + shlex.join(["omnisat-train", "serve", str(root)]))
    return 0
