"""The policy over a websocket: :func:`serve` / :func:`serve_main` (server), :class:`PolicyClient` (robot side)."""

from omnisat_train.serving.client import PolicyClient, PolicyRequestError
from omnisat_train.serving.entry import serve, serve_main
from omnisat_train.serving.server import PolicyServer, ServerConfig

__all__ = ["PolicyClient", "PolicyRequestError", "PolicyServer", "ServerConfig", "serve", "serve_main"]
