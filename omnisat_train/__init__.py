"""omnisat-train: OmniSAT action tokens for Hugging Face VLA decoders (Emu3 first).

Public API. Heavy modules (transformers, accelerate) are imported lazily so the tokenizer stays a light install.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# name -> module that defines it. Lazy so `import omnisat_train` does not import transformers.
_EXPORTS = {
    "ActionLayout": "omnisat_train.tokenizer.layout",
    "ActionTokenizer": "omnisat_train.tokenizer.base",
    "DecodeResult": "omnisat_train.tokenizer.base",
    "TokenizerInputError": "omnisat_train.tokenizer.base",
    "BSpline": "omnisat_train.tokenizer.bspline",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'omnisat_train' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
