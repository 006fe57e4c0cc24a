"""Two CPU ranks over gloo through torchrun (the launch that really starts two connected processes on CPU):

- DDP: one optimizer step of the real ``train_step`` on 2 ranks gives the loss and gradients of 1 rank with twice
  the micro-batch (the step-global loss normalization makes the split over ranks and micro-batches invisible);
- DeepSpeed ZeRO-2 and ZeRO-3 with bf16: the recipe's ``train`` runs 2 steps, evaluates and checkpoints;
- ZeRO-3 at the recipe's own micro-batch (ranks with different numbers of loss chunks) trains 10 steps with the
  loss trace of ZeRO-2.

Every worker asserts the world size it really got: ``accelerate launch --cpu --num_processes 2`` silently starts
one process, so a test that did not check could pass on a single process. This file is also the worker script
(``python -m torch.distributed.run ... tests/training/test_distributed.py MODE OUT SMOKE``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 300  # imports + (first time) DeepSpeed's ~30 s shm-op JIT build + a few steps, per launch


def smoke_config(args: list[str]):
    """The recipe config of ``args`` on the smoke shards (built once, reused: every rank may call it)."""
    from omnisat_train.smoke.prepare import with_smoke_data
    from omnisat_train.training.registry import parse_cli

    return with_smoke_data(parse_cli(args))


def cfg_args(smoke: str, out: str, *extra: str, seq_len: int = 512) -> list[str]:
    return [
        "--output_dir", out, "--data.shard_dir", smoke, "--eval.holdout_episodes", "1", "--eval.every_steps", "0",
        "--logging.every_steps", "1", "--logging.wandb_mode", "offline", "--data.seq_len", str(seq_len), *extra,
    ]  # fmt: skip


def fixed_rows(run, n: int = 8):
    """``n`` packed rows of real robot and human samples (uneven target counts), the same for any world size."""
    from omnisat_train.core.packing import pack_lengths

    eps = [src[i] for src in run.loader.sources for i in range(3)]
    samples = [s for ep in eps for s in run.builder.build(ep)]
    rows = pack_lengths([len(s) for s in samples], run.cfg.data.seq_len, "bfd")
    assert len(rows) >= n
    return [[samples[i] for i in row] for row in rows[:n]]


def one_step(run, micro_rows):
    """One real train_step on ``micro_rows`` (this rank's micro-batches); returns (loss, grad norm, grads)."""
    from omnisat_train.training.step import train_step

    module = run.accelerator.unwrap_model(run.model)
    names = {id(p): name for name, p in module.named_parameters()}
    grads = {}

    def capture(optimizer, args, kwargs):  # right before the update: the gradients DDP has averaged
        for group in optimizer.param_groups:
            for p in group["params"]:
                grads[names[id(p)]] = p.grad.detach().clone()

    run.optimizer.optimizer.register_step_pre_hook(capture)
    out = train_step(
        run.model, run.optimizer, run.scheduler, run.accelerator, [run.collate(r) for r in micro_rows],
        embodiments=run.embodiments, loss_config=run.cfg.loss, clip_grad_norm=None,
    )  # fmt: skip
    assert out.applied
    return out.loss, out.grad_norm, grads


# ------------------------------------------------------------------------------------------------- the worker


def _worker(mode: str, out: str, smoke: str, *overrides: str) -> None:
    import torch

    from omnisat_train.training.trainer import Trainer, train

    rank = int(os.environ["RANK"])
    report: dict = {}
    if mode == "ddp":
        cfg = smoke_config(cfg_args(smoke, out, "--train.micro_batch_size", "2", "--train.global_batch_size", "8",
                                 "--distributed.expected_world_size", "2"))  # fmt: skip
        run = Trainer(cfg)  # raises unless accelerate really runs 2 processes
        assert torch.distributed.get_world_size() == 2 and run.accelerator.num_processes == 2
        report["launch"] = run.launch
        rows = fixed_rows(run)
        mine = rows[4 * rank : 4 * rank + 4]  # rank r: rows 4r..4r+3 as two micro-batches of 2
        loss, norm, grads = one_step(run, [mine[:2], mine[2:]])
        report.update(loss=loss, grad_norm=norm)
        if rank == 0:
            from safetensors.torch import save_file

            save_file(
                {k: v.contiguous() for k, v in grads.items()}, os.path.join(out, "grads_world2.safetensors")
            )
    elif mode.endswith("_trace"):  # the cpu_smoke recipe's batch shape: micro-batches of 4 rows of 640 tokens
        from omnisat_train.training.registry import get_config
        from omnisat_train.training.trainer import Trainer

        recipe = get_config("cpu_smoke")
        stage = {"zero2_trace": "2", "zero3_trace": "3"}[mode]
        cfg = smoke_config(cfg_args(
            smoke, out, "--distributed.deepspeed_config", str(ROOT / "launch" / f"ds_zero{stage}.json"),
            "--train.mixed_precision", "bf16", "--train.max_steps", "10", "--distributed.expected_world_size", "2",
            *overrides, seq_len=recipe.data.seq_len,
        ))  # fmt: skip
        assert cfg.train.micro_batch_size == recipe.train.micro_batch_size > 1
        # Positions of every output-head call, per step: the chunked CE's calls show which ranks had more chunks.
        calls: list[int] = []
        report["head_calls"] = []

        def end_of_step(_) -> None:
            report["head_calls"].append(calls[:])
            calls.clear()

        run = Trainer(cfg, on_step=end_of_step)  # train() without its clean-up: this process ends here
        head = run.accelerator.unwrap_model(run.model).get_output_embeddings()
        head.register_forward_pre_hook(lambda m, args: calls.append(args[0].shape[:-1].numel()))
        result = run.train()
        report.update(status=result.status, losses=result.losses, micro_batch_size=cfg.train.micro_batch_size)
    else:
        stage = {"zero2": "2", "zero3": "3"}[mode]
        cfg = smoke_config(cfg_args(
            smoke, out, "--distributed.deepspeed_config", str(ROOT / "launch" / f"ds_zero{stage}.json"),
            "--train.mixed_precision", "bf16", "--train.max_steps", "2", "--train.micro_batch_size", "1",
            "--train.global_batch_size", "4", "--eval.every_steps", "2", "--checkpoint.every_steps", "2",
            "--distributed.expected_world_size", "2",
        ))  # fmt: skip
        result = train(cfg)  # distributed.expected_world_size=2: raises unless 2 processes run
        assert torch.distributed.get_world_size() == 2
        report.update(status=result.status, losses=result.losses, checkpoint=str(result.checkpoint),
                      eval=result.eval)  # fmt: skip
        report["launch"] = {
            "world": torch.distributed.get_world_size(),
            "backend": torch.distributed.get_backend(),
        }
    report["ranks_in_all_reduce"] = _ranks()
    Path(out, f"report_{mode}_rank{rank}.json").write_text(json.dumps(report))


def _ranks() -> float:
    import torch

    t = torch.ones(())
    torch.distributed.all_reduce(t)
    return float(t)


# ------------------------------------------------------------------------------------------------- the tests


@pytest.fixture(scope="session")
def smoke_dir(tmp_path_factory) -> Path:
    from omnisat_train.smoke.build import build_smoke_shards

    root = tmp_path_factory.getbasetemp() / "omnisat_smoke"
    build_smoke_shards(root)
    return root


def torchrun(mode: str, out: Path, smoke: Path, *overrides: str) -> list[dict]:
    env = {**os.environ, "DS_ACCELERATOR": "cpu", "WANDB_MODE": "offline", "WANDB_SILENT": "true",
           "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}  # fmt: skip
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "ACCELERATE_USE_CPU"):
        env.pop(var, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(__file__)), mode, str(out), str(smoke), *overrides]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=TIMEOUT_S)  # fmt: skip
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    reports = [json.loads((out / f"report_{mode}_rank{r}.json").read_text()) for r in range(2)]
    assert all(r["ranks_in_all_reduce"] == 2 for r in reports)  # two connected processes, not two runs
    return reports


@pytest.mark.slow
def test_two_rank_ddp_equals_one_rank_with_twice_the_micro_batch(smoke_dir, tmp_path):
    from accelerate.state import AcceleratorState, GradientState
    from safetensors.torch import load_file

    from omnisat_train.training.trainer import Trainer

    (tmp_path / "two").mkdir()
    reports = torchrun("ddp", tmp_path / "two", smoke_dir)
    for r in reports:
        assert r["launch"]["distributed_type"] == "MULTI_CPU" and r["launch"]["num_processes"] == 2
        assert r["launch"]["backend"] == "gloo" and r["launch"]["gradient_accumulation_steps"] == 2
    assert reports[0]["loss"] == reports[1]["loss"]  # L is all-reduced: every rank reports the step's loss

    # The same 8 rows on one process: two micro-batches of 4 (rank 0's and rank 1's halves side by side).
    try:
        args = cfg_args(str(smoke_dir), str(tmp_path / "one"), "--train.micro_batch_size", "4",
                        "--train.global_batch_size", "8")  # fmt: skip
        run = Trainer(smoke_config(args))
        assert run.launch["num_processes"] == 1 and run.accelerator.gradient_accumulation_steps == 2
        rows = fixed_rows(run)
        # Ground truth: the loss of all 8 rows as one batch, plain backward, no accelerate, no division.
        from omnisat_train.core.loss import TargetCounts, vla_loss

        module = run.accelerator.unwrap_model(run.model)
        whole = run.collate(rows)
        plain = vla_loss(
            module, whole, TargetCounts.from_batches([whole], len(run.embodiments)), run.cfg.loss
        )
        plain.loss.backward()
        reference = {name: p.grad.detach().clone() for name, p in module.named_parameters()}
        module.zero_grad(set_to_none=True)
        loss, norm, grads = one_step(run, [rows[0:2] + rows[4:6], rows[2:4] + rows[6:8]])
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()

    assert reports[0]["loss"] == pytest.approx(loss, rel=1e-6) and loss == pytest.approx(
        float(plain.share), rel=1e-6
    )
    assert reports[0]["grad_norm"] == pytest.approx(norm, rel=1e-5)
    two = load_file(tmp_path / "two" / "grads_world2.safetensors")
    assert two.keys() == grads.keys() == reference.keys() and len(grads) > 10
    for name, g in reference.items():
        # GA x 2 ranks, GA x 1 rank and one plain batch: the same gradient up to fp32 summation order, so the
        # 1/GA of accelerate and the 1/world of DDP are undone exactly once.
        for other in (grads[name], two[name]):
            err = float((other - g).abs().max())
            assert err <= 1e-5 * float(g.abs().max()) + 1e-10, (name, err)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["zero2", "zero3"])
def test_two_rank_deepspeed_bf16_smoke(smoke_dir, tmp_path, mode):
    from safetensors.torch import load_file

    reports = torchrun(mode, tmp_path, smoke_dir)
    for r in reports:
        assert r["launch"] == {"world": 2, "backend": "gloo"} and r["status"] == "completed"
        assert len(r["losses"]) == 2 and all(x == x and abs(x) < 100 for x in r["losses"])
    assert reports[0]["losses"] == reports[1]["losses"]  # the all-reduced step loss
    # The held-back episodes, dealt out over the ranks and gathered: every rank reports the same numbers.
    evals = [{k: v for k, v in r["eval"].items() if not k.startswith("perf/")} for r in reports]
    assert evals[0] == evals[1] and evals[0]["eval/chunks/robot"] == 2 and "eval/mae/human" in evals[0]

    ckpt = Path(reports[0]["checkpoint"])
    state = ckpt / "training_state"
    for rank in (0, 1):
        assert (state / f"rng_state_rank{rank}.safetensors").is_file()
        data = json.loads((state / f"data_state_rank{rank}.json").read_text())["loader"]
        assert data["rank"] == rank and data["world_size"] == 2
        assert list((state / "deepspeed" / "state").glob(f"*zero_pp_rank_{rank}_*"))  # each rank's shard
    progress = json.loads((state / "progress.json").read_text())
    assert progress["world_size"] == 2 and progress["distributed_type"].endswith("DEEPSPEED")
    weights = load_file(ckpt / "pretrained_model" / "model.safetensors")
    vocab = json.loads((ckpt / "pretrained_model" / "action_vocab.json").read_text())
    # Gathered 16-bit weights: full shapes even where ZeRO-3 had partitioned them.
    assert weights["lm_head.weight"].shape == (vocab["vocab_size"], 128)
    assert {str(w.dtype) for w in weights.values()} == {"torch.bfloat16"}


@pytest.mark.slow
def test_zero3_trains_the_recipe_micro_batch_with_the_loss_trace_of_zero2(smoke_dir, tmp_path):
    """ZeRO-3 all-gathers the output head at every call; the chunked CE calls it once per chunk of a rank's targets,
    and ranks hold different numbers of targets. Every rank must still make the same calls (gloo's "collective
    mismatch" at step 1 otherwise), and the loss must not change for it."""
    import torch
    from transformers import AutoTokenizer

    from omnisat_train.training.model import build_model
    from omnisat_train.training.registry import get_config

    # Both runs start from one saved random model: built under ZeRO-3's zero.Init, the recipe's random model gets
    # other random draws than without it (same seed, different weights, 0.0024 apart in the step-1 loss).
    torch.manual_seed(0)
    text_tokenizer = AutoTokenizer.from_pretrained(smoke_dir / "text_tokenizer")
    build_model(get_config("cpu_smoke").model, text_tokenizer).save_pretrained(tmp_path / "emu3-tiny")
    runs = {}
    for mode in ("zero2_trace", "zero3_trace"):
        (tmp_path / mode).mkdir()
        runs[mode] = torchrun(mode, tmp_path / mode, smoke_dir, "--model.path", str(tmp_path / "emu3-tiny"))
    z2, z3 = runs["zero2_trace"], runs["zero3_trace"]
    for r in z2 + z3:
        assert r["status"] == "completed" and len(r["losses"]) == 10 and r["micro_batch_size"] == 4
    assert z3[0]["losses"] == z3[1]["losses"] and z2[0]["losses"] == z2[1]["losses"]

    # Both ranks called (and so gathered) the head equally often in every step: the model's own call, the one that
    # keeps the head in the graph, and each CE chunk in forward and in the backward recompute ...
    calls = [[len(step) for step in r["head_calls"]] for r in z3]
    assert calls[0] == calls[1] and len(calls[0]) == 10, calls
    # ... although in some steps one rank had fewer chunks of targets and made up for them with empty chunks (the
    # only calls with 0 positions): the case that crashed.
    empty = [[step.count(0) for step in r["head_calls"]] for r in z3]
    assert any(a != b for a, b in zip(*empty)), empty

    # Same weights and data, bf16 compute, fp32 master weights and gradient reduction in both: the same loss trace
    # up to summation order. The bound is a quarter of bf16's resolution (2^-8 relative); measured 4.5e-5 (max
    # |diff| 3.6e-4 at losses 7.8-9.1). An empty chunk that changed the loss, or a head gradient lost, is far out.
    assert z3[0]["losses"] == pytest.approx(z2[0]["losses"], rel=1e-3), (z2[0]["losses"], z3[0]["losses"])
    assert z3[0]["losses"][-1] < z3[0]["losses"][0] - 0.5  # and it trains


if __name__ == "__main__":
    _worker(*sys.argv[1:])
    # Tear the process group down before the interpreter does: a gloo group destroyed at exit while the peer is
    # already gone can abort the process ("terminate called without an active exception", seen once in CI).
    import torch.distributed as dist

    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
