"""Episodes -> :class:`~omnisat_train.core.records.TokenizedEpisode` records: the three tokenizers and their identity.

:class:`Tokenizers` holds the action tokenizer (any kind), the VQ image tokenizer and the text tokenizer, and the
fingerprint of the three that each shard's journal entry records (action tokenizer content hash, spec, VQ weights
and code-changing config, text tokenizer). :func:`tokenize_episodes` encodes good episodes of one embodiment with
every model call batched; :func:`load_tokenizers` loads the three from their ``save_pretrained`` folders.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode
from omnisat_train.core.state import StateQuantizer
from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.episodes.episode import Episode


class FrameTokenizer(Protocol):
    """Camera frames -> VQ grids: :class:`omnisat_train.core.vision.VQImageEncoder` is the implementation."""

    def encode(self, images: np.ndarray) -> Sequence[np.ndarray]:
        """``[N, H, W, 3]`` uint8 RGB -> ``N`` integer ``[h, w]`` codebook-index grids."""
        ...


# --------------------------------------------------------------------------------------------- identity


def _generic_config_keys() -> set[str]:
    """Keys every ``PretrainedConfig`` has (path, versions, output flags, labels): they never change the codes, and
    ``_name_or_path`` differs between ``vqvae``, ``vqvae/`` and a copied folder of the same weights."""
    from transformers import PretrainedConfig

    return set(PretrainedConfig().to_dict()) | {"transformers_version", "architectures", "_name_or_path"}


def vq_semantic_config(config: Any) -> dict[str, Any]:
    """The VQ config values that decide the codes: the model's own fields, without the generic
    ``PretrainedConfig`` ones (path, versions, dtype, output flags) or dropout (inactive in eval)."""
    generic = _generic_config_keys()
    d = {k: v for k, v in config.to_dict().items() if k not in generic and not k.startswith("_")}
    return {
        "model_type": getattr(config, "model_type", ""),
        **{k: v for k, v in d.items() if "dropout" not in k},
    }


def vq_fingerprint(encoder: Any) -> str:
    """Identity of a VQ encoder: its weights (names, dtypes, shapes, bytes), the config values that change the
    codes and the pixel normalization; part of the shard fingerprint. Where the weights were loaded from is not
    part of it: the same model under any path (or freshly built in memory) fingerprints the same."""
    h = hashlib.sha256()
    vqvae = getattr(encoder, "vqvae", None)
    if vqvae is None:
        return type(encoder).__name__
    h.update(type(vqvae).__name__.encode())
    h.update(json.dumps(vq_semantic_config(vqvae.config), sort_keys=True).encode())
    for name, t in sorted(vqvae.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    for attr in ("mean", "std"):
        if hasattr(encoder, attr):
            h.update(np.asarray(getattr(encoder, attr), dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def _text_fingerprint(text_tokenizer: Any) -> str:
    backend = getattr(text_tokenizer, "backend_tokenizer", None)
    blob = backend.to_str() if backend is not None else repr(text_tokenizer)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def frames_codebook_size(frames: Any) -> int:
    """Number of codes of a VQ adapter (``codebook_size``, or its model's config)."""
    size = getattr(frames, "codebook_size", None)
    if size is None and getattr(frames, "vqvae", None) is not None:
        size = frames.vqvae.config.codebook_size
    if size is None:
        raise ValueError(f"{type(frames).__name__}: no codebook_size to record with the shards")
    return int(size)


@dataclass
class Tokenizers:
    """The three tokenizers a sample needs."""

    action: Any
    """OmniSAT (or any :class:`~omnisat_train.tokenizer.base.ActionTokenizer`) fitted on this embodiment."""
    frames: FrameTokenizer | None
    """VQ adapter; None is allowed only when no embodiment has camera views."""
    text: Any
    """Hugging Face tokenizer for the instruction (``PreTrainedTokenizerFast``)."""
    _vq_fp: str | None = field(default=None, init=False, repr=False)

    def _vq_fingerprint(self) -> str:
        if self.frames is None:
            return ""
        if self._vq_fp is None:
            self._vq_fp = vq_fingerprint(self.frames)  # hashing the weights once per run is enough
        return self._vq_fp

    def fingerprint(self, spec: EmbodimentSpec) -> dict[str, str]:
        return {
            "action_tokenizer_hash": self.action.content_hash,
            "spec": spec.tokenization_hash,
            "vq": self._vq_fingerprint() if spec.camera_views else "",
            "text_tokenizer": _text_fingerprint(self.text),
        }


# --------------------------------------------------------------------------------------------- tokenizing


def tokenize_episodes(
    episodes: Sequence[Episode],
    spec: EmbodimentSpec,
    tok: Tokenizers,
    *,
    vq_batch_size: int = 64,
    store_actions: bool = True,
    state: StateQuantizer | None = None,
) -> list[TokenizedEpisode]:
    """Good episodes of one embodiment -> :class:`TokenizedEpisode` records, every model call batched.

    With ``state`` (required when ``spec.state_bins``) each keyframe carries its state as text ids."""
    if not episodes:
        return []
    starts = [spec.keyframe_starts(len(ep)) for ep in episodes]
    h = spec.chunk_steps
    # Actions: every chunk of every episode in one encode call (they all have the same length).
    chunks = np.stack([ep.actions[t : t + h] for ep, st in zip(episodes, starts) for t in st])
    ids = tok.action.encode(chunks, embodiment=spec.name)
    # Frames: every (keyframe, view) image, encoded in batches; images of one embodiment share one size.
    grids: list[np.ndarray] = []
    if spec.camera_views:
        if tok.frames is None:
            raise ValueError(f"embodiment {spec.name!r} has camera views but no VQ adapter was given")
        sizes = {ep.frames.shape[2:4] for ep in episodes}
        if len(sizes) > 1:
            odd = next(ep for ep in episodes if ep.frames.shape[2:4] != episodes[0].frames.shape[2:4])
            raise ValueError(
                f"embodiment {spec.name!r}: episode {odd.episode_id} has {odd.frames.shape[2:4]} frames, "
                f"{episodes[0].episode_id} has {episodes[0].frames.shape[2:4]}; resize to one size in the reader"
            )
        images = np.stack(
            [
                ep.frames[t, v]
                for ep, st in zip(episodes, starts)
                for t in st
                for v in range(len(spec.camera_views))
            ]
        )
        for i in range(0, len(images), vq_batch_size):
            grids.extend(np.asarray(g) for g in tok.frames.encode(images[i : i + vq_batch_size]))
    texts = [ep.instruction or "" for ep in episodes]
    text_ids = tok.text(texts, add_special_tokens=False)["input_ids"]
    state_ids: list[list[int]] | None = None
    if spec.state_bins:
        if state is None:
            raise ValueError(f"embodiment {spec.name!r} feeds state (state_bins) but no state quantizer was given")
        state_ids = state.token_ids(tok.text, [ep.state[t] for ep, st in zip(episodes, starts) for t in st])

    out, c, g = [], 0, 0
    nv = len(spec.camera_views)
    for ep, st, instr in zip(episodes, starts, text_ids):
        frames = []
        for _ in st:
            frames.append(FrameTokens(
                views=grids[g : g + nv], action_ids=np.asarray(ids[c], dtype=np.int32),
                state_ids=None if state_ids is None else np.asarray(state_ids[c], dtype=np.int32),
            ))  # fmt: skip
            c, g = c + 1, g + nv
        meta = {
            "fps": spec.fps,
            "chunk_steps": h,
            "keyframe_steps": st,
            "camera_views": list(spec.camera_views),
            CONTENT_HASH_KEY: tok.action.content_hash,
            "instruction": ep.instruction or "",
            "source": Path(str(ep.meta.get("source", spec.source.path))).name,
        }
        actions = np.stack([ep.actions[t : t + h] for t in st]) if store_actions else None
        out.append(
            TokenizedEpisode(
                ep.episode_id, spec.name, np.asarray(instr, dtype=np.int32), frames, actions, meta
            )
        )
    return out


# --------------------------------------------------------------------------------------------- loading


def load_tokenizers(action_tokenizer: str | Path, text_tokenizer: str | Path, vqvae: str | Path | None, *,
                    device: str | None = None, vq_batch_size: int = 64) -> Tokenizers:  # fmt: skip
    """Load the three tokenizers from local directories (``save_pretrained`` outputs); the action tokenizer may be
    of any kind (:func:`~omnisat_train.tokenizer.registry.load_action_tokenizer`), the VQ model goes to ``device``
    (default: this process's GPU when there is one)."""
    from transformers import AutoTokenizer, Emu3VQVAE

    from omnisat_train.core.vision import VQImageEncoder
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    if device is None:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    frames = None
    if vqvae is not None:
        model = Emu3VQVAE.from_pretrained(vqvae).to(device).eval()
        frames = VQImageEncoder(model, batch_size=vq_batch_size)
    return Tokenizers(
        action=load_action_tokenizer(action_tokenizer),
        frames=frames,
        text=AutoTokenizer.from_pretrained(text_tokenizer),
    )
