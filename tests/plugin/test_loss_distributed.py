"""Two real gloo ranks (separate processes): step counts and metrics are summed across data-parallel ranks."""

import json
import socket
import subprocess
import sys

import pytest

RANK_SCRIPT = """
import json, sys
import torch, torch.distributed as dist
from omnisat_train.core.loss import LossMetrics, LossOutput, TargetCounts

rank, port = int(sys.argv[1]), int(sys.argv[2])
dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
local = torch.tensor([[3, 0], [5, 1]]) if rank == 0 else torch.tensor([[4, 2], [0, 7]])
counts = TargetCounts(local.clone()).all_reduce()
m = LossMetrics(["a", "b"])
m.update(LossOutput(torch.zeros(()), torch.zeros(()), local.double() * 0.5, local, local[1].clone()))
m.all_reduce()
print(json.dumps([counts.counts.tolist(), m.count.tolist(), m.ce_sum.tolist(), m.act_correct.tolist()]))
dist.destroy_process_group()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_counts_and_metrics_are_summed_over_ranks():
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RANK_SCRIPT, str(r), port],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        for r in (0, 1)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    total = [[7, 2], [5, 8]]
    for stdout, _ in outs:
        counts, count, ce_sum, correct = json.loads(stdout.strip().splitlines()[-1])
        assert counts == total and count == total
        assert ce_sum == [[3.5, 1.0], [2.5, 4.0]] and correct == [5, 8]
