"""Closure specification: the ``NAME.closure.yaml`` file beside a URDF (design.md §2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .exceptions import SpecError

__all__ = ["ClosureSpec", "Loop"]


@dataclass(frozen=True)
class Loop:
    """One opened joint: two frames whose origins must coincide.

    Attributes:
        name: Loop name (used in outputs such as cuff forces).
        frame_a: Frame on the linkage side.
        frame_b: Frame on the other side (for our device: the patient's phalanx).
    """

    name: str
    frame_a: str
    frame_b: str


@dataclass(frozen=True)
class ClosureSpec:
    """What turns a tree URDF back into a closed chain.

    Attributes:
        independent_joint: The joint whose angle is the independent coordinate θ.
        loops: Frame pairs whose origins must coincide.
        contact_frame: Frame where external (fingertip) forces act, or ``None``.
        human_joints: Joints where passive human torques act.
    """

    independent_joint: str
    loops: tuple[Loop, ...]
    contact_frame: str | None = None
    human_joints: tuple[str, ...] = field(default_factory=tuple)

    @classmethod
    def from_dict(cls, data: Any) -> ClosureSpec:
        """Build a spec from parsed YAML, with errors that name the offending key."""
        if not isinstance(data, dict):
            raise SpecError("closure spec must be a mapping with keys independent_joint, loops")
        known = {"independent_joint", "loops", "contact_frame", "human_joints"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SpecError(f"unknown closure-spec keys {unknown}; allowed: {sorted(known)}")
        joint = data.get("independent_joint")
        if not isinstance(joint, str) or not joint:
            raise SpecError("closure spec needs 'independent_joint': the name of a joint")
        raw_loops = data.get("loops")
        if not isinstance(raw_loops, list) or not raw_loops:
            raise SpecError(
                "closure spec needs 'loops': a non-empty list of {name, frame_a, frame_b}"
            )
        loops = []
        for index, raw in enumerate(raw_loops):
            if not isinstance(raw, dict) or not {"frame_a", "frame_b"} <= set(raw):
                raise SpecError(f"loops[{index}] must have 'frame_a' and 'frame_b'")
            loops.append(
                Loop(
                    name=str(raw.get("name", f"loop{index + 1}")),
                    frame_a=str(raw["frame_a"]),
                    frame_b=str(raw["frame_b"]),
                )
            )
        contact = data.get("contact_frame")
        human = data.get("human_joints") or []
        if not isinstance(human, list) or not all(isinstance(h, str) for h in human):
            raise SpecError("'human_joints' must be a list of joint names")
        return cls(
            independent_joint=joint,
            loops=tuple(loops),
            contact_frame=str(contact) if contact is not None else None,
            human_joints=tuple(human),
        )

    @classmethod
    def from_yaml(cls, text: str) -> ClosureSpec:
        """Parse the YAML text of a closure spec."""
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise SpecError(f"closure spec is not valid YAML: {error}") from error
        return cls.from_dict(data)

    @classmethod
    def from_file(cls, path: str | Path) -> ClosureSpec:
        """Read a ``NAME.closure.yaml`` file."""
        path = Path(path)
        if not path.is_file():
            raise SpecError(f"closure spec {path} not found (expected beside the URDF)")
        return cls.from_yaml(path.read_text())

    def to_yaml(self) -> str:
        """Serialise in the canonical layout of design.md §2."""
        lines = [f"independent_joint: {self.independent_joint}", "loops:"]
        for loop in self.loops:
            lines.append(
                f"  - {{name: {loop.name}, frame_a: {loop.frame_a}, frame_b: {loop.frame_b}}}"
            )
        if self.contact_frame is not None:
            lines.append(f"contact_frame: {self.contact_frame}")
        if self.human_joints:
            lines.append(f"human_joints: [{', '.join(self.human_joints)}]")
        return "\n".join(lines) + "\n"
