"""The tokenized-episode record: what pretokenization writes and the sample builder reads.

All ids here are *local* ids: text-tokenizer ids for the instruction, Emu3 VQ codebook indices for the visual
grids, and action-tokenizer ids in ``[0, action_tokenizer.vocab_size)``. Mapping into the model's vocabulary (visual
offset, action ``first_id``) happens in the sample builder, with the model's ``ActionVocab``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

CONTENT_HASH_KEY = "action_content_hash"
"""``TokenizedEpisode.meta`` key holding the ``content_hash`` of the action tokenizer that produced ``action_ids``."""


class TokenType(IntEnum):
    """Kind of every token of a built sample (travels with the ids, never inferred from id ranges later)."""

    TEXT = 0
    """System prompt, instruction, the ``"h*w"`` size text of an image."""
    VISUAL = 1
    """A VQ code of an image grid."""
    ACTION = 2
    """An action-tokenizer id inside an action packet."""
    SPECIAL = 3
    """Structure: bos, image start/end, image token, eol, eof, action start/end, embodiment tag."""


@dataclass
class FrameTokens:
    """One keyframe: its camera views (possibly none) and the action packet of the chunk that follows it."""

    views: list[np.ndarray]
    """VQ grids, one ``[h, w]`` int32 array per camera view; an empty list for a frame without images."""
    action_ids: np.ndarray
    """``[k]`` int32 action-tokenizer ids (no start/end specials) of the chunk that starts at this frame."""
    state_ids: np.ndarray | None = None
    """Optional ``[m]`` int32 text-tokenizer ids of the frame's proprioceptive state
    (:class:`~omnisat_train.core.state.StateQuantizer` text); context between the views and the packet."""


@dataclass
class TokenizedEpisode:
    """One episode (or window of one) ready for the sample builder."""

    episode_id: str
    """Stable id, unique within the embodiment (used for resume, reports and train/eval splits)."""
    embodiment: str
    """Embodiment name; must be known to the action tokenizer."""
    instruction_ids: np.ndarray
    """``[n]`` int32 text-tokenizer ids of the language instruction (may be empty)."""
    frames: list[FrameTokens]
    """Keyframes in time order."""
    actions: np.ndarray | None = None
    """Optional ``[num_frames, T, D]`` float32 chunks in original units (ground truth for decoded-action MAE)."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Free-form json-able metadata (fps, chunk length in steps, action tokenizer content hash, source file...)."""

    def __post_init__(self) -> None:
        self.instruction_ids = np.asarray(self.instruction_ids, dtype=np.int32).reshape(-1)
        if self.actions is not None and len(self.actions) != len(self.frames):
            raise ValueError(
                f"episode {self.episode_id}: {len(self.actions)} action chunks for {len(self.frames)} frames"
            )
