"""What a checkpoint says about its inputs: ``policy_config.json`` (written by the trainer) read and checked.

The trainer writes the file (:func:`omnisat_train.training.data.policy_config`) next to the weights; this module is
its reader: the prompt fields of the :class:`~omnisat_train.core.sequence.SampleConfig`, the VQ model's
normalization, and per embodiment the camera views, the frame size the grids were encoded at, the chunk horizon,
the action dimension and the state input (None: the model was trained without one).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omnisat_train.core.sequence import SampleConfig

POLICY_CONFIG = "policy_config.json"
FORMAT_VERSION = 1


class PolicyLoadError(ValueError):
    """A checkpoint cannot be served: a file is missing, or its parts do not belong together."""


@dataclass(frozen=True)
class EmbodimentIO:
    """One embodiment's observation and action shapes, as the model was trained."""

    name: str
    camera_views: tuple[str, ...]
    """Views of every frame, in prompt order (empty: the embodiment has no camera)."""
    image_size: tuple[int, int] | None
    """``(H, W)`` of each view's uint8 RGB frame: the size the training grids were encoded at (no resizing)."""
    horizon: int
    """Steps T of one action chunk."""
    action_dim: int
    """D, in the robot's units."""
    fps: float
    """Control rate the chunk is meant to be played at."""
    state_dim: int | None = None
    """Length S of the proprioceptive state; None when the model has no state input."""
    state_stats: str | None = None
    """The state bins' json inside the checkpoint (``state_stats/<embodiment>.json``) when there is a state input."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera_views": list(self.camera_views),
            "image_size": list(self.image_size) if self.image_size else None,
            "horizon": self.horizon,
            "action_dim": self.action_dim,
            "fps": self.fps,
            "state_dim": self.state_dim,
        }


@dataclass(frozen=True)
class PolicyConfig:
    """The parsed ``policy_config.json``."""

    sample_config: SampleConfig
    codebook_size: int
    vq: Mapping[str, Any] | None
    """``dir``, ``codebook_size``, ``spatial_factor``, ``image_mean``, ``image_std``, ``fingerprint``; None: no VQ."""
    embodiments: Mapping[str, EmbodimentIO]

    @classmethod
    def read(cls, directory: str | Path) -> PolicyConfig:
        path = Path(directory) / POLICY_CONFIG
        if not path.is_file():
            raise PolicyLoadError(
                f"{path} not found: this checkpoint was written before the trainer saved what inference needs "
                "(VQ model, frame sizes, prompt config); re-save it with the current trainer"
            )
        d = json.loads(path.read_text())
        if d.get("format_version") != FORMAT_VERSION:
            raise PolicyLoadError(
                f"{path}: format_version {d.get('format_version')!r}, expected {FORMAT_VERSION}"
            )
        try:
            sc = d["sample_config"]
            sample_config = SampleConfig(
                max_length=int(sc["max_length"]), bos_id=sc["bos_id"], system_ids=tuple(sc["system_ids"]),
                embodiment_tag=bool(sc["embodiment_tag"]), max_frames=sc["max_frames"],
            )  # fmt: skip
            embodiments = {
                name: EmbodimentIO(
                    name=name,
                    camera_views=tuple(e["camera_views"]),
                    image_size=tuple(e["image_size"]) if e["image_size"] else None,
                    horizon=int(e["horizon"]),
                    action_dim=int(e["action_dim"]),
                    fps=float(e["fps"]),
                    state_dim=None if e["state"] is None else int(e["state"]["dim"]),
                    state_stats=None if e["state"] is None else str(e["state"]["stats"]),
                )
                for name, e in d["embodiments"].items()
            }
            return cls(sample_config, int(d["codebook_size"]), d["vq"], embodiments)
        except (KeyError, TypeError, ValueError) as e:
            raise PolicyLoadError(f"{path}: malformed ({type(e).__name__}: {e})") from e
