"""The training plugin: recipe configs, checkpoints, metrics and FLOP accounting.

- :mod:`.config`: the recipe config (frozen dataclasses), the named registry and the CLI override parser.
- :mod:`.deepspeed_config`: the DeepSpeed JSONs in ``launch/`` and the ``"auto"`` values the recipe owns.
- :mod:`.checkpoint`: atomic ``pretrained_model/`` + ``training_state/`` checkpoints, resume, preemption.
- :mod:`.metrics`: the logging interface (JSONL in the run dir + wandb) and the metric-name sections.
- :mod:`.flops`: model FLOPs per step, peak FLOP/s per device, MFU.

Submodules import their heavy dependencies (torch, accelerate, wandb) themselves; importing this package is free.
"""
