"""omnisat-train: OmniSAT action tokens for Hugging Face VLA decoders (Emu3 first).

Public API. Heavy modules (transformers, accelerate) are imported lazily so the tokenizer stays a light install.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# name -> module that defines it. Lazy so `import omnisat_train` does not import transformers.
_EXPORTS = {
    # tokenizer
    "ActionLayout": "omnisat_train.tokenizer.layout",
    "ActionTokenizer": "omnisat_train.tokenizer.base",
    "DecodeResult": "omnisat_train.tokenizer.base",
    "TokenizerInputError": "omnisat_train.tokenizer.base",
    "BSpline": "omnisat_train.tokenizer.bspline",
    "NormStats": "omnisat_train.tokenizer.normalize",
    "compute_norm_stats": "omnisat_train.tokenizer.normalize",
    "OmniSATConfig": "omnisat_train.tokenizer.config",
    "GroupConfig": "omnisat_train.tokenizer.config",
    "OmniSATTokenizer": "omnisat_train.tokenizer.omnisat",
    "EmbodimentData": "omnisat_train.tokenizer.omnisat",
    "PacketGrammar": "omnisat_train.tokenizer.grammar",
    # baselines
    "FASTTokenizer": "omnisat_train.baselines",
    "BEASTTokenizer": "omnisat_train.baselines",
    "BinningTokenizer": "omnisat_train.baselines",
    "PerEmbodimentTokenizer": "omnisat_train.baselines",
    # episodes
    "Episode": "omnisat_train.episodes",
    # plugin core
    "add_action_tokens": "omnisat_train.vocab",
    "ActionVocab": "omnisat_train.vocab",
    "ImageLayout": "omnisat_train.vision",
    "VQImageEncoder": "omnisat_train.vision",
    "SampleBuilder": "omnisat_train.sequence",
    "SequencePacker": "omnisat_train.packing",
    "vla_loss": "omnisat_train.loss",
    "predict_actions": "omnisat_train.generation",
    # training
    "train": "omnisat_train.training.trainer",
    "Trainer": "omnisat_train.training.trainer",
    "RecipeConfig": "omnisat_train.training.config",
    "get_config": "omnisat_train.training.registry",
    "parse_cli": "omnisat_train.training.registry",
    # data
    "TokenizedEpisode": "omnisat_train.records",
    "load_mixture": "omnisat_train.mixing",
    "MixtureLoader": "omnisat_train.mixing",
    "FASTConfig": "omnisat_train.baselines",
    "BEASTConfig": "omnisat_train.baselines",
    "BinningConfig": "omnisat_train.baselines",
    "load_dev_dataset": "omnisat_train.episodes",
    "read_npz": "omnisat_train.episodes",
    "read_robomimic_hdf5": "omnisat_train.episodes",
    "read_rlds_tfrecord": "omnisat_train.episodes",
    "read_lerobot": "omnisat_train.episodes",
    "ActionVocabMismatchError": "omnisat_train.vocab",
    "SampleConfig": "omnisat_train.sequence",
    "Targets": "omnisat_train.sequence",
    "PackingCollator": "omnisat_train.packing",
    "PackedBatch": "omnisat_train.packing",
    "pack_lengths": "omnisat_train.packing",
    "TargetCounts": "omnisat_train.loss",
    "LossConfig": "omnisat_train.loss",
    "LossMetrics": "omnisat_train.loss",
    "grad_divisor": "omnisat_train.loss",
    "ActionPacketLogitsProcessor": "omnisat_train.generation",
    "TokenType": "omnisat_train.records",
    "CONTENT_HASH_KEY": "omnisat_train.records",
    "FrameTokens": "omnisat_train.records",
    "EmbodimentSpec": "omnisat_train.embodiment",
    "load_embodiment_specs": "omnisat_train.embodiment",
    "ShardSet": "omnisat_train.shards",
    "read_shard": "omnisat_train.shards",
    "write_shard": "omnisat_train.shards",
    "MixtureStream": "omnisat_train.mixing",
    "Mixture": "omnisat_train.mixing",
    "Packing": "omnisat_train.mixing",
    "pretokenize": "omnisat_train.pretokenize",
    "build_smoke_shards": "omnisat_train.smoke",
    "train_instruction_tokenizer": "omnisat_train.text_tokenizer",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'omnisat_train' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
