"""A policy behind a websocket: msgpack + numpy requests in, action chunks out (openpi's protocol, our code).

    connect          -> the server sends the policy's metadata (embodiments: views, image size, horizon, action
                        dim, state dim; structured decoding; checkpoint step)
    obs (a dict)     -> {"actions": float32 [T, D], "valid", "num_tokens", "latency_s", "server_timing": {...}}
    a bad request    -> {"error": "..."} (not msgpack, not a dict, a wrong key, shape or dtype); the connection
                        stays open and the server keeps serving
    GET /healthz     -> 200 and a json line (connections, queued requests, threads) on the same port

**One model, micro-batched.** Requests are checked on the event loop (cheap, so a bad one is answered at once),
then queued for one worker thread that owns the model: it takes every request waiting (up to ``max_batch``) and
runs them as one :meth:`~omnisat_train.policy.Policy.infer_batch` (one ``generate`` per embodiment and prompt
length). With one client this is plain serial inference; with N clients waiting together they share a forward.
The event loop never runs the model, so pings and new connections are served while a chunk is generated.

**Nothing leaks.** A request's reply is awaited together with its connection's close: a client that goes away
mid-request has its queued request cancelled (or, when already running, its result dropped) and its handler
ends; the worker is one long-lived thread, never one per request. ``request_timeout_s`` bounds how long a client
waits (a running ``generate`` cannot be interrupted; its result is dropped). Beyond ``max_connections`` a new
client is refused with HTTP 503 before the websocket handshake.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import http
import json
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.asyncio.server import serve as ws_serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from omnisat_train.policy import Policy
from omnisat_train.policy.observation import check_observation
from omnisat_train.serving.msgpack_numpy import CodecError, packb, unpackb

log = logging.getLogger("omnisat_train.serving")

HEALTH_PATH = "/healthz"


@dataclass(frozen=True)
class ServerConfig:
    """Limits of one server."""

    host: str = "127.0.0.1"
    port: int = 8000
    """0 picks a free port (the bound one is passed to ``on_ready`` and logged)."""
    max_connections: int = 16
    """Clients served at once; one more is refused with HTTP 503."""
    request_timeout_s: float = 60.0
    """How long a request may wait for its reply (queue + inference) before the client gets an error."""
    max_batch: int = 8
    """Requests the worker runs in one ``infer_batch`` at most."""
    max_message_bytes: int = 16 * 2**20
    """Largest request accepted (a 4-view 512x512 observation is ~3 MiB)."""

    def __post_init__(self) -> None:
        if self.max_connections < 1 or self.max_batch < 1 or self.request_timeout_s <= 0:
            raise ValueError(
                f"ServerConfig: max_connections, max_batch and request_timeout_s must be positive: {self}"
            )


@dataclass
class _Job:
    obs: dict[str, Any]
    future: concurrent.futures.Future
    queued_at: float


class InferenceWorker:
    """The one thread that runs the model: drains the queue into micro-batches (see the module docstring)."""

    def __init__(self, policy: Policy, max_batch: int) -> None:
        self.policy, self.max_batch = policy, max_batch
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="policy-inference", daemon=True)
        self._thread.start()

    @property
    def pending(self) -> int:
        return self._queue.qsize()

    def submit(self, obs: dict[str, Any]) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._queue.put(_Job(obs, fut, time.perf_counter()))
        return fut

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=60)

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            jobs = [job]
            while len(jobs) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._queue.put(None)  # stop after this batch
                    break
                jobs.append(nxt)
            # Cancelled while queued (the client left or timed out): skipped, never run.
            live = [j for j in jobs if j.future.set_running_or_notify_cancel()]
            if live:
                self._run_batch(live)

    def _run_batch(self, jobs: list[_Job]) -> None:
        start = time.perf_counter()
        try:
            outs = self.policy.infer_batch([j.obs for j in jobs])
        except Exception as e:
            if len(jobs) == 1:
                self._fail(jobs[0], e)
                return
            for j in jobs:  # one bad request must not fail the others: run them one by one
                self._run_one(j)
            return
        infer_ms = (time.perf_counter() - start) * 1e3
        for j, out in zip(jobs, outs, strict=True):
            timing = {"queue_ms": (start - j.queued_at) * 1e3, "infer_ms": infer_ms, "batch_size": len(jobs)}
            j.future.set_result((out, timing))

    def _run_one(self, job: _Job) -> None:
        start = time.perf_counter()
        try:
            out = self.policy.infer(job.obs)
        except Exception as e:
            self._fail(job, e)
            return
        timing = {"queue_ms": (start - job.queued_at) * 1e3, "infer_ms": (time.perf_counter() - start) * 1e3,
                  "batch_size": 1}  # fmt: skip
        job.future.set_result((out, timing))

    @staticmethod
    def _fail(job: _Job, error: Exception) -> None:
        """A ``ValueError`` is the request's fault (e.g. a prompt longer than the model's context): its message goes
        back. Anything else is the server's: logged with its traceback, the client gets a short note."""
        if isinstance(error, ValueError):
            job.future.set_exception(error)
            return
        log.error("inference failed", exc_info=error)
        job.future.set_exception(
            RuntimeError(f"inference failed ({type(error).__name__}); see the server log")
        )


class PolicyServer:
    """The websocket server of one policy (see the module docstring); :meth:`run` blocks until closed."""

    def __init__(self, policy: Policy, config: ServerConfig | None = None) -> None:
        self.policy, self.config = policy, config or ServerConfig()
        self.connections = 0
        self.served = 0
        self._metadata = packb(policy.metadata)
        self._stop: Callable[[], object] | None = None

    # ---- HTTP before the handshake: health, and refusing clients beyond the limit ----------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == HEALTH_PATH:
            body = {"status": "ok", "connections": self.connections, "served": self.served,
                    "pending": self.worker.pending, "threads": threading.active_count()}  # fmt: skip
            return connection.respond(http.HTTPStatus.OK, json.dumps(body) + "\n")
        if self.connections >= self.config.max_connections:
            log.warning("refusing a client: %d connections (max_connections)", self.connections)
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"server busy: {self.connections} of max_connections={self.config.max_connections} in use\n",
            )
        return None

    # ---- one client -----------------------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        if self.connections >= self.config.max_connections:  # raced past process_request
            await ws.close(1013, "server busy: max_connections reached")
            return
        self.connections += 1
        peer = ws.remote_address
        log.info("client %s connected (%d open)", peer, self.connections)
        try:
            await ws.send(self._metadata)
            async for message in ws:
                reply = await self._answer(ws, message)
                if reply is None:  # the client left mid-request
                    break
                await ws.send(packb(reply))
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1
            log.info("client %s gone (%d open)", peer, self.connections)

    async def _answer(self, ws: ServerConnection, message: str | bytes) -> dict[str, Any] | None:
        t0 = time.perf_counter()
        try:
            if isinstance(message, str):
                raise CodecError("expected a binary msgpack message, got a text frame")
            obs = unpackb(message)
            check_observation(obs, self.policy.config.embodiments)
        except ValueError as e:  # CodecError is one
            log.warning("bad request from %s: %s", ws.remote_address, e)
            return {"error": str(e)}
        decode_ms = (time.perf_counter() - t0) * 1e3
        fut = self.worker.submit(obs)
        reply = asyncio.wrap_future(fut)
        closed = asyncio.ensure_future(ws.wait_closed())
        try:
            done, _ = await asyncio.wait({reply, closed}, timeout=self.config.request_timeout_s,
                                         return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
        finally:
            closed.cancel()
        if reply not in done:
            fut.cancel()  # dropped from the queue if not started; a running batch's result is discarded
            reply.cancel()
            if closed in done:
                return None
            return {"error": f"request timed out after {self.config.request_timeout_s} s"}
        try:
            out, timing = reply.result()
        except ValueError as e:
            return {"error": str(e)}
        except Exception as e:
            return {"error": f"{type(e).__name__}: {e}"}
        self.served += 1
        timing = {"decode_ms": decode_ms, **timing, "total_ms": (time.perf_counter() - t0) * 1e3}
        return {"actions": out.actions, "valid": out.valid, "num_tokens": out.num_tokens,
                "latency_s": out.latency_s, "repairs": out.repairs, "server_timing": timing}  # fmt: skip

    # ---- lifetime -------------------------------------------------------------------------------------------
    async def serve_forever(self, on_ready: Callable[[int], None] | None = None) -> None:
        """Serve until SIGINT/SIGTERM (or cancellation); ``on_ready(port)`` once listening."""
        cfg = self.config
        self.worker = InferenceWorker(self.policy, cfg.max_batch)
        try:
            async with ws_serve(
                self._handler, cfg.host, cfg.port, process_request=self._process_request, compression=None,
                max_size=cfg.max_message_bytes, ping_interval=20, ping_timeout=20,
            ) as server:  # fmt: skip
                loop = asyncio.get_running_loop()
                self._stop = lambda: loop.call_soon_threadsafe(server.close)
                for sig in (signal.SIGINT, signal.SIGTERM):
                    # Only the main thread may install signal handlers (a server in a thread is stopped by close()).
                    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                        loop.add_signal_handler(sig, server.close)
                port = next(iter(server.sockets)).getsockname()[1]
                log.info("serving %s on ws://%s:%d", self.policy.path, cfg.host, port)
                if on_ready is not None:
                    on_ready(port)
                await server.wait_closed()
        finally:
            self.worker.close()

    def run(self, on_ready: Callable[[int], None] | None = None) -> None:
        asyncio.run(self.serve_forever(on_ready))

    def close(self) -> None:
        """Stop a server running in another thread (connections are closed, the worker finishes its batch)."""
        if self._stop is not None:
            self._stop()
