"""The interleaved sample builder: a tokenized episode -> model-id samples with token types and target masks.

A sample is ``[bos, system, instruction, <|embodiment e|>, (vis_t, act_t) for t in frames]`` where ``vis_t`` is the
Emu3 image layout of every camera view of keyframe t (see :mod:`omnisat_train.core.vision`) and ``act_t`` is the action
packet ``<|action start|> ids <|action end|>`` of the chunk that follows frame t. Every token carries its
:class:`~omnisat_train.core.records.TokenType` and the sample's ``embodiment_id``; two boolean masks say which tokens are
targets of the vision loss (VQ codes) and of the action loss (action ids and the closing ``<|action end|>``, so the
model learns where a packet stops; ``<|action start|>`` is forced at inference and not a target).

Long episodes are cut into windows of whole frames that fit ``max_length``; each window repeats the prefix (system +
instruction + tag), so every window is a self-contained sample.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode, TokenType
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import ActionVocab, ActionVocabMismatchError

EMU3_BOS = 151849  # <|extra_203|>


@dataclass(frozen=True)
class Targets:
    """Which tokens of one embodiment's samples contribute to the loss."""

    vision: bool = True
    """VQ codes are targets of L_vis (world modelling). Off for data whose images should only be context."""
    action: bool = True
    """Action ids and ``<|action end|>`` are targets of L_act."""


@dataclass(frozen=True)
class SampleConfig:
    """How episodes become samples."""

    max_length: int = 8192
    """Context length in tokens; every sample fits in it (windows are cut by whole frames)."""
    bos_id: int | None = EMU3_BOS
    """Token that starts every sample (Emu3: ``<|extra_203|>``); None for none."""
    system_ids: tuple[int, ...] = ()
    """Pre-tokenized system prompt (text-tokenizer ids = model ids)."""
    max_frames: int | None = None
    """Frames per window at most (None: as many as fit). Fewer frames give shorter samples, which pack tighter."""
    targets: Mapping[str, Targets] = field(default_factory=dict)
    """Per-embodiment targets; embodiments not listed use :attr:`default_targets`."""
    default_targets: Targets = Targets()
    """Targets of embodiments not in :attr:`targets`."""
    embodiment_tag: bool = True
    """Put the ``<|embodiment NAME|>`` tag after the instruction (when the vocab has tags)."""
    require_content_hash: bool = True
    """Episodes must carry ``meta[CONTENT_HASH_KEY]`` equal to the vocab's hash (ids from another tokenizer are
    rejected). Turn off only for episodes tokenized in-process with the same tokenizer."""

    def __post_init__(self) -> None:
        if self.max_length < 16:
            raise ValueError(f"SampleConfig.max_length={self.max_length} is too small")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"SampleConfig.max_frames must be >= 1 or None, got {self.max_frames}")

    def targets_for(self, embodiment: str) -> Targets:
        return self.targets.get(embodiment, self.default_targets)


@dataclass
class Sample:
    """One training sequence (model ids), before packing. All arrays have the same length."""

    input_ids: np.ndarray
    """``[L]`` int64 model ids."""
    token_type: np.ndarray
    """``[L]`` int8 :class:`TokenType`."""
    embodiment_id: np.ndarray
    """``[L]`` int16 index into ``ActionVocab.embodiments`` (per token so it survives packing)."""
    vis_target: np.ndarray
    """``[L]`` bool: token is a target of the vision loss (predicted from the tokens before it)."""
    act_target: np.ndarray
    """``[L]`` bool: token is a target of the action loss."""
    episode_id: str = ""
    """Source episode."""
    frames: tuple[int, int] = (0, 0)
    """``[first, last)`` frame indices of the episode in this window."""
    content_hash: str = ""
    """Action tokenizer hash of the action ids inside."""

    def __len__(self) -> int:
        return len(self.input_ids)

    @property
    def embodiment(self) -> int:
        return int(self.embodiment_id[0])


class SampleBuilder:
    """Turns :class:`TokenizedEpisode` records (local ids) into :class:`Sample` windows (model ids)."""

    def __init__(self, vocab: ActionVocab, layout: ImageLayout, config: SampleConfig | None = None) -> None:
        self.vocab = vocab
        self.layout = layout
        self.config = config or SampleConfig()
        for name, t in self.config.targets.items():
            vocab.embodiment_index(name)  # unknown names are a config error, not silently ignored
            if not (t.vision or t.action):
                raise ValueError(f"SampleConfig.targets[{name!r}]: both losses off; drop the data instead")

    # ------------------------------------------------------------------------------------------------ pieces
    def prefix(self, instruction_ids: np.ndarray, embodiment: str) -> tuple[np.ndarray, np.ndarray]:
        """``(ids, types)`` of ``[bos, system, instruction, tag]``."""
        cfg = self.config
        ids: list[int] = [] if cfg.bos_id is None else [cfg.bos_id]
        types: list[int] = [TokenType.SPECIAL] * len(ids)
        text = [*cfg.system_ids, *np.asarray(instruction_ids, dtype=np.int64).tolist()]
        if any(t < 0 or t >= self.vocab.first_id for t in text):
            raise ValueError("system/instruction ids must be text ids of the base vocabulary")
        ids += text
        types += [TokenType.TEXT] * len(text)
        tag = self.vocab.embodiment_tag_id(embodiment) if cfg.embodiment_tag else None
        if tag is not None:
            ids.append(tag)
            types.append(TokenType.SPECIAL)
        return np.asarray(ids, dtype=np.int64), np.asarray(types, dtype=np.int8)

    def packet(self, action_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(ids, types)`` of ``<|action start|> ids <|action end|>``; empty for a frame without actions."""
        local = np.asarray(action_ids).reshape(-1)
        if local.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8)
        ids = np.concatenate(
            [[self.vocab.action_start_id], self.vocab.to_model_ids(local), [self.vocab.action_end_id]]
        )
        types = np.full(len(ids), TokenType.ACTION, dtype=np.int8)
        types[[0, -1]] = TokenType.SPECIAL
        return ids.astype(np.int64), types

    def frame(self, frame: FrameTokens) -> tuple[np.ndarray, np.ndarray]:
        """``(ids, types)`` of one keyframe: its views, then its action packet."""
        vis_ids, vis_types = self.layout.frame_tokens(frame.views)
        st_ids, st_types = self._state(frame.state_ids)
        act_ids, act_types = self.packet(frame.action_ids)
        return np.concatenate([vis_ids, st_ids, act_ids]), np.concatenate([vis_types, st_types, act_types])

    @staticmethod
    def _state(state_ids: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The state's text ids (context, typed TEXT: never a loss target)."""
        ids = np.zeros(0, np.int64) if state_ids is None else np.asarray(state_ids, np.int64).reshape(-1)
        return ids, np.full(len(ids), TokenType.TEXT, dtype=np.int8)

    def _masks(self, ids: np.ndarray, types: np.ndarray, embodiment: str) -> tuple[np.ndarray, np.ndarray]:
        t = self.config.targets_for(embodiment)
        vis = (types == TokenType.VISUAL) if t.vision else np.zeros(len(ids), dtype=bool)
        act = (
            ((types == TokenType.ACTION) | (ids == self.vocab.action_end_id))
            if t.action
            else np.zeros(len(ids), bool)
        )
        return vis, act

    def _check_episode(self, episode: TokenizedEpisode) -> None:
        self.vocab.embodiment_index(episode.embodiment)
        stored = episode.meta.get(CONTENT_HASH_KEY)
        if stored is None:
            if self.config.require_content_hash:
                raise ActionVocabMismatchError(
                    f"episode {episode.episode_id}: meta[{CONTENT_HASH_KEY!r}] is missing, so its action ids cannot be "
                    "checked against the model's action tokenizer"
                )
        elif stored != self.vocab.content_hash:
            raise ActionVocabMismatchError(
                f"episode {episode.episode_id}: action ids were made by tokenizer {stored!r}, "
                f"the model uses {self.vocab.content_hash!r}"
            )

    # ------------------------------------------------------------------------------------------------ samples
    def build(self, episode: TokenizedEpisode) -> list[Sample]:
        """All windows of ``episode``, in frame order; each fits ``max_length`` and holds whole frames only."""
        self._check_episode(episode)
        cfg = self.config
        emb_idx = self.vocab.embodiment_index(episode.embodiment)
        pre_ids, pre_types = self.prefix(episode.instruction_ids, episode.embodiment)
        budget = cfg.max_length - len(pre_ids)
        frames = [self.frame(f) for f in episode.frames]
        windows: list[tuple[int, int]] = []
        start, used = 0, 0
        for t, (ids, _) in enumerate(frames):
            if len(ids) > budget:
                raise ValueError(
                    f"episode {episode.episode_id}, frame {t}: {len(ids)} tokens do not fit max_length="
                    f"{cfg.max_length} after a {len(pre_ids)}-token prefix; lower the image resolution or raise "
                    "max_length"
                )
            full = cfg.max_frames is not None and t - start >= cfg.max_frames
            if used + len(ids) > budget or full:
                windows.append((start, t))
                start, used = t, 0
            used += len(ids)
        if frames:
            windows.append((start, len(frames)))

        samples = []
        for a, b in windows:
            ids = np.concatenate([pre_ids, *(frames[t][0] for t in range(a, b))])
            types = np.concatenate([pre_types, *(frames[t][1] for t in range(a, b))])
            vis, act = self._masks(ids, types, episode.embodiment)
            samples.append(
                Sample(
                    input_ids=ids,
                    token_type=types,
                    embodiment_id=np.full(len(ids), emb_idx, dtype=np.int16),
                    vis_target=vis,
                    act_target=act,
                    episode_id=episode.episode_id,
                    frames=(a, b),
                    content_hash=self.vocab.content_hash,
                )
            )
        return samples

    def prompt(
        self,
        instruction_ids: np.ndarray,
        embodiment: str,
        views: Sequence[np.ndarray],
        history: Sequence[FrameTokens] = (),
        state_ids: np.ndarray | None = None,
    ) -> np.ndarray:
        """Inference prompt: prefix, past frames with their packets, the current views (and state text ids when the
        model was trained with state), ``<|action start|>``.

        The model continues it with an action packet (:func:`omnisat_train.core.generation.predict_actions`).
        """
        pre_ids, _ = self.prefix(instruction_ids, embodiment)
        past = [self.frame(f)[0] for f in history]
        current, _ = self.layout.frame_tokens(views)
        state, _ = self._state(state_ids)
        ids = np.concatenate([pre_ids, *past, current, state, [self.vocab.action_start_id]]).astype(np.int64)
        if len(ids) > self.config.max_length:
            raise ValueError(f"prompt of {len(ids)} tokens exceeds max_length={self.config.max_length}")
        return ids
