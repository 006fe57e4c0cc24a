"""A trained checkpoint as a policy: observation in, action chunk in the robot's units out.

    policy = Policy.from_pretrained("runs/cpu_smoke")              # run dir, checkpoint dir or its pretrained_model/
    out = policy.infer({"embodiment": "robot", "instruction": "put the spoon in the pot",
                        "images": {"image_0": frame}})             # frame: uint8 [64, 64, 3]
    out.actions                                                    # float32 [T, D], T = horizon, original units

The prompt is the training sample's layout (:meth:`~omnisat_train.core.sequence.SampleBuilder.prompt`) with the
*current frame only*: no earlier frames or packets (training windows start at a keyframe with no history too, so
this is the layout the first keyframe of every sample was trained with). Frames go through the VQ model saved with
the checkpoint (the one the shards were made with, checked by fingerprint) and the same
:class:`~omnisat_train.core.vision.VQImageEncoder` / :class:`~omnisat_train.core.vision.ImageLayout` as
pretokenization; pretokenization does not resize, so frames must come at the recorded size (anything else is a
``ValueError``). Decoding uses the packet grammar by default (``structured=True``): every packet decodes strictly.

:meth:`Policy.infer_batch` runs many observations (parallel simulator episodes) with one VQ encode per
embodiment and one ``generate`` per (embodiment, prompt length): ``generate`` takes no padding here.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from omnisat_train.core.generation import predict_actions
from omnisat_train.core.sequence import SampleBuilder
from omnisat_train.core.state import StateQuantizer
from omnisat_train.core.vision import ImageLayout, VQImageEncoder
from omnisat_train.core.vocab import ACTION_VOCAB_FILE, ActionVocab
from omnisat_train.policy.config import POLICY_CONFIG, EmbodimentIO, PolicyConfig, PolicyLoadError
from omnisat_train.policy.observation import Observation, check_observation
from omnisat_train.training.checkpoint import MANIFEST, PRETRAINED_MODEL, find_latest_checkpoint
from omnisat_train.training.state_files import read_json


@dataclass
class PolicyOutput:
    """One observation's action chunk."""

    actions: np.ndarray
    """``[T, D]`` float32 in the robot's units (the action tokenizer's decode un-normalizes)."""
    valid: bool
    """The packet closed and decoded strictly (always, under ``structured=True``, unless the token limit hit)."""
    num_tokens: int
    """Action ids generated (``<|action end|>`` not counted)."""
    latency_s: float
    """Wall time of the call that produced it (for a batch: the whole batch, shared by its members)."""
    repairs: str = ""
    """What the relaxed decode had to fix ("" when valid)."""


def resolve_pretrained_dir(path: str | os.PathLike) -> Path:
    """``pretrained_model/`` of a run directory (its newest checkpoint), a checkpoint directory, or itself."""
    p = Path(path)
    if (p / MANIFEST).is_file():
        return p
    if (p / PRETRAINED_MODEL / MANIFEST).is_file():
        return p / PRETRAINED_MODEL
    latest = find_latest_checkpoint(p)
    if latest is not None and (latest / PRETRAINED_MODEL / MANIFEST).is_file():
        return latest / PRETRAINED_MODEL
    raise PolicyLoadError(
        f"{p}: not a run directory with checkpoints, a checkpoint directory (<run>/checkpoints/<step>) or its "
        f"{PRETRAINED_MODEL}/ (no {MANIFEST} found)"
    )


def prompt_ids(
    builder: SampleBuilder, instruction_ids: np.ndarray, obs: Observation, grids: Sequence[np.ndarray],
    state_ids: Sequence[int] | None = None,
) -> np.ndarray:
    """The one place an observation becomes a prompt: prefix, the current views, the state's text ids (the
    checkpoint's state bins, :class:`~omnisat_train.core.state.StateQuantizer`), ``<|action start|>``."""
    ids = None if state_ids is None else np.asarray(state_ids, dtype=np.int64)
    return builder.prompt(instruction_ids, obs.embodiment, list(grids), state_ids=ids)


class Policy:
    """The model, its tokenizers and the prompt recipe of one checkpoint. Not thread-safe: one caller at a time
    (the server serializes requests)."""

    def __init__(self, *, model: torch.nn.Module, vocab: ActionVocab, action_tokenizer: Any, text_tokenizer: Any,
                 frames: VQImageEncoder | None, builder: SampleBuilder, config: PolicyConfig, structured: bool = True,
                 manifest: dict[str, Any] | None = None, path: Path | None = None) -> None:  # fmt: skip
        self.model, self.vocab, self.action_tokenizer = model, vocab, action_tokenizer
        self.text_tokenizer, self.frames, self.builder = text_tokenizer, frames, builder
        self.config, self.structured = config, structured
        self.manifest, self.path = manifest or {}, path
        self.state_quantizers: dict[str, StateQuantizer] = {}
        for name, io in config.embodiments.items():
            if io.state_dim is not None:
                if path is None:
                    raise PolicyLoadError(f"embodiment {name!r} has a state input: load the policy from a checkpoint")
                self.state_quantizers[name] = StateQuantizer.from_dict(read_json(path / io.state_stats))

    # ---- loading -----------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, *, device: str = "cpu", dtype: torch.dtype | None = None,
                        structured: bool = True) -> Policy:  # fmt: skip
        """Load a checkpoint written by the trainer (see :func:`resolve_pretrained_dir` for ``path``).

        ``dtype`` defaults to float32 on CPU and bfloat16 on CUDA. Refuses (:class:`PolicyLoadError`) when a file
        is missing, the action tokenizer's content hash differs from the manifest's, or the VQ model is not the
        one the training shards were made with.
        """
        from transformers import AutoTokenizer

        from omnisat_train.tokenizer.registry import load_action_tokenizer
        from omnisat_train.training.model import load_decoder

        root = resolve_pretrained_dir(path)
        manifest = read_json(root / MANIFEST)
        cfg = PolicyConfig.read(root)
        needs_vq = any(e.camera_views for e in cfg.embodiments.values())
        required = ["config.json", ACTION_VOCAB_FILE, "action_tokenizer", "text_tokenizer", POLICY_CONFIG]
        if needs_vq:
            if cfg.vq is None:
                raise PolicyLoadError(
                    f"{root}: embodiments {[n for n, e in cfg.embodiments.items() if e.camera_views]} have camera "
                    "views but the checkpoint has no VQ model (the trainer found none matching the shards; put the "
                    "VQ model used for pretokenization in a vqvae/ folder next to the shards)"
                )
            required.append(cfg.vq["dir"])
        missing = [name for name in required if not (root / name).exists()]
        if missing:
            raise PolicyLoadError(f"{root}: missing {missing}; the checkpoint is incomplete")

        action_tokenizer = load_action_tokenizer(root / "action_tokenizer")
        expected = manifest.get("action_tokenizer_content_hash")
        if action_tokenizer.content_hash != expected:
            raise PolicyLoadError(
                f"{root / 'action_tokenizer'}: content hash {action_tokenizer.content_hash!r}, but the checkpoint "
                f"was trained with {expected!r} ({MANIFEST})"
            )
        if dtype is None:
            dtype = torch.bfloat16 if str(device).startswith("cuda") else torch.float32
        model = load_decoder(root, dtype=dtype, attn_implementation="sdpa").to(device).eval()
        model.config.use_cache = (
            True  # training saves use_cache=False (packed rows); generation wants the cache
        )
        vocab = ActionVocab.from_pretrained(root, action_tokenizer, model)
        text = AutoTokenizer.from_pretrained(root / "text_tokenizer")
        frames = cls._load_frames(root, cfg, device) if needs_vq else None
        layout = ImageLayout.from_tokenizer(text, cfg.codebook_size)
        builder = SampleBuilder(vocab, layout, cfg.sample_config)
        return cls(model=model, vocab=vocab, action_tokenizer=action_tokenizer, text_tokenizer=text, frames=frames,
                   builder=builder, config=cfg, structured=structured, manifest=manifest, path=root)  # fmt: skip

    @staticmethod
    def _load_frames(root: Path, cfg: PolicyConfig, device: str) -> VQImageEncoder:
        from transformers import Emu3VQVAE

        from omnisat_train.data.tokenization import vq_fingerprint

        vq = dict(cfg.vq or {})
        model = Emu3VQVAE.from_pretrained(root / vq["dir"]).to(device).eval()
        enc = VQImageEncoder(model, image_mean=vq["image_mean"], image_std=vq["image_std"])
        if enc.codebook_size != cfg.codebook_size or enc.spatial_factor != vq["spatial_factor"]:
            raise PolicyLoadError(
                f"{root / vq['dir']}: {enc.codebook_size} codes at factor {enc.spatial_factor}, the model was trained "
                f"on {cfg.codebook_size} codes at factor {vq['spatial_factor']}"
            )
        got = vq_fingerprint(enc)
        if got != vq.get("fingerprint"):
            raise PolicyLoadError(
                f"{root / vq['dir']}: VQ fingerprint {got}, the training shards were made with {vq.get('fingerprint')}"
            )
        return enc

    # ---- what it serves ----------------------------------------------------------------------------------------
    @property
    def embodiments(self) -> dict[str, EmbodimentIO]:
        return dict(self.config.embodiments)

    @property
    def metadata(self) -> dict[str, Any]:
        """What a client needs to know before sending observations (the server sends it on connect)."""
        return {
            "embodiments": {name: io.to_dict() for name, io in self.config.embodiments.items()},
            "structured": self.structured,
            "step": self.manifest.get("step"),
            "action_tokenizer_content_hash": self.vocab.content_hash,
            "history": "current frame only",
        }

    # ---- inference ---------------------------------------------------------------------------------------------
    def infer(self, obs: dict[str, Any]) -> PolicyOutput:
        """One observation -> one ``[T, D]`` chunk (see the module docstring for ``obs``)."""
        return self.infer_batch([obs])[0]

    def infer_batch(self, observations: Sequence[dict[str, Any]]) -> list[PolicyOutput]:
        """Many observations, in order; every one is checked before any model work (one bad one refuses all)."""
        t0 = time.perf_counter()
        checked = [check_observation(o, self.config.embodiments) for o in observations]
        if not checked:
            return []
        instr = self.text_tokenizer([o.instruction for o in checked], add_special_tokens=False)["input_ids"]
        grids = self._encode_frames(checked)
        states = self._state_ids(checked)
        prompts = [
            prompt_ids(self.builder, np.asarray(ids, dtype=np.int64), o, g, st)
            for o, ids, g, st in zip(checked, instr, grids, states, strict=True)
        ]
        groups: dict[tuple[str, int], list[int]] = {}
        for i, (o, p) in enumerate(zip(checked, prompts, strict=True)):
            groups.setdefault((o.embodiment, len(p)), []).append(i)
        results: dict[int, tuple[np.ndarray, bool, int, str]] = {}
        for (emb, _), idx in groups.items():
            horizon = self.config.embodiments[emb].horizon
            pred = predict_actions(
                self.model, np.stack([prompts[i] for i in idx]), self.vocab, self.action_tokenizer, emb, horizon,
                max_new_tokens=self._token_limit(emb, horizon), structured=self.structured, use_cache=True,
            )  # fmt: skip
            for j, i in enumerate(idx):
                results[i] = (pred.actions[j], bool(pred.valid[j]), len(pred.action_ids[j]), pred.repairs[j])
        latency = time.perf_counter() - t0
        rows = (results[i] for i in range(len(checked)))
        return [PolicyOutput(a.astype(np.float32), v, n, latency, r) for a, v, n, r in rows]

    def _state_ids(self, checked: Sequence[Observation]) -> list[list[int] | None]:
        """Per observation, its state's ids (the same quantizer and `token_ids` call as pretokenization)."""
        out: list[list[int] | None] = [None] * len(checked)
        by_embodiment: dict[str, list[int]] = {}
        for i, o in enumerate(checked):
            if o.state is not None:
                by_embodiment.setdefault(o.embodiment, []).append(i)
        for emb, idx in by_embodiment.items():  # one call per embodiment: the token lookup is built once per batch
            ids = self.state_quantizers[emb].token_ids(self.text_tokenizer, [checked[i].state for i in idx])
            for i, row in zip(idx, ids, strict=True):
                out[i] = row
        return out

    def _encode_frames(self, checked: Sequence[Observation]) -> list[list[np.ndarray]]:
        """Per observation, its views' VQ grids; one encode call for all frames of the batch (one size each)."""
        out: list[list[Any]] = [[None] * len(o.images) for o in checked]
        by_size: dict[tuple[int, ...], list[tuple[int, int, np.ndarray]]] = {}
        for i, o in enumerate(checked):
            for v, img in enumerate(o.images):
                by_size.setdefault(img.shape, []).append((i, v, img))
        for items in by_size.values():
            assert self.frames is not None  # embodiments with views need it (checked at load)
            codes = self.frames.encode(np.stack([img for _, _, img in items]))
            for (i, v, _), g in zip(items, codes, strict=True):
                out[i][v] = g
        return out

    def _token_limit(self, embodiment: str, horizon: int) -> int:
        """A packet never has more ids than base symbols, so the grammar's length + 1 always lets it close."""
        grammar = getattr(self.action_tokenizer, "packet_grammar", None)
        return grammar(embodiment, horizon).length + 1 if grammar is not None else 256
