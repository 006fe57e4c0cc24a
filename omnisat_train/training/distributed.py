"""Build the ``Accelerator`` a recipe trains with, and refuse the launches that silently go wrong.

Measured pitfalls this guards against (accelerate 1.16, DeepSpeed 0.19, torch 2.13 on CPU):

- ``accelerate launch --cpu --num_processes 2`` starts one process; ``--multi_gpu`` without a GPU starts two
  independent runs. Both look like training. -> ``WORLD_SIZE`` from the launcher must equal
  ``accelerator.num_processes``, and ``distributed.expected_world_size`` can pin it.
- accelerate + DeepSpeed on CPU without ``InitProcessGroupKwargs(backend="gloo")`` sees world size 1 while
  DeepSpeed sees 2. -> the backend is always explicit (gloo without CUDA).
- ``ACCELERATE_USE_CPU=1`` with DeepSpeed silently runs DDP. -> a DeepSpeed config must give a DeepSpeed engine.
- accelerate fills the JSON's ``gradient_clipping: "auto"`` with 1.0 whatever the recipe says, and the launcher's
  gradient-accumulation variable beats the one given in code. -> the recipe fills its own "auto" values and the
  launcher may not set them (:mod:`.deepspeed_config`).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Mapping
from typing import Any

from omnisat_train.training.config import RecipeConfig
from omnisat_train.training.deepspeed_config import check_launcher_env, resolve_deepspeed_config


def deepspeed_config_path(cfg: RecipeConfig, env: Mapping[str, str] | None = None) -> str | None:
    """The DeepSpeed JSON of this run: the recipe's ``distributed.deepspeed_config``, else the one
    ``accelerate launch --config_file launch/accelerate_*zero*.yaml`` exported, else None (no DeepSpeed)."""
    env = os.environ if env is None else env
    if cfg.distributed.deepspeed_config:
        return cfg.distributed.deepspeed_config
    if env.get("ACCELERATE_USE_DEEPSPEED", "false").lower() == "true":
        path = env.get("ACCELERATE_DEEPSPEED_CONFIG_FILE")
        if not path or path == "none":
            raise ValueError(
                "accelerate launched with DeepSpeed but without a deepspeed_config_file; use one of the "
                "launch/accelerate_*zero*.yaml files (they point at launch/ds_zero*.json)"
            )
        return path
    return None


def build_accelerator(
    cfg: RecipeConfig, *, env: Mapping[str, str] | None = None, **accelerator_kwargs: Any
) -> Any:
    """An ``Accelerator`` configured from the recipe: precision, gradient accumulation, process-group backend
    and (if any) the DeepSpeed plugin with the recipe's "auto" values filled. Extra keyword arguments go to
    ``Accelerator`` (e.g. ``dataloader_config``). Raises ``RuntimeError`` when the launch is not what it claims.
    """
    import torch
    from accelerate import Accelerator, DeepSpeedPlugin, InitProcessGroupKwargs

    env = os.environ if env is None else env
    check_launcher_env(env)
    launched_world = int(env.get("WORLD_SIZE", "1"))
    has_cuda = torch.cuda.is_available()
    backend = (
        cfg.distributed.backend if cfg.distributed.backend != "auto" else ("nccl" if has_cuda else "gloo")
    )

    ds_path = deepspeed_config_path(cfg, env)
    plugin = None
    if ds_path is not None:
        # Bucket sizes stay "auto": accelerate derives them from model.config.hidden_size in prepare().
        plugin = DeepSpeedPlugin(
            hf_ds_config=resolve_deepspeed_config(ds_path, cfg, world_size=launched_world)
        )
        if "WORLD_SIZE" not in env and env is os.environ:
            _single_process_rendezvous()
    # A process group exists only under a launcher or DeepSpeed; a plain process given a backend would have
    # accelerate query a process group nobody created.
    handlers = []
    if launched_world > 1 or plugin is not None:
        handlers.append(InitProcessGroupKwargs(backend=backend, timeout=datetime.timedelta(minutes=30)))

    accelerator = Accelerator(
        mixed_precision=cfg.train.mixed_precision,
        gradient_accumulation_steps=cfg.train.grad_accum_steps_for(launched_world),
        deepspeed_plugin=plugin,
        # cpu=True selects MULTI_CPU (DDP over gloo); with DeepSpeed it would silently replace the engine by DDP.
        cpu=not has_cuda and plugin is None,
        kwargs_handlers=handlers,
        **accelerator_kwargs,
    )
    _check_launch(cfg, accelerator, launched_world, deepspeed=plugin is not None)
    return accelerator


def _single_process_rendezvous() -> None:
    """DeepSpeed always creates a process group; started as a plain ``python`` process it needs the variables
    torchrun would set (a world of one, on a free local port)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for key, value in {"RANK": "0", "LOCAL_RANK": "0", "WORLD_SIZE": "1", "LOCAL_WORLD_SIZE": "1",
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}.items():  # fmt: skip
        os.environ.setdefault(key, value)


def _check_launch(cfg: RecipeConfig, accelerator: Any, launched_world: int, *, deepspeed: bool) -> None:
    from accelerate.utils import DistributedType

    got = accelerator.num_processes
    if got != launched_world:
        raise RuntimeError(
            f"the launcher set WORLD_SIZE={launched_world} but accelerate runs {got} process(es) "
            f"({accelerator.distributed_type}); on CPU start ranks with torchrun (launch/README.md), not "
            "`accelerate launch --cpu` or `--multi_gpu` without GPUs"
        )
    expected = cfg.distributed.expected_world_size
    if expected is not None and got != expected:
        raise RuntimeError(f"distributed.expected_world_size={expected} but {got} process(es) are running")
    if deepspeed and accelerator.distributed_type != DistributedType.DEEPSPEED:
        raise RuntimeError(
            f"a DeepSpeed config was given but accelerate set up {accelerator.distributed_type} "
            "(ACCELERATE_USE_CPU=1 turns DeepSpeed into DDP: unset it for DeepSpeed runs)"
        )


def launch_report(accelerator: Any) -> dict[str, Any]:
    """What actually runs: for logs, and for tests that must fail on a silent single-process launch."""
    import torch

    ds = getattr(accelerator.state, "deepspeed_plugin", None)
    return {
        "distributed_type": str(accelerator.distributed_type).split(".")[-1],
        "num_processes": accelerator.num_processes,
        "process_index": accelerator.process_index,
        "backend": torch.distributed.get_backend() if torch.distributed.is_initialized() else None,
        "device": str(accelerator.device),
        "mixed_precision": accelerator.mixed_precision,
        "gradient_accumulation_steps": accelerator.gradient_accumulation_steps,
        "zero_stage": ds.zero_stage if ds is not None else None,
    }


def any_rank(accelerator: Any, flag: bool) -> bool:
    """True on every rank if ``flag`` is true on any (one tiny all-reduce with several processes), so all ranks
    take the same branch before the next collective."""
    if accelerator.num_processes == 1:
        return flag
    import torch

    t = torch.tensor(float(flag), device=accelerator.device)
    return bool(accelerator.reduce(t, reduction="sum").item() > 0)
