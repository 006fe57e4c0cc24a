"""Pretokenize episodes into webdataset shards (one shard set per embodiment); resumable, multi-process.

    # the CPU smoke dataset from the bundled real episodes (fits its own small tokenizers; single process)
    python recipes/pretokenize.py --smoke runs/smoke_data

    # a real dataset, split over 8 GPUs; re-run the same command to resume after a crash
    accelerate launch --num_processes 8 recipes/pretokenize.py --specs my_embodiments.yaml --out /data/shards \
        --action-tokenizer omnisat-tok/ --text-tokenizer emu3-tokenizer/ --vqvae emu3-vq/

Outputs per embodiment: ``shard-*.tar`` + journal ``shard-*.json`` (the shard index: keys, token counts, a CRC-32
per member that every read verifies), ``meta.json`` (with the VQ codebook, action and text vocab sizes the reader
range-checks and training takes its visual codebook from), ``norm_stats.json``, ``report.json`` (skipped episodes
and why). See ``omnisat_train/data/pretokenize.py``.
"""

import argparse
import logging
from pathlib import Path

from omnisat_train.data.pretokenize import run_pretokenize
from omnisat_train.smoke.build import build_smoke_shards


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--smoke", type=Path, metavar="OUT", help="build the bundled smoke dataset into OUT and exit"
    )
    p.add_argument("--specs", type=Path, help="embodiment spec YAML")
    p.add_argument("--out", type=Path, help="output root (one folder per embodiment)")
    p.add_argument("--action-tokenizer", type=Path, help="OmniSATTokenizer.save_pretrained directory")
    p.add_argument("--text-tokenizer", type=Path, help="Hugging Face tokenizer directory")
    p.add_argument("--vqvae", type=Path, help="Emu3VQVAE directory (needed when a spec has camera views)")
    p.add_argument("--embodiments", nargs="+", help="only these embodiments of the spec file")
    p.add_argument("--episodes-per-shard", type=int, default=64)
    p.add_argument("--vq-batch-size", type=int, default=64, help="images per VQ forward")
    p.add_argument("--device", help="VQ device (default: this process's GPU, else CPU)")
    p.add_argument(
        "--no-actions", action="store_true", help="do not store the raw action chunks (MAE ground truth)"
    )
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.smoke:
        print(build_smoke_shards(a.smoke, progress=True).to_dict())
        return
    missing = [f"--{k.replace('_', '-')}" for k in ("specs", "out", "action_tokenizer", "text_tokenizer")
               if getattr(a, k) is None]  # fmt: skip
    if missing:
        p.error(f"missing {' '.join(missing)} (or use --smoke OUT)")
    metas = run_pretokenize(
        a.specs, a.out, action_tokenizer=a.action_tokenizer, text_tokenizer=a.text_tokenizer, vqvae=a.vqvae,
        embodiments=a.embodiments, episodes_per_shard=a.episodes_per_shard, vq_batch_size=a.vq_batch_size,
        device=a.device, store_actions=not a.no_actions,
    )  # fmt: skip
    for name, meta in metas.items():
        print(f"{name}: {meta['counts']}")


if __name__ == "__main__":
    main()
