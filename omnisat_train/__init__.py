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
    "FASTTokenizer": "omnisat_train.tokenizer.baselines",
    "BEASTTokenizer": "omnisat_train.tokenizer.baselines",
    "BinningTokenizer": "omnisat_train.tokenizer.baselines",
    "PerEmbodimentTokenizer": "omnisat_train.tokenizer.baselines",
    # episodes
    "Episode": "omnisat_train.episodes",
    # plugin core
    "add_action_tokens": "omnisat_train.core.vocab",
    "ActionVocab": "omnisat_train.core.vocab",
    "ImageLayout": "omnisat_train.core.vision",
    "VQImageEncoder": "omnisat_train.core.vision",
    "SampleBuilder": "omnisat_train.core.sequence",
    "SequencePacker": "omnisat_train.core.packing",
    "vla_loss": "omnisat_train.core.loss",
    "predict_actions": "omnisat_train.core.generation",
    # training
    "train": "omnisat_train.training.trainer",
    "Trainer": "omnisat_train.training.trainer",
    "RecipeConfig": "omnisat_train.training.config",
    "get_config": "omnisat_train.training.registry",
    "parse_cli": "omnisat_train.training.registry",
    # data
    "TokenizedEpisode": "omnisat_train.core.records",
    "load_mixture": "omnisat_train.data.mixing",
    "MixtureLoader": "omnisat_train.data.mixing",
    "FASTConfig": "omnisat_train.tokenizer.baselines",
    "BEASTConfig": "omnisat_train.tokenizer.baselines",
    "BinningConfig": "omnisat_train.tokenizer.baselines",
    "load_dev_dataset": "omnisat_train.episodes",
    "read_npz": "omnisat_train.episodes",
    "read_robomimic_hdf5": "omnisat_train.episodes",
    "read_rlds_tfrecord": "omnisat_train.episodes",
    "read_lerobot": "omnisat_train.episodes",
    "ActionVocabMismatchError": "omnisat_train.core.vocab",
    "SampleConfig": "omnisat_train.core.sequence",
    "Targets": "omnisat_train.core.sequence",
    "PackingCollator": "omnisat_train.core.packing",
    "PackedBatch": "omnisat_train.core.packing",
    "pack_lengths": "omnisat_train.core.packing",
    "TargetCounts": "omnisat_train.core.loss",
    "LossConfig": "omnisat_train.core.loss",
    "LossMetrics": "omnisat_train.core.loss",
    "grad_divisor": "omnisat_train.core.loss",
    "ActionPacketLogitsProcessor": "omnisat_train.core.generation",
    "TokenType": "omnisat_train.core.records",
    "CONTENT_HASH_KEY": "omnisat_train.core.records",
    "FrameTokens": "omnisat_train.core.records",
    "EmbodimentSpec": "omnisat_train.data.embodiment",
    "load_embodiment_specs": "omnisat_train.data.embodiment",
    "ShardSet": "omnisat_train.data.shards",
    "read_shard": "omnisat_train.data.shards",
    "write_shard": "omnisat_train.data.shards",
    "MixtureStream": "omnisat_train.data.mixing",
    "Mixture": "omnisat_train.data.mixing",
    "Packing": "omnisat_train.data.mixing",
    "pretokenize": "omnisat_train.data.pretokenize",
    "build_smoke_shards": "omnisat_train.smoke.build",
    "train_instruction_tokenizer": "omnisat_train.smoke.text_tokenizer",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'omnisat_train' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
