"""URDF text checked before Pinocchio sees it: every number parses, nothing is dropped silently.

urdfdom (behind ``pin.buildModelFromXML``) drops an inertia it cannot parse with a line on
stderr and keeps the link's mass, and reads a ``<limit effort=… velocity=…/>`` without
``lower``/``upper`` (what Onshape exports) as the range [0, 0]. :func:`check_urdf` parses
the XML with :mod:`xml.etree` first and raises :class:`~twin.exceptions.SpecError` naming
the link or joint and the field for every number in ``<inertial>``, ``<origin>``,
``<axis>``, ``<limit>`` and ``<dynamics>``; it also reports which joints' limits are
absent (unbounded) so the mechanism treats them alike for the crank and the dependent joints.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

from .exceptions import SpecError

__all__ = ["JointFacts", "UrdfFacts", "check_urdf"]

_INERTIA = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
_ONE_DOF = {"revolute", "continuous", "prismatic"}


@dataclass(frozen=True)
class JointFacts:
    """What the URDF says about one joint.

    Attributes:
        name: Joint name.
        kind: URDF type (revolute, continuous, prismatic, fixed, …).
        bounded: Whether the joint has a position range (``lower`` and ``upper`` given on a
            revolute or prismatic joint); ``False`` means unbounded.
        damping: ``<dynamics damping>`` [N·m·s/rad or N·s/m] (0 if absent).
        friction: ``<dynamics friction>`` [N·m or N] (0 if absent).
    """

    name: str
    kind: str
    bounded: bool
    damping: float = 0.0
    friction: float = 0.0


@dataclass(frozen=True)
class UrdfFacts:
    """The checked URDF: joint facts by name."""

    joints: dict[str, JointFacts] = field(default_factory=dict)


def _numbers(element: ET.Element, attribute: str, count: int, where: str) -> list[float] | None:
    text = element.get(attribute)
    if text is None:
        return None
    parts = text.split()
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise SpecError(
            f"{where}: <{element.tag} {attribute}={text!r}> is not {count} finite number"
            + ("s" if count > 1 else "")
        )
    return values


def _origin(parent: ET.Element, where: str) -> None:
    origin = parent.find("origin")
    if origin is not None:
        _numbers(origin, "xyz", 3, where)
        _numbers(origin, "rpy", 3, where)


def _link(link: ET.Element) -> None:
    name = link.get("name", "?")
    inertial = link.find("inertial")
    if inertial is None:
        return
    where = f"link {name!r} <inertial>"
    _origin(inertial, where)
    mass_element = inertial.find("mass")
    mass = 0.0
    if mass_element is not None:
        values = _numbers(mass_element, "value", 1, where)
        if values is None:
            raise SpecError(f"{where}: <mass> has no 'value'")
        mass = values[0]
        if mass < 0:
            raise SpecError(f"{where}: mass {mass!r} kg is negative")
    inertia = inertial.find("inertia")
    if inertia is None:
        if mass > 0:
            raise SpecError(
                f"{where}: mass {mass:g} kg but no <inertia> (ixx … izz) — a link with mass "
                "needs its rotational inertia; give <inertia ixx=… ixy=… ixz=… iyy=… iyz=… "
                "izz=…/> (all 0 for a point mass)"
            )
        return
    for attribute in _INERTIA:
        if inertia.get(attribute) is None:
            raise SpecError(f"{where}: <inertia> lacks {attribute!r} (needs {', '.join(_INERTIA)})")
        _numbers(inertia, attribute, 1, where)


def _joint(joint: ET.Element) -> JointFacts:
    name = joint.get("name", "?")
    kind = joint.get("type", "?")
    where = f"joint {name!r}"
    _origin(joint, where)
    axis = joint.find("axis")
    if axis is not None:
        xyz = _numbers(axis, "xyz", 3, where)
        if xyz is not None and kind in _ONE_DOF and math.hypot(*xyz) == 0.0:
            raise SpecError(f"{where}: <axis xyz='0 0 0'> has no direction")
    bounded = False
    limit = joint.find("limit")
    if limit is None and kind in ("revolute", "prismatic"):
        raise SpecError(
            f"{where} is {kind} without <limit>: give <limit lower=… upper=… effort=… "
            "velocity=…/>, or <limit effort=… velocity=…/> for an unbounded joint"
            + (", or make it continuous" if kind == "revolute" else "")
        )
    if limit is not None:
        values = {}
        for attribute in ("lower", "upper", "effort", "velocity"):
            number = _numbers(limit, attribute, 1, where)
            if number is not None:
                values[attribute] = number[0]
        if kind in ("revolute", "prismatic") and ("lower" in values or "upper" in values):
            lower = values.get("lower", 0.0)
            upper = values.get("upper", 0.0)
            if upper < lower:
                raise SpecError(
                    f"{where}: <limit lower={lower!r} upper={upper!r}> has upper < lower"
                )
            if upper == lower:
                raise SpecError(
                    f"{where}: <limit> gives the range [{lower!r}, {upper!r}], which leaves the "
                    "joint no motion; remove lower/upper for an unbounded joint, make it a "
                    "fixed joint, or give its real range"
                )
            bounded = True
    dynamics = joint.find("dynamics")
    damping = friction = 0.0
    if dynamics is not None:
        for attribute in ("damping", "friction"):
            number = _numbers(dynamics, attribute, 1, where)
            if number is not None:
                if number[0] < 0:
                    raise SpecError(f"{where}: <dynamics {attribute}={number[0]!r}> is negative")
                if attribute == "damping":
                    damping = number[0]
                else:
                    friction = number[0]
    return JointFacts(name, kind, bounded, damping, friction)


def check_urdf(urdf_xml: str) -> UrdfFacts:
    """Check every number of a URDF and collect its joints' limits and dynamics.

    Args:
        urdf_xml: The URDF text.

    Returns:
        The joint facts (unbounded joints, ``<dynamics>`` values).

    Raises:
        SpecError: Malformed XML, or a number that does not parse, naming the link or joint
            and the field; a link with mass but no inertia; a zero-width joint range.
    """
    try:
        root = ET.fromstring(urdf_xml)
    except ET.ParseError as error:
        raise SpecError(f"URDF is not well-formed XML: {error}") from error
    if root.tag != "robot":
        raise SpecError(f"URDF root element is <{root.tag}>, expected <robot>")
    for link in root.iter("link"):
        _link(link)
    joints = {}
    for joint in root.iter("joint"):
        if joint.get("type") is None:
            continue  # e.g. a <joint> inside a <transmission>
        facts = _joint(joint)
        joints[facts.name] = facts
    return UrdfFacts(joints)
