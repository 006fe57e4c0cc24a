"""Run by test_checkpoint_deepspeed.py in a fresh process (DeepSpeed creates a process group and global state).

One process, DeepSpeed ZeRO-<stage>, bf16: train 2 steps, checkpoint, train 3 more; then a fresh engine loads the
checkpoint and trains the same 3 steps. Prints one json line with both loss sequences and the checkpoint path.
"""

import json
import sys

import torch
from transformers import Emu3ForCausalLM, Emu3TextConfig

from omnisat_train.training.checkpoint import (
    TrainingProgress,
    find_latest_checkpoint,
    load_training_state,
    save_checkpoint,
)
from omnisat_train.training.distributed import build_accelerator
from omnisat_train.training.registry import parse_cli

stage, run_dir = int(sys.argv[1]), sys.argv[2]
cfg = parse_cli([
    "--distributed.deepspeed_config", f"launch/ds_zero{stage}.json", "--train.mixed_precision", "bf16",
    "--train.global_batch_size", "2", "--train.micro_batch_size", "2",
])  # fmt: skip


def make_run(seed):
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state(reset_partial_state=True)
    accelerator = build_accelerator(cfg)
    torch.manual_seed(seed)
    config = Emu3TextConfig(
        vocab_size=128, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=64, attention_dropout=0.0, pad_token_id=0,
        bos_token_id=1, eos_token_id=2,
    )  # fmt: skip
    model = Emu3ForCausalLM(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: cfg.train.lr_multiplier(s, 2, 10))
    model, optimizer, scheduler = accelerator.prepare(model, optimizer, scheduler)
    return accelerator, model, optimizer, scheduler


def train(accelerator, model, optimizer, scheduler, n):
    losses = []
    for _ in range(n):
        batch = torch.randint(3, 128, (2, 16))
        loss = model(input_ids=batch, labels=batch, use_cache=False).loss
        accelerator.backward(loss)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        losses.append(loss.item())
    return losses


run = make_run(seed=0)
torch.manual_seed(1)
train(*run, 2)
path = save_checkpoint(run_dir, accelerator=run[0], model=run[1], optimizer=run[2], scheduler=run[3],
                       progress=TrainingProgress(step=2, data_state={"pos": 2}))  # fmt: skip
straight = train(*run, 3)

run = make_run(seed=7)
torch.manual_seed(5)
progress = load_training_state(find_latest_checkpoint(run_dir), accelerator=run[0], model=run[1],
                               optimizer=run[2], scheduler=run[3])  # fmt: skip
resumed = train(*run, 3)
print(json.dumps({"straight": straight, "resumed": resumed, "step": progress.step, "data_state": progress.data_state,
                  "checkpoint": str(path), "distributed_type": str(run[0].distributed_type)}))  # fmt: skip
