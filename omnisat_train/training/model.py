"""The decoder, its optimizer and its learning-rate schedule, before ``accelerator.prepare``."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import torch

from omnisat_train.training.config import ModelConfig, TrainConfig


def build_model(cfg: ModelConfig, text_tokenizer: Any) -> torch.nn.Module:
    """The decoder before the action vocab: ``cfg.path`` (a local HF checkpoint) or a random Emu3 of the sizes
    in ``cfg``, seeded by the caller. Both paths end in the same ``Emu3ForCausalLM``."""
    from transformers import Emu3ForCausalLM, Emu3TextConfig

    dtype = getattr(torch, cfg.dtype)
    if cfg.path is not None:
        model = load_decoder(cfg.path, dtype=dtype, attn_implementation=cfg.attn_implementation)
        model.config.attention_dropout = (
            cfg.dropout
        )  # a config choice, never inherited (Emu3's default is 0.1)
    else:
        if cfg.vocab_size < len(text_tokenizer):
            raise ValueError(
                f"model.vocab_size={cfg.vocab_size} is smaller than the text tokenizer "
                f"({len(text_tokenizer)} tokens)"
            )
        config = Emu3TextConfig(
            **cfg.text_config_kwargs(), pad_token_id=text_tokenizer.pad_token_id,
            bos_token_id=text_tokenizer.bos_token_id, eos_token_id=text_tokenizer.eos_token_id,
            tie_word_embeddings=False,
        )  # fmt: skip
        # _from_config, not the constructor: it builds under DeepSpeed's zero.Init when ZeRO-3 is configured.
        model = Emu3ForCausalLM._from_config(config, dtype=dtype, attn_implementation=cfg.attn_implementation)
    if cfg.gradient_checkpointing:
        # Non-reentrant: works with DDP/ZeRO hooks and inputs that need no grad (transformers' own default now).
        enable = getattr(model, "activation_checkpointing_enable", None)  # the name since transformers 5.2x
        if enable is not None:
            enable(activation_checkpointing_kwargs={"use_reentrant": False})
        else:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    # With a cache, packed samples in one row would attend to each other; training never wants one.
    model.config.use_cache = False
    return model


def load_decoder(path: str | Path, *, dtype: torch.dtype, attn_implementation: str) -> torch.nn.Module:
    """``Emu3ForCausalLM`` from a local directory: a saved ``Emu3ForCausalLM`` (``emu3_text_model``), or a full
    ``Emu3ForConditionalGeneration`` checkpoint (``emu3``), whose text decoder is taken and VQ model left out."""
    from transformers import Emu3Config, Emu3ForCausalLM

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"model.path={path}: no config.json (an HF save_pretrained directory is needed)"
        )
    model_type = json.loads((path / "config.json").read_text()).get("model_type")
    kwargs = {"dtype": dtype, "attn_implementation": attn_implementation}
    if model_type == "emu3_text_model":
        return Emu3ForCausalLM.from_pretrained(path, **kwargs)
    if model_type == "emu3":
        text = Emu3Config.from_pretrained(path).text_config
        # transformers 5 saves the decoder as text_model.{model,lm_head}.*; 4.x conversions as model.text_model.*
        mapping = {r"^text_model\.": "", r"^model\.text_model\.": "model."}
        return Emu3ForCausalLM.from_pretrained(path, config=text, key_mapping=mapping, **kwargs)
    raise ValueError(
        f"model.path={path}: model_type {model_type!r} is not an Emu3 checkpoint (emu3, emu3_text_model)"
    )


def build_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW; weight decay on matrices only (norm gains and biases keep theirs). Group 0 decays, group 1 never."""
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)


def build_scheduler(
    optimizer: torch.optim.Optimizer, cfg: TrainConfig, warmup_steps: int, total_steps: int
) -> Any:
    """Warmup + cosine (or constant) as a ``LambdaLR``. Not handed to ``accelerator.prepare``: accelerate would step
    it once per process per step; the trainer steps it once per applied optimizer step (under DeepSpeed the
    engine's optimizer shares these param groups)."""
    multiplier = functools.partial(cfg.lr_multiplier, warmup_steps=warmup_steps, total_steps=total_steps)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, multiplier)
