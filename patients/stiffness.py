"""Passive stiffness per joint: the measured fit, or the documented literature prior.

A joint with a measured fit (:class:`patients.model.DoubleExponentialFit` or
:class:`patients.model.ExponentialFit`) uses it. A joint without one uses the healthy fit
of :data:`patients.literature.HEALTHY_PASSIVE` scaled by the Modified Ashworth prior of
:data:`patients.literature.ASHWORTH_PRIOR` (PMC7775510): the moment is multiplied by the
grade's stiffness factor and, from MAS 1+ on, every joint's rest angle is shifted by the
number of degrees that moves the MCP rest angle to the grade's value. This is a planning
prior, never clinical truth.
"""

from __future__ import annotations

from dataclasses import dataclass

from patients.literature import (
    ASHWORTH_PRIOR,
    DEFAULT_DAMPING_NMS_PER_RAD,
    HEALTHY_PASSIVE,
    JOINTS,
    Joint,
    rest_angle_deg,
)
from patients.model import DoubleExponentialFit, ExponentialFit, PatientData

__all__ = ["ResolvedPassive", "prior_fit", "resolve_passive"]


@dataclass(frozen=True, slots=True)
class ResolvedPassive:
    """The passive model used for one joint and where it comes from.

    Attributes:
        joint: ``mcp``, ``pip`` or ``dip``.
        fit: The parameters (degrees, N·mm, N·m·s/rad).
        measured: ``True`` for a patient measurement, ``False`` for the prior.
        source: One sentence for the UI.
    """

    joint: Joint
    fit: DoubleExponentialFit | ExponentialFit
    measured: bool
    source: str


def prior_fit(joint: Joint, ashworth: str) -> DoubleExponentialFit:
    """The prior double-exponential fit for ``joint`` at Modified Ashworth ``ashworth``.

    Args:
        joint: ``mcp``, ``pip`` or ``dip``.
        ashworth: ``0``, ``1``, ``1+``, ``2``, ``3`` or ``4``.

    Returns:
        Healthy fit × the grade's stiffness factor, rest angle shifted as documented.
    """
    prior = ASHWORTH_PRIOR[ashworth]  # type: ignore[index]
    shift = 0.0
    if prior.mcp_rest_deg is not None:
        shift = max(0.0, prior.mcp_rest_deg - rest_angle_deg(HEALTHY_PASSIVE["mcp"]))
    p = HEALTHY_PASSIVE[joint].scaled(prior.stiffness_factor, shift)
    return DoubleExponentialFit(
        form="double_exponential",
        a_nmm=p.a_nmm,
        b_per_deg=p.b_per_deg,
        c_nmm=p.c_nmm,
        d_per_deg=p.d_per_deg,
        e_deg=p.e_deg,
        f_deg=p.f_deg,
        damping_nms_per_rad=DEFAULT_DAMPING_NMS_PER_RAD,
    )


def resolve_passive(data: PatientData) -> dict[Joint, ResolvedPassive]:
    """Passive model per joint for this profile (measured, else the prior).

    Args:
        data: The patient profile.

    Returns:
        ``{"mcp": ..., "pip": ..., "dip": ...}``.
    """
    out: dict[Joint, ResolvedPassive] = {}
    note = ASHWORTH_PRIOR[data.ashworth].note
    for joint in JOINTS:
        measured = getattr(data.passive, joint)
        if measured is not None:
            out[joint] = ResolvedPassive(joint, measured, True, "measured for this patient")
            continue
        basis = "assumed DIP fit (see patients.literature)" if joint == "dip" else "published fit"
        out[joint] = ResolvedPassive(
            joint,
            prior_fit(joint, data.ashworth),
            False,
            f"literature prior for planning, not a measurement: {note}; {basis}",
        )
    return out
