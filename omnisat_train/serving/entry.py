"""Starting a server: :func:`serve` (a policy or a checkpoint path) and :func:`serve_main` (argv, for the CLI).

    omnisat-train serve runs/cpu_smoke --port 8000          # the CLI's subcommand calls serve_main(argv)
    python -m omnisat_train.serving runs/cpu_smoke --port 0 # the same; port 0 picks a free one

Once listening it prints one line, ``serving <checkpoint> on ws://HOST:PORT``, to stdout (flushed), so a parent
process that asked for port 0 learns the port.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Callable, Sequence

from omnisat_train.policy import Policy
from omnisat_train.serving.server import PolicyServer, ServerConfig

READY_PREFIX = "serving "


def serve(
    policy: Policy | str | os.PathLike,
    host: str = "127.0.0.1",
    port: int = 8000,
    *,
    device: str = "cpu",
    structured: bool = True,
    max_connections: int = 16,
    request_timeout_s: float = 60.0,
    max_batch: int = 8,
    threads: int | None = None,
    on_ready: Callable[[int], None] | None = None,
) -> None:
    """Serve ``policy`` (or the checkpoint at that path, loaded with :meth:`Policy.from_pretrained`) until
    SIGINT/SIGTERM. ``on_ready(port)`` is called once listening (default: print the ready line).

    ``threads`` sets torch's intra-op threads: a small model gains nothing from several, and on a busy CPU their
    spin-waiting costs ~10x (the tiny smoke model: 0.5 s per chunk with 1 thread, 6-9 s with 2, on 2 loaded cores).
    """
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    if not isinstance(policy, Policy):
        policy = Policy.from_pretrained(policy, device=device, structured=structured)
    config = ServerConfig(host=host, port=port, max_connections=max_connections,
                          request_timeout_s=request_timeout_s, max_batch=max_batch)  # fmt: skip

    def ready(bound: int) -> None:
        print(f"{READY_PREFIX}{policy.path} on ws://{host}:{bound}", flush=True)

    PolicyServer(policy, config).run(on_ready or ready)


def build_parser(prog: str = "omnisat-train serve") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="Serve a trained checkpoint over websocket (msgpack + numpy)."
    )
    p.add_argument(
        "checkpoint",
        help="run directory (newest checkpoint), <run>/checkpoints/<step> or its pretrained_model/",
    )
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    p.add_argument("--port", type=int, default=8000, help="port; 0 picks a free one (printed when ready)")
    p.add_argument("--device", default="cpu", help="torch device of the model and the VQ encoder")
    p.add_argument("--unstructured", action="store_true", help="decode without the packet grammar")
    p.add_argument("--max-connections", type=int, default=16, help="clients at once; more get HTTP 503")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds a request may wait for its reply")
    p.add_argument(
        "--max-batch", type=int, default=8, help="requests run together in one micro-batch at most"
    )
    p.add_argument(
        "--threads", type=int, help="torch intra-op threads (default: torch's; 1 suits small models)"
    )
    p.add_argument("--log-level", default="INFO")
    return p


def serve_main(argv: Sequence[str] | None = None, prog: str = "omnisat-train serve") -> int:
    """Parse ``argv`` and serve until interrupted; returns the exit status."""
    a = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(a.checkpoint, a.host, a.port, device=a.device, structured=not a.unstructured, threads=a.threads,
          max_connections=a.max_connections, request_timeout_s=a.timeout, max_batch=a.max_batch)  # fmt: skip
    return 0
