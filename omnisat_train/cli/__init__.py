"""``omnisat-train``: the workflow from a dataset to a served policy, one subcommand per module.

    omnisat-train tokenizer fit DATASET --out TOK          fit an action tokenizer (fit|encode|decode|inspect|demo)
    omnisat-train pretokenize DATASET --tokenizer TOK --out SHARDS     shards + mixture.yaml for training
    accelerate launch recipes/emu3_finetune.py ...          train (the command pretokenize prints)
    omnisat-train eval CHECKPOINT --shard-dir SHARDS        decoded-action error on held-back episodes
    omnisat-train serve CHECKPOINT                          a policy server
    omnisat-train push DIR REPO_ID                          upload a tokenizer or checkpoint to the Hub
    omnisat-train sim demos|build                           Meta-World demonstrations -> training shards
    omnisat-train eval RUN --mode sim                       closed-loop success in Meta-World

Every step prints what it wrote and the next command. Bad input (a missing path, a dataset whose format cannot be
detected, a malformed file) is one line on stderr and exit status 2, not a traceback.
"""

from __future__ import annotations

import argparse
import sys

from omnisat_train.cli.dataset import CLIError, chunk_episodes, load_npz_episodes, parse_layout

__all__ = ["CLIError", "chunk_episodes", "load_npz_episodes", "main", "parse_layout"]

#: Errors that mean "the input is wrong" (the library's errors name the file and what is wrong with it).
USER_ERRORS = (CLIError, FileNotFoundError, NotADirectoryError, ValueError, KeyError)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (each module adds its own and sets ``func``)."""
    from omnisat_train.cli import evaluate, hub, pretokenize, serve, sim, tokenizer

    p = argparse.ArgumentParser(prog="omnisat-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = p.add_subparsers(dest="area", required=True)
    for module in (tokenizer, pretokenize, evaluate, serve, hub, sim):
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """The console script; returns the exit status (2 for bad input, with a one-line message)."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if getattr(args, "passthrough", False):  # a subcommand whose own parser lives elsewhere (serve)
        args.passthrough_argv = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"omnisat-train {args.area}: error: {msg}", file=sys.stderr)
        return 2
