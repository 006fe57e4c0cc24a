"""The smoke data for a run: build (or reuse) the shards a recipe trains on, before the trainer starts.

    cfg = with_smoke_data(parse_cli())        # what recipes/emu3_finetune.py does when data.build_smoke_data
    train(cfg)                                # the trainer only reads shards

The smoke build (:func:`~omnisat_train.smoke.build.build_smoke_shards`) has its own OmniSAT tokenizer. A run with
*another* action tokenizer (FAST, BEAST, binning, another OmniSAT fit) gets its own shards from the same episodes,
text tokenizer and VQ model, under ``<shard_dir>/tokenized/<content_hash>/`` (built once, reused after): action
ids never meet a model trained with another tokenizer (the loader checks every shard set's content hash).

Every rank may call it: a file lock in the build directory lets the first build and the others wait and reuse.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omnisat_train.atomic import atomic_write_json
from omnisat_train.smoke.build import SMOKE_SPECS, SmokeArtifacts, build_smoke_shards
from omnisat_train.training.config import RecipeConfig

log = logging.getLogger(__name__)

#: Shards of the smoke episodes made with a non-default action tokenizer: ``<smoke root>/tokenized/<hash>/``.
TOKENIZED_DIR = "tokenized"
_DONE = "done.json"


def with_smoke_data(cfg: RecipeConfig, action_tokenizer: Any = None) -> RecipeConfig:
    """``cfg`` pointed at the smoke shards for ``action_tokenizer`` (default: the smoke build's own OmniSAT),
    built into ``cfg.data.shard_dir`` if missing: ``data.shard_dir``, ``action_tokenizer.path`` and
    ``model.tokenizer_path`` name what the build wrote, and ``data.build_smoke_data`` is off (it is done)."""
    from filelock import FileLock

    root = Path(cfg.data.shard_dir)
    root.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root / ".build.lock")):
        art = build_smoke_shards(root)
        if action_tokenizer is None or action_tokenizer.content_hash == art.action_tokenizer_hash:
            shards, tokenizer_dir = art.shards, art.action_tokenizer
        else:
            from omnisat_train.data.mixing import load_mixture

            embodiments = sorted({s.embodiment for s in load_mixture(cfg.data.mixture).sources})
            shards, tokenizer_dir = _shards_for(art, action_tokenizer, embodiments)
    return dataclasses.replace(
        cfg,
        data=dataclasses.replace(cfg.data, shard_dir=str(shards), build_smoke_data=False),
        action_tokenizer=dataclasses.replace(cfg.action_tokenizer, path=str(tokenizer_dir)),
        model=dataclasses.replace(cfg.model, tokenizer_path=str(art.text_tokenizer)),
    )


def _shards_for(art: SmokeArtifacts, action_tokenizer: Any, embodiments: Sequence[str]) -> tuple[Path, Path]:
    out = art.root / TOKENIZED_DIR / action_tokenizer.content_hash
    if not (out / _DONE).is_file():
        _pretokenize(art, action_tokenizer, out, embodiments)
    return out / "shards", out / "action_tokenizer"


def _pretokenize(art: SmokeArtifacts, action_tokenizer: Any, out: Path, embodiments: Sequence[str]) -> None:
    """The smoke episodes with another action tokenizer: same episodes, VQ grids and instruction ids."""
    from transformers import Emu3VQVAE, PreTrainedTokenizerFast

    from omnisat_train.core.vision import VQImageEncoder
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.pretokenize import pretokenize
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.data.tokenization import Tokenizers

    specs = load_embodiment_specs(SMOKE_SPECS)
    unknown = set(embodiments) - set(specs)
    if unknown:
        raise ValueError(f"the smoke data has no embodiment {sorted(unknown)} (it has {sorted(specs)})")
    specs = {name: spec for name, spec in specs.items() if name in embodiments}
    missing = [name for name in specs if name not in action_tokenizer.embodiments]
    if missing:
        raise ValueError(
            f"the action tokenizer knows embodiments {list(action_tokenizer.embodiments)}, the smoke data also "
            f"needs {missing}"
        )
    tok = Tokenizers(
        action=action_tokenizer,
        frames=VQImageEncoder(Emu3VQVAE.from_pretrained(art.vqvae).eval()),
        text=PreTrainedTokenizerFast.from_pretrained(art.text_tokenizer),
    )
    log.info(
        "pretokenizing the smoke episodes for action tokenizer %s into %s", action_tokenizer.content_hash, out
    )
    episodes = {name: read_spec_episodes(spec) for name, spec in specs.items()}
    pretokenize(
        list(specs.values()), tok, out / "shards", episodes=episodes, episodes_per_shard=4, progress=False
    )
    action_tokenizer.save_pretrained(str(out / "action_tokenizer"))
    atomic_write_json(out / _DONE, {"action_tokenizer_hash": action_tokenizer.content_hash})
