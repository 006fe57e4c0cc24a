"""The declarative embodiment spec: where one dataset's episodes come from and how they are cut into samples.

One YAML file holds one spec (a mapping) or several (``embodiments: [...]``). Relative paths are resolved
against the YAML file's folder, so a spec file travels with its data. Durations are in **seconds** in the file
(embodiments run at different rates: Bridge at 5 Hz, a hand tracker at 30 Hz) and converted to whole steps here,
once, with the conversion recorded next to the shards.

Example::

    name: robot
    source: {format: npz, path: bridge.npz, frames_path: bridge_images.npz, instruction_key: episode_language}
    layout: {dim: 7, position: [0, 1, 2], rotation: [3, 4, 5], gripper: [6]}
    fps: 5.0
    camera_views: [image_0]
    chunk_s: 1.0
    keyframe_stride_s: 1.0
    norm_stats: norm_stats/robot.json
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from omnisat_train.tokenizer.layout import ActionLayout

#: A duration that is not a whole number of steps is rounded; more than this relative error is refused.
MAX_ROUNDING_ERROR = 0.05


@dataclass(frozen=True)
class SourceSpec:
    """Where the raw episodes are: a reader format and a path, plus reader options."""

    format: str
    """Episode reader name (``npz``, ``hdf5``, ``rlds``, ``lerobot``)."""
    path: str
    """File or folder of the dataset (absolute once loaded from YAML)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for the reader (e.g. the npz reader's ``frames_path``); ``*_path`` values are
    resolved like ``path``."""

    def to_dict(self) -> dict[str, Any]:
        return {"format": self.format, "path": self.path, **dict(self.options)}


@dataclass(frozen=True)
class EmbodimentSpec:
    """Everything pretokenization needs to know about one embodiment's dataset."""

    name: str
    """Embodiment name, as the action tokenizer knows it (e.g. ``robot``, ``human``)."""
    source: SourceSpec
    """Where the raw episodes are."""
    layout: ActionLayout
    """Which action dimensions are position / rotation / gripper / other groups."""
    fps: float
    """Control rate of the source, in steps per second."""
    chunk_s: float
    """Length of the action chunk that follows each keyframe, in seconds."""
    keyframe_stride_s: float
    """Time between consecutive keyframes of a sample, in seconds."""
    camera_views: tuple[str, ...] = ()
    """Camera views to VQ-encode at each keyframe, in this order; empty for an embodiment without images."""
    norm_stats: str | None = None
    """Normalization stats json; computed (streaming) and written there when the file does not exist yet."""
    max_keyframes: int | None = None
    """Cap on keyframes per episode (long episodes are cut into several samples by the sample builder anyway)."""
    state_bins: int = 0
    """Feed each keyframe's proprioceptive state (the reader's ``Episode.state``) as text tokens with this many
    bins per dimension (:class:`~omnisat_train.core.state.StateQuantizer`); 0: no state."""

    def __post_init__(self) -> None:
        if not self.name or not str(self.name).replace("_", "").replace("-", "").isalnum():
            raise ValueError(
                f"EmbodimentSpec.name must be a non-empty [A-Za-z0-9_-] string, got {self.name!r}"
            )
        for what in ("fps", "chunk_s", "keyframe_stride_s"):
            v = getattr(self, what)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"EmbodimentSpec {self.name!r}: {what} must be a positive number, got {v!r}")
        if len(set(self.camera_views)) != len(self.camera_views):
            raise ValueError(
                f"EmbodimentSpec {self.name!r}: camera_views has duplicates {list(self.camera_views)}"
            )
        if self.max_keyframes is not None and self.max_keyframes < 1:
            raise ValueError(
                f"EmbodimentSpec {self.name!r}: max_keyframes must be >= 1, got {self.max_keyframes}"
            )
        if isinstance(self.state_bins, bool) or not isinstance(self.state_bins, int) or not (
            self.state_bins == 0 or 2 <= self.state_bins <= 10_000
        ):
            raise ValueError(f"EmbodimentSpec {self.name!r}: state_bins must be 0 or in [2, 10000], got {self.state_bins!r}")
        object.__setattr__(self, "camera_views", tuple(self.camera_views))
        # Validate the conversions now, so a bad spec fails at load time, not hours into a run.
        if self.chunk_steps < 2:
            raise ValueError(
                f"EmbodimentSpec {self.name!r}: chunk_s={self.chunk_s} s at {self.fps} Hz is "
                f"{self.chunk_steps} step(s); an action chunk needs at least 2"
            )
        _ = self.keyframe_stride_steps

    def _steps(self, what: str, seconds: float) -> int:
        exact = seconds * self.fps
        steps = max(1, round(exact))
        if abs(steps - exact) > MAX_ROUNDING_ERROR * steps:
            raise ValueError(
                f"EmbodimentSpec {self.name!r}: {what}={seconds} s at {self.fps} Hz is {exact:.3f} steps, "
                f"not a whole number; pick a duration that is (e.g. {steps / self.fps:.4g} s)"
            )
        return steps

    @property
    def chunk_steps(self) -> int:
        """Action steps per chunk: ``chunk_s * fps`` rounded."""
        return self._steps("chunk_s", self.chunk_s)

    @property
    def keyframe_stride_steps(self) -> int:
        """Steps between keyframes: ``keyframe_stride_s * fps`` rounded."""
        return self._steps("keyframe_stride_s", self.keyframe_stride_s)

    def keyframe_starts(self, num_steps: int) -> list[int]:
        """Start step of every keyframe whose whole chunk fits in an episode of ``num_steps`` steps."""
        last = num_steps - self.chunk_steps
        starts = list(range(0, last + 1, self.keyframe_stride_steps)) if last >= 0 else []
        return starts[: self.max_keyframes] if self.max_keyframes else starts

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "source": self.source.to_dict(),
            "layout": self.layout.to_dict(),
            "fps": self.fps,
            "chunk_s": self.chunk_s,
            "keyframe_stride_s": self.keyframe_stride_s,
            "camera_views": list(self.camera_views),
            "norm_stats": self.norm_stats,
            "max_keyframes": self.max_keyframes,
            # Derived, recorded so a reader of the shards never has to redo the unit conversion.
            "chunk_steps": self.chunk_steps,
            "keyframe_stride_steps": self.keyframe_stride_steps,
            # Only when on: specs without state keep the hashes (and shards) they had.
            **({"state_bins": self.state_bins} if self.state_bins else {}),
        }

    @property
    def tokenization_hash(self) -> str:
        """Hash of what decides the *content* of the samples (not where the files are)."""
        d = self.to_dict()
        d.pop("norm_stats")
        d["source"] = {k: v for k, v in d["source"].items() if k != "path" and not k.endswith("_path")}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base_dir: str | Path | None = None) -> EmbodimentSpec:
        """Build from a mapping (one YAML entry); relative paths resolve against ``base_dir``."""
        d = dict(d)
        known = {
            "name", "source", "layout", "fps", "chunk_s", "keyframe_stride_s", "camera_views", "norm_stats",
            "max_keyframes", "chunk_steps", "keyframe_stride_steps", "state_bins",
        }  # fmt: skip
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"embodiment spec {d.get('name')!r}: unknown keys {sorted(unknown)}")
        missing = {"name", "source", "layout", "fps", "chunk_s", "keyframe_stride_s"} - set(d)
        if missing:
            raise ValueError(f"embodiment spec {d.get('name')!r}: missing keys {sorted(missing)}")
        base = Path(base_dir) if base_dir is not None else None

        def resolve(p: str | None) -> str | None:
            if p is None or base is None or Path(p).is_absolute():
                return p
            return str((base / p).resolve())

        src = dict(d["source"])
        if "format" not in src or "path" not in src:
            raise ValueError(
                f"embodiment spec {d['name']!r}: source needs 'format' and 'path', got {sorted(src)}"
            )
        fmt, path = src.pop("format"), src.pop("path")
        for key in src:  # reader options naming files (e.g. the npz reader's frames_path)
            if key.endswith("_path") and isinstance(src[key], str):
                src[key] = resolve(src[key])
        spec = cls(
            name=d["name"],
            source=SourceSpec(format=str(fmt), path=resolve(str(path)), options=src),
            layout=ActionLayout.from_dict(d["layout"]),
            fps=d["fps"],
            chunk_s=d["chunk_s"],
            keyframe_stride_s=d["keyframe_stride_s"],
            camera_views=tuple(d.get("camera_views") or ()),
            norm_stats=resolve(d.get("norm_stats")),
            max_keyframes=d.get("max_keyframes"),
            state_bins=d.get("state_bins", 0),
        )
        # A spec read back from shard metadata carries the derived step counts: they must still agree.
        for key in ("chunk_steps", "keyframe_stride_steps"):
            if key in d and d[key] != getattr(spec, key):
                raise ValueError(
                    f"embodiment spec {spec.name!r}: {key}={d[key]} but the durations give {getattr(spec, key)}"
                )
        return spec


def load_embodiment_specs(path: str | Path) -> dict[str, EmbodimentSpec]:
    """Read one spec or a list of them (``embodiments: [...]``) from a YAML file, keyed by name."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"embodiment spec file not found: {path}")
    doc = yaml.safe_load(path.read_text())
    if not isinstance(doc, dict):
        raise ValueError(
            f"{path}: expected a mapping (one spec, or 'embodiments: [...]'), got {type(doc).__name__}"
        )
    entries = doc.get("embodiments", [doc])
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'embodiments' must be a non-empty list")
    specs: dict[str, EmbodimentSpec] = {}
    for entry in entries:
        spec = EmbodimentSpec.from_dict(entry, base_dir=path.parent)
        if spec.name in specs:
            raise ValueError(f"{path}: embodiment {spec.name!r} is declared twice")
        specs[spec.name] = spec
    return specs
