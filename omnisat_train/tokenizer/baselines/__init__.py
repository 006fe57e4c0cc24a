"""Baseline action tokenizers (FAST, BEAST, per-value binning) behind the same interface as OmniSAT."""

from omnisat_train.tokenizer.baselines.beast import BEASTConfig, BEASTTokenizer
from omnisat_train.tokenizer.baselines.binning import BinningConfig, BinningTokenizer
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer, EncodeReport
from omnisat_train.tokenizer.baselines.fast import FASTConfig, FASTTokenizer
from omnisat_train.tokenizer.baselines.multi import PerEmbodimentTokenizer

__all__ = [
    "BEASTConfig",
    "BEASTTokenizer",
    "BaselineTokenizer",
    "BinningConfig",
    "BinningTokenizer",
    "EncodeReport",
    "FASTConfig",
    "FASTTokenizer",
    "PerEmbodimentTokenizer",
]
