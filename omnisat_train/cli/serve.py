"""``omnisat-train serve CHECKPOINT``: run the policy server on a saved checkpoint.

A thin wrapper over :func:`omnisat_train.serving.serve` (imported when the command runs: the server's
dependencies are the ``serve`` extra, not needed to fit, pretokenize or evaluate).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from omnisat_train.cli.dataset import CLIError


def add_parser(sub: Any) -> None:
    p = sub.add_parser("serve", help="serve a checkpoint's policy (websocket, msgpack observations -> action chunk)")
    p.add_argument("checkpoint", type=Path, help="run dir (newest checkpoint), checkpoint dir or its pretrained_model/")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.checkpoint.exists():
        raise CLIError(f"{args.checkpoint}: no such checkpoint")
    try:
        from omnisat_train import serving
    except ImportError as e:
        raise CLIError(f"the policy server is not available ({e}); install the serve extra: "
                       "pip install 'omnisat-train[serve]'") from e  # fmt: skip
    print(f"serving {args.checkpoint} on {args.host}:{args.port} (Ctrl-C stops)", flush=True)
    serving.serve(args.checkpoint, host=args.host, port=args.port)
    return 0
