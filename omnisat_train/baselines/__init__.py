"""Baseline action tokenizers (FAST, BEAST, per-value binning) behind the same interface as OmniSAT."""

from omnisat_train.baselines.beast import BEASTConfig, BEASTTokenizer
from omnisat_train.baselines.binning import BinningConfig, BinningTokenizer
from omnisat_train.baselines.common import BaselineTokenizer, EncodeReport
from omnisat_train.baselines.fast import FASTConfig, FASTTokenizer
from omnisat_train.baselines.multi import PerEmbodimentTokenizer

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
