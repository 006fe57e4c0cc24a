"""The robot side: a synchronous client of :mod:`omnisat_train.serving.server`.

    with PolicyClient("127.0.0.1", 8000) as client:
        client.metadata["embodiments"]["robot"]          # views, image_size, horizon, action_dim, state_dim
        reply = client.infer({"embodiment": "robot", "instruction": "...", "images": {"image_0": frame}})
        reply["actions"]                                 # float32 [T, D]

A request the server refuses raises :class:`PolicyRequestError` with the server's message (the connection stays
usable). A dropped connection is reopened once per call; a server that is gone raises :class:`ConnectionError`
naming the address. One client is one connection: use one per thread.
"""

from __future__ import annotations

from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.sync.client import ClientConnection, connect

from omnisat_train.serving.msgpack_numpy import packb, unpackb


class PolicyRequestError(ValueError):
    """The server answered a request with ``{"error": ...}`` (a bad observation, a timeout, a failure)."""


class PolicyClient:
    """A connection to a policy server (see the module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, *, timeout_s: float = 60.0,
                 connect_timeout_s: float = 10.0, max_message_bytes: int = 16 * 2**20) -> None:  # fmt: skip
        self.uri = f"ws://{host}:{port}"
        self.timeout_s, self.connect_timeout_s, self.max_message_bytes = (
            timeout_s,
            connect_timeout_s,
            max_message_bytes,
        )
        self._ws: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._connect()

    def _connect(self) -> None:
        try:
            ws = connect(self.uri, open_timeout=self.connect_timeout_s, compression=None,
                         max_size=self.max_message_bytes, proxy=None)  # fmt: skip
        except InvalidStatus as e:
            body = e.response.body.decode(errors="replace").strip()
            status = e.response.status_code
            raise ConnectionError(
                f"policy server {self.uri} refused the connection: HTTP {status} {body}"
            ) from e
        except (OSError, TimeoutError, WebSocketException) as e:
            raise ConnectionError(
                f"policy server {self.uri} is not reachable: {type(e).__name__}: {e}"
            ) from e
        try:
            self.metadata = unpackb(ws.recv(timeout=self.connect_timeout_s))
        except (ConnectionClosed, TimeoutError) as e:
            ws.close()
            raise ConnectionError(f"policy server {self.uri} closed before sending its metadata: {e}") from e
        self._ws = ws

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Send one observation; returns ``{"actions", "valid", "num_tokens", "latency_s", "server_timing", ...}``."""
        message = packb(obs)
        try:
            reply = self._roundtrip(message)
        except (ConnectionClosed, OSError):
            self.close()
            self._connect()  # once: a restarted server is picked up, a gone one raises ConnectionError
            try:
                reply = self._roundtrip(message)
            except (ConnectionClosed, OSError) as e:
                self.close()
                raise ConnectionError(f"policy server {self.uri} dropped the connection: {e}") from e
        if not isinstance(reply, dict):
            raise PolicyRequestError(f"policy server {self.uri} sent a {type(reply).__name__}, not a dict")
        if "error" in reply:
            raise PolicyRequestError(reply["error"])
        return reply

    def _roundtrip(self, message: bytes) -> Any:
        if self._ws is None:
            self._connect()
        assert self._ws is not None
        self._ws.send(message)
        try:
            return unpackb(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError as e:
            self.close()  # the late reply would answer the next request: this connection is done
            raise PolicyRequestError(f"no reply from {self.uri} within {self.timeout_s} s") from e

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
