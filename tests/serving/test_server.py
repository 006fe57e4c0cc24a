"""A real server process on loopback serving the 2-step smoke checkpoint: metadata on connect, /healthz,
concurrent clients, bad requests answered with clear errors while serving goes on, a client that leaves
mid-request, the connection limit, and a graceful SIGTERM after which the client says the server is gone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from omnisat_train.serving import PolicyClient, PolicyRequestError
from omnisat_train.serving.entry import READY_PREFIX
from omnisat_train.serving.msgpack_numpy import packb, unpackb
from omnisat_train.smoke.build import SMOKE_DATA_DIR

ROOT = Path(__file__).resolve().parents[2]
MAX_CONNECTIONS = 6


class Server:
    def __init__(self, proc: subprocess.Popen, port: int) -> None:
        self.proc, self.port = proc, port

    def health(self) -> dict:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=10) as r:
            assert r.status == 200
            return json.loads(r.read())

    def client(self, **kw) -> PolicyClient:
        return PolicyClient("127.0.0.1", self.port, timeout_s=30, **kw)


@pytest.fixture(scope="module")
def server(policy_run):
    cmd = [sys.executable, "-m", "omnisat_train.serving", str(policy_run), "--port", "0", "--threads", "1",
           "--max-connections", str(MAX_CONNECTIONS), "--timeout", "30", "--log-level", "WARNING"]  # fmt: skip
    env = {**os.environ, "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    port = None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(READY_PREFIX):
            port = int(line.rsplit(":", 1)[1])
            break
    if port is None:
        proc.kill()
        pytest.fail(f"server did not start (exit {proc.wait()})")
    yield Server(proc, port)
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    with np.load(SMOKE_DATA_DIR / "bridge_widowx_images.npz") as z:
        return z["image_0"][0]


def obs(frame: np.ndarray, **over) -> dict:
    return {
        "embodiment": "robot",
        "instruction": "put the spoon in the pot",
        "images": {"image_0": frame},
        **over,
    }


def test_metadata_and_health(server):
    with server.client() as c:
        robot = c.metadata["embodiments"]["robot"]
        assert robot["camera_views"] == ["image_0"] and robot["image_size"] == [64, 64]
        assert robot["horizon"] == 5 and robot["action_dim"] == 7 and c.metadata["structured"] is True
    assert server.health()["status"] == "ok"


def test_concurrent_clients_are_all_served(server, frame):
    replies, errors = [], []

    def run(k: int) -> None:
        try:
            with server.client() as c:
                for _ in range(3):
                    replies.append(c.infer(obs(frame[:, ::-1].copy() if k % 2 else frame)))
        except Exception as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and not any(t.is_alive() for t in threads)
    assert len(replies) == 12
    for r in replies:
        assert r["actions"].shape == (5, 7) and r["actions"].dtype == np.float32 and r["valid"] is True
        assert r["num_tokens"] > 0 and {"queue_ms", "infer_ms", "batch_size", "total_ms"} <= set(
            r["server_timing"]
        )


def test_bad_requests_get_clear_errors_and_serving_goes_on(server, frame):
    with server.client() as c:
        for bad, message in [
            (
                obs(frame, images={"image_0": frame[:32]}),
                r"images\['image_0'\]: expected uint8 \[64, 64, 3\]",
            ),
            ({"instruction": "x", "images": {}}, "embodiment: missing"),
            (obs(frame, embodiment="spot"), "embodiment: 'spot' is not one of"),
            (obs(frame, state=np.zeros(2)), "trained without a state input"),
        ]:
            with pytest.raises(PolicyRequestError, match=message):
                c.infer(bad)
        assert c.infer(obs(frame))["valid"] is True
    # Below the client: garbage bytes, a msgpack list, a text frame, an object-dtype array header.
    with connect(f"ws://127.0.0.1:{server.port}", compression=None) as ws:
        unpackb(ws.recv(timeout=10))  # metadata
        for raw, message in [
            (b"\xc1\x00garbage", "not a msgpack message"),
            (packb([1, 2]), "observation: expected a dict"),
            ("hello", "text frame"),
            (packb({"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8}), "cannot be sent"),
        ]:
            ws.send(raw)
            assert message in unpackb(ws.recv(timeout=30))["error"]
        ws.send(packb(obs(frame)))
        assert unpackb(ws.recv(timeout=30))["actions"].shape == (5, 7)


def test_client_leaving_mid_request_leaves_the_server_healthy(server, frame):
    before = server.health()
    for _ in range(3):
        ws = connect(f"ws://127.0.0.1:{server.port}", compression=None)
        ws.recv(timeout=10)
        ws.send(packb(obs(frame)))
        ws.close()  # before the reply
    deadline = time.monotonic() + 30
    while (h := server.health())["connections"] or h["pending"]:
        assert time.monotonic() < deadline, h
        time.sleep(0.1)
    with server.client() as c:
        assert c.infer(obs(frame))["valid"] is True
    assert server.health()["threads"] == before["threads"]


def test_connections_beyond_the_limit_are_refused(server, frame):
    clients = [server.client() for _ in range(MAX_CONNECTIONS)]
    try:
        with pytest.raises(ConnectionError, match="HTTP 503 server busy"):
            server.client()
    finally:
        for c in clients:
            c.close()
    deadline = time.monotonic() + 30
    while server.health()["connections"]:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    with server.client() as c:
        assert c.infer(obs(frame))["valid"] is True


def test_sigterm_stops_the_server_and_the_client_says_it_is_gone(server, frame):
    c = server.client()
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(timeout=30) == 0
    with pytest.raises(ConnectionError, match=f"policy server ws://127.0.0.1:{server.port} is not reachable"):
        c.infer(obs(frame))
