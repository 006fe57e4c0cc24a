"""omnisat-train: OmniSAT action tokens for Hugging Face VLA decoders (Emu3 first).

Public API. Heavy modules (transformers, accelerate) are imported lazily so the tokenizer stays a light install.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# The names a user types (litgpt's size of surface); everything else is imported from its module. name -> module
# that defines it, imported lazily so `import omnisat_train` does not import transformers.
_EXPORTS = {
    # the action tokenizer
    "OmniSATTokenizer": "omnisat_train.tokenizer.omnisat",
    "OmniSATConfig": "omnisat_train.tokenizer.config",
    "ActionLayout": "omnisat_train.tokenizer.layout",
    "fit_action_tokenizer": "omnisat_train.tokenizer.registry",
    "load_action_tokenizer": "omnisat_train.tokenizer.registry",
    "Episode": "omnisat_train.episodes",
    # the plugin core
    "add_action_tokens": "omnisat_train.core.vocab",
    "vla_loss": "omnisat_train.core.loss",
    "LossConfig": "omnisat_train.core.loss",
    "predict_actions": "omnisat_train.core.generation",
    # data and training
    "pretokenize": "omnisat_train.data.pretokenize",
    "load_mixture": "omnisat_train.data.mixing",
    "RecipeConfig": "omnisat_train.training.config",
    "get_config": "omnisat_train.training.registry",
    "train": "omnisat_train.training.trainer",
    "Trainer": "omnisat_train.training.trainer",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'omnisat_train' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
