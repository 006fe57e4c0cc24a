"""The server's scheduling with a stand-in policy (no model, in this process): requests that wait together run
as one micro-batch, a slow request times out with a clear error while the next is served, a request whose client
left while it was queued is never run, and an internal failure is reported without stopping the server."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from omnisat_train.policy.config import EmbodimentIO
from omnisat_train.policy.policy import PolicyOutput
from omnisat_train.serving import PolicyClient, PolicyRequestError, PolicyServer, ServerConfig
from omnisat_train.serving.msgpack_numpy import packb

ARM = EmbodimentIO("arm", (), None, horizon=4, action_dim=2, fps=10.0)


class _Config:
    def __init__(self) -> None:
        self.embodiments = {"arm": ARM}


class StandInPolicy:
    """``"wait"`` blocks the batch until :attr:`release` is set, ``"boom"`` raises; records what it ran."""

    def __init__(self) -> None:
        self.config, self.path = _Config(), Path("stand-in")
        self.metadata = {"embodiments": {"arm": ARM.to_dict()}}
        self.batches: list[list[str]] = []
        self.release = threading.Event()

    def infer_batch(self, observations):
        instructions = [o["instruction"] for o in observations]
        self.batches.append(instructions)
        if "boom" in instructions:
            raise RuntimeError("the model fell over")
        if "wait" in instructions:
            assert self.release.wait(30)
        return [PolicyOutput(np.zeros((4, 2), np.float32), True, 3, 0.0) for _ in observations]

    def infer(self, obs):
        return self.infer_batch([obs])[0]


@pytest.fixture
def served():
    policy = StandInPolicy()
    server = PolicyServer(policy, ServerConfig(port=0, request_timeout_s=1.0, max_batch=8))
    ready = threading.Event()
    ports: list[int] = []
    thread = threading.Thread(
        target=server.run, args=(lambda p: (ports.append(p), ready.set()),), daemon=True
    )
    thread.start()
    assert ready.wait(10)
    yield policy, server, ports[0]
    policy.release.set()
    server.close()
    thread.join(10)
    assert not thread.is_alive()


def obs(instruction: str) -> dict:
    return {"embodiment": "arm", "instruction": instruction}


def until(condition, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.02)


def test_waiting_requests_run_as_one_micro_batch(served):
    policy, server, port = served
    blocker = threading.Thread(target=lambda: PolicyClient(port=port, timeout_s=30).infer(obs("wait")))
    blocker.start()
    until(lambda: policy.batches == [["wait"]])  # the worker is busy; the next four queue up
    replies: list[dict] = []

    def one() -> None:
        replies.append(PolicyClient(port=port).infer(obs("x")))

    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    until(lambda: server.worker.pending == 4)
    policy.release.set()
    for t in [blocker, *threads]:
        t.join(20)
    assert len(replies) == 4 and policy.batches[1] == ["x"] * 4
    assert all(r["server_timing"]["batch_size"] == 4 for r in replies)


def test_a_slow_request_times_out_and_the_next_is_served(served):
    policy, _, port = served
    with PolicyClient(port=port) as c:
        with pytest.raises(PolicyRequestError, match=r"request timed out after 1\.0 s"):
            c.infer(obs("wait"))
        policy.release.set()
        assert c.infer(obs("x"))["actions"].shape == (4, 2)


def test_a_request_whose_client_left_while_queued_never_runs(served):
    policy, server, port = served
    busy = threading.Thread(target=lambda: PolicyClient(port=port, timeout_s=30).infer(obs("wait")))
    busy.start()
    until(lambda: policy.batches == [["wait"]])
    with connect(f"ws://127.0.0.1:{port}") as ws:
        ws.recv(timeout=5)
        ws.send(packb(obs("left")))
        until(lambda: server.worker.pending == 1)
    until(lambda: server.connections == 1)  # its handler saw the close and cancelled the queued request
    policy.release.set()
    busy.join(20)
    with PolicyClient(port=port) as c:
        c.infer(obs("x"))
    assert policy.batches == [["wait"], ["x"]]


def test_an_internal_failure_is_reported_and_serving_goes_on(served):
    _, _, port = served
    with PolicyClient(port=port) as c:
        with pytest.raises(
            PolicyRequestError, match=r"inference failed \(RuntimeError\); see the server log"
        ):
            c.infer(obs("boom"))
        assert c.infer(obs("x"))["valid"] is True
