"""``omnisat-train serve CHECKPOINT [--host H --port P ...]``: run the policy server on a saved checkpoint.

The arguments go to :func:`omnisat_train.serving.serve_main` as they are (its ``--help`` lists them: host, port,
device, batching, timeouts), so the server's options are defined in one place. ``omnisat_train.serving`` is
imported only when the command runs: its dependencies (websockets, msgpack) are the ``serve`` extra, not needed to
fit, pretokenize or evaluate.
"""

from __future__ import annotations

import argparse
from typing import Any

from omnisat_train.cli.dataset import CLIError


def add_parser(sub: Any) -> None:
    p = sub.add_parser("serve", add_help=False, help="serve a checkpoint's policy over a websocket "
                       "(CHECKPOINT [--host --port ...]; see omnisat-train serve --help)")  # fmt: skip
    p.set_defaults(func=run, passthrough=True)  # every argument goes to serve_main (main() hands them over)


def run(args: argparse.Namespace) -> int:
    try:
        from omnisat_train.serving import serve_main
    except ImportError as e:
        raise CLIError(f"the policy server is not available ({e}); install the serve extra: "
                       "pip install 'omnisat-train[serve]'") from e  # fmt: skip
    return int(serve_main(args.passthrough_argv, prog="omnisat-train serve") or 0)
