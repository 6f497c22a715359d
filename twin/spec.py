"""Closure specification: the ``NAME.closure.yaml`` beside a URDF (docs/model/closure-spec.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .exceptions import SpecError

__all__ = ["Actuator", "Assembly", "ClosureSpec", "Loop"]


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
class Actuator:
    """The motor and gearbox that drive the independent joint (the crank).

    The rotor turns ``gear_ratio`` times faster than the crank, so its inertia appears at
    the crank multiplied by N²: the reflected inertia N²·J_rotor is added to the crank's
    diagonal entry of M(q) (Pinocchio's ``armature``), hence to I_eff(θ) exactly.

    Attributes:
        rotor_inertia_kg_m2: J_rotor, rotor (plus gearbox input stage) inertia [kg·m²].
        gear_ratio: N, rotor turns per crank turn (≥ 1 for a reduction) [-].
    """

    rotor_inertia_kg_m2: float = 0.0
    gear_ratio: float = 1.0

    def __post_init__(self) -> None:
        inertia, ratio = self.rotor_inertia_kg_m2, self.gear_ratio
        if not isinstance(inertia, int | float) or not math.isfinite(inertia) or inertia < 0:
            raise SpecError(
                f"actuator.rotor_inertia_kg_m2 must be a finite number ≥ 0 kg·m², got {inertia!r}"
            )
        if not isinstance(ratio, int | float) or not math.isfinite(ratio) or ratio <= 0:
            raise SpecError(f"actuator.gear_ratio must be a finite number > 0, got {ratio!r}")

    @property
    def reflected_inertia(self) -> float:
        """N²·J_rotor, the rotor inertia seen at the crank [kg·m²]."""
        return float(self.gear_ratio) ** 2 * float(self.rotor_inertia_kg_m2)


@dataclass(frozen=True)
class Assembly:
    """How to assemble the chain when the URDF's zero pose is not closed.

    Attributes:
        reference_pose: Joint angles [rad] (displacements [m] for prismatic joints) of an
            approximate assembled pose; unnamed joints start at 0. The closure solver starts
            from it and the assembly branch nearest to it is the reference branch.
    """

    reference_pose: tuple[tuple[str, float], ...] = ()

    @property
    def pose(self) -> dict[str, float]:
        """The reference pose as a mapping joint → value."""
        return dict(self.reference_pose)


def _number(value: Any) -> float | None:
    """A YAML number, also in the ``5e-8`` spelling YAML 1.1 reads as a string."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _yaml_float(value: float) -> str:
    """A float YAML 1.1 reads back as a float (a mantissa with a dot: 5.0e-08)."""
    text = repr(float(value))
    if "e" in text and "." not in text.split("e")[0]:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def _actuator(raw: Any) -> Actuator:
    if not isinstance(raw, dict):
        raise SpecError("'actuator' must be a mapping {rotor_inertia_kg_m2, gear_ratio}")
    allowed = {"rotor_inertia_kg_m2", "gear_ratio"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise SpecError(f"unknown actuator keys {unknown}; allowed: {sorted(allowed)}")
    values = {"rotor_inertia_kg_m2": 0.0, "gear_ratio": 1.0}
    for key in allowed & set(raw):
        number = _number(raw[key])
        if number is None:
            raise SpecError(f"actuator.{key} must be a number, got {raw[key]!r}")
        values[key] = number
    return Actuator(**values)


def _assembly(raw: Any) -> Assembly:
    if not isinstance(raw, dict):
        raise SpecError("'assembly' must be a mapping {reference_pose: {joint: angle_rad, ...}}")
    unknown = sorted(set(raw) - {"reference_pose"})
    if unknown:
        raise SpecError(f"unknown assembly keys {unknown}; allowed: ['reference_pose']")
    pose = raw.get("reference_pose") or {}
    if not isinstance(pose, dict):
        raise SpecError("'assembly.reference_pose' must map joint names to angles [rad]")
    items = []
    for joint, raw_value in pose.items():
        value = _number(raw_value)
        if value is None:
            raise SpecError(
                f"assembly.reference_pose[{joint!r}] must be a number [rad or m], got {raw_value!r}"
            )
        if not math.isfinite(value):
            raise SpecError(f"assembly.reference_pose[{joint!r}] must be finite, got {value!r}")
        items.append((str(joint), float(value)))
    return Assembly(reference_pose=tuple(items))


@dataclass(frozen=True)
class ClosureSpec:
    """What turns a tree URDF back into a closed chain.

    Attributes:
        independent_joint: The joint whose angle is the independent coordinate θ.
        loops: Frame pairs whose origins must coincide.
        contact_frame: Frame where external (fingertip) forces act, or ``None``.
        human_joints: Joints where passive human torques act.
        actuator: Motor rotor inertia and gear ratio at the crank (none if omitted).
        assembly: Assembly guess / branch choice (the URDF zero pose if omitted).
    """

    independent_joint: str
    loops: tuple[Loop, ...]
    contact_frame: str | None = None
    human_joints: tuple[str, ...] = field(default_factory=tuple)
    actuator: Actuator | None = None
    assembly: Assembly | None = None

    @classmethod
    def from_dict(cls, data: Any) -> ClosureSpec:
        """Build a spec from parsed YAML, with errors that name the offending key."""
        if not isinstance(data, dict):
            raise SpecError("closure spec must be a mapping with keys independent_joint, loops")
        known = {
            "independent_joint",
            "loops",
            "contact_frame",
            "human_joints",
            "actuator",
            "assembly",
        }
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
            actuator=_actuator(data["actuator"]) if data.get("actuator") is not None else None,
            assembly=_assembly(data["assembly"]) if data.get("assembly") is not None else None,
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
        """Serialise in the canonical layout of docs/model/closure-spec.md."""
        lines = [f"independent_joint: {self.independent_joint}", "loops:"]
        for loop in self.loops:
            lines.append(
                f"  - {{name: {loop.name}, frame_a: {loop.frame_a}, frame_b: {loop.frame_b}}}"
            )
        if self.contact_frame is not None:
            lines.append(f"contact_frame: {self.contact_frame}")
        if self.human_joints:
            lines.append(f"human_joints: [{', '.join(self.human_joints)}]")
        if self.actuator is not None:
            lines.append(
                f"actuator: {{rotor_inertia_kg_m2: "
                f"{_yaml_float(self.actuator.rotor_inertia_kg_m2)}, "
                f"gear_ratio: {_yaml_float(self.actuator.gear_ratio)}}}"
            )
        if self.assembly is not None:
            pose = ", ".join(
                f"{joint}: {_yaml_float(value)}" for joint, value in self.assembly.reference_pose
            )
            lines.append(f"assembly: {{reference_pose: {{{pose}}}}}")
        return "\n".join(lines) + "\n"
