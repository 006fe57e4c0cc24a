"""Check a launch before spending a cluster allocation on it: prints, per rank, what really runs (distributed type,
world size, backend, ZeRO stage, gradient accumulation) and trains 2 optimizer steps of a tiny random Emu3 through
``accelerator.prepare``, so DeepSpeed's batch arithmetic and the collectives are exercised too.

Takes the recipe's arguments (``--config``, overrides); the model is always tiny (cpu_smoke sizes).

    torchrun --standalone --nproc_per_node 2 launch/check_launch.py --distributed.expected_world_size 2
"""

import json

import torch
from transformers import Emu3ForCausalLM, Emu3TextConfig

from omnisat_train.training.distributed import build_accelerator, launch_report
from omnisat_train.training.registry import get_config, parse_cli

cfg = parse_cli()
accelerator = build_accelerator(cfg)
torch.manual_seed(cfg.train.seed)
model = Emu3ForCausalLM(
    Emu3TextConfig(
        **get_config("cpu_smoke").model.text_config_kwargs(), pad_token_id=0, bos_token_id=1, eos_token_id=2
    )
)
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
rows = cfg.train.micro_batch_size * accelerator.gradient_accumulation_steps * accelerator.num_processes * 2
tokens = torch.randint(3, model.config.vocab_size, (rows, 64))
loader = torch.utils.data.DataLoader(tokens, batch_size=cfg.train.micro_batch_size)
model, optimizer, loader = accelerator.prepare(model, optimizer, loader)

losses = []
for batch in loader:
    with accelerator.accumulate(model):
        loss = model(input_ids=batch, labels=batch, use_cache=False).loss
        accelerator.backward(loss)
        optimizer.step()
        optimizer.zero_grad()
    if accelerator.sync_gradients:
        losses.append(round(accelerator.reduce(loss.detach().float(), "mean").item(), 4))

ranks = accelerator.reduce(torch.ones((), device=accelerator.device), "sum").item()
print(json.dumps({**launch_report(accelerator), "ranks_in_all_reduce": ranks, "losses": losses}), flush=True)
accelerator.end_training()
