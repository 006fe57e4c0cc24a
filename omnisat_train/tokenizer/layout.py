"""Which action dimensions are position, rotation, gripper (and any other named part group)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

#: The paper's three part groups, in stream order. Other groups (e.g. "fingers") follow them.
STANDARD_GROUPS = ("position", "rotation", "gripper")


def _as_indices(name: str, values: Sequence[int]) -> tuple[int, ...]:
    out = []
    for v in values:
        if isinstance(v, bool) or int(v) != v:
            raise ValueError(f"ActionLayout.{name}: index {v!r} is not an integer")
        out.append(int(v))
    return tuple(out)


@dataclass(frozen=True)
class ActionLayout:
    """Assigns every action dimension of one embodiment to a part group.

    Groups with the same name share codebooks across embodiments, so "position" means the same thing for a
    single arm and for each arm of a dual-arm robot (give all six position DoFs to ``position``).

    Example (7-D single arm): ``ActionLayout(dim=7, position=[0, 1, 2], rotation=[3, 4, 5], gripper=[6])``.
    """

    dim: int
    """Number of action dimensions D of this embodiment."""
    position: tuple[int, ...] = ()
    """Indices of translational DoFs."""
    rotation: tuple[int, ...] = ()
    """Indices of rotational DoFs."""
    gripper: tuple[int, ...] = ()
    """Indices of gripper DoFs (binary-ish; fitted with a degree-0 spline by default)."""
    extra: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    """Further named groups, e.g. ``{"fingers": (6, ..., 28)}`` for a human hand."""
    ignored: tuple[int, ...] = ()
    """Dimensions deliberately not tokenized (decoded as zeros in normalized space, i.e. the dataset's mid-range)."""

    def __post_init__(self) -> None:
        if isinstance(self.dim, bool) or int(self.dim) != self.dim or self.dim < 1:
            raise ValueError(f"ActionLayout.dim must be a positive integer, got {self.dim!r}")
        object.__setattr__(self, "dim", int(self.dim))
        for name in (*STANDARD_GROUPS, "ignored"):
            object.__setattr__(self, name, _as_indices(name, getattr(self, name)))
        extra = {}
        for name, idx in dict(self.extra).items():
            if name in (*STANDARD_GROUPS, "ignored") or not name or not str(name).isidentifier():
                raise ValueError(f"ActionLayout.extra: invalid group name {name!r}")
            extra[str(name)] = _as_indices(f"extra[{name!r}]", idx)
        object.__setattr__(self, "extra", extra)

        seen: dict[int, str] = {}
        for name, idx in [*self.groups.items(), ("ignored", self.ignored)]:
            for i in idx:
                if not 0 <= i < self.dim:
                    raise ValueError(f"ActionLayout.{name}: index {i} out of range for dim={self.dim}")
                if i in seen:
                    raise ValueError(f"ActionLayout: index {i} is in both {seen[i]!r} and {name!r}")
                seen[i] = name
        missing = sorted(set(range(self.dim)) - set(seen))
        if missing:
            raise ValueError(
                f"ActionLayout: dimensions {missing} belong to no group; assign them or list them in `ignored`"
            )
        if not self.groups:
            raise ValueError("ActionLayout: at least one group must be non-empty")

    @property
    def groups(self) -> dict[str, tuple[int, ...]]:
        """Non-empty groups in stream order: position, rotation, gripper, then extra groups by name."""
        out = {name: getattr(self, name) for name in STANDARD_GROUPS if getattr(self, name)}
        out.update({k: v for k, v in sorted(self.extra.items()) if v})
        return out

    @property
    def coded_dims(self) -> tuple[int, ...]:
        """All tokenized dimensions in stream order (group by group)."""
        return tuple(i for idx in self.groups.values() for i in idx)

    @classmethod
    def single_arm(cls, dim: int = 7) -> ActionLayout:
        """``[x, y, z, rx, ry, rz, (gripper)]``: the common 6/7-D end-effector layout."""
        if dim not in (6, 7):
            raise ValueError(f"single_arm layout needs dim 6 or 7, got {dim}")
        return cls(dim=dim, position=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,) if dim == 7 else ())

    def to_dict(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "position": list(self.position),
            "rotation": list(self.rotation),
            "gripper": list(self.gripper),
            "extra": {k: list(v) for k, v in self.extra.items()},
            "ignored": list(self.ignored),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionLayout:
        unknown = set(d) - {"dim", "position", "rotation", "gripper", "extra", "ignored"}
        if unknown:
            raise ValueError(f"ActionLayout.from_dict: unknown keys {sorted(unknown)}")
        return cls(
            dim=d["dim"],
            position=tuple(d.get("position", ())),
            rotation=tuple(d.get("rotation", ())),
            gripper=tuple(d.get("gripper", ())),
            extra={k: tuple(v) for k, v in d.get("extra", {}).items()},
            ignored=tuple(d.get("ignored", ())),
        )
