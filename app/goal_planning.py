"""Plan by goal: what the therapist wants per segment → the motor profile that achieves it.

A goal segment says what the therapist wants — reach a flexion angle at the MCP, PIP or
DIP (degrees), reach a whole-finger flexion as a percentage of the patient's passive ROM, or
hold a fingertip force against an object (N) — with ramp / hold / release / rest times. Each
goal is turned into one ramp–hold–release motor-torque segment by the inverse planner
(:func:`twin.analysis.inverse.plan_inverse`) within the patient's force, speed and ROM limits
(the speed limit being the lower of the patient's and the goal's speed cap); a goal that
cannot be met raises :class:`GoalInfeasible` naming the segment, the field and the binding
limit with numbers.

Whole-finger flexion: the device has one degree of freedom, so every crank angle θ sets all
three joints. The finger's flexion at θ is the mean over MCP, PIP and DIP of each joint's
position inside the patient's passive ROM (0 % = every joint at its ROM minimum, 100 % = at
its maximum); the goal is the crank angle where that mean equals the asked percentage, and
it is planned as the equivalent angle of the joint that moves most along the crank there.

Each goal is derived from the rest pose: segments end with a release and a rest, after which
the finger is back near rest; the whole plan is then simulated once (by the caller) and that
run is what is shown, with each goal's achieved value measured on it
(:func:`achieved_on_run`).

Degrees, N, s at this interface; SI inside the twin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from app.models import LIMITS, ContactScenario, FreeContact
from app.planning import DEG, FittedPatient, Planner
from patients.model import PatientPublic

__all__ = [
    "DerivedGoal",
    "FingerFlexionGoal",
    "FingertipForceGoal",
    "GoalInfeasible",
    "GoalPlanRequest",
    "JointAngleGoal",
    "achieved_on_run",
    "derive_segments",
    "describe_goal",
    "finger_flexion_percent",
    "joint_map",
]

#: Joints a therapist names.
JOINT_NAMES = {"mcp": "MCP", "pip": "PIP", "dip": "DIP"}
#: Shortest ramp the inverse planner accepts, s.
RAMP_MIN_S = 0.3
#: Longest ramp the planner may stretch to (for the speed cap), s.
RAMP_MAX_S = 8.0


class _Timing(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ramp_s: float = Field(
        default=2.0,
        ge=RAMP_MIN_S,
        le=RAMP_MAX_S,
        description="Time to reach the goal, s (0.3–8); lengthened if the speed cap needs it.",
    )
    hold_s: float = Field(default=3.0, ge=0.2, le=30.0, description="Hold time, s (0.2–30).")
    release_s: float = Field(
        default=2.0, ge=RAMP_MIN_S, le=30.0, description="Release time, s (0.3–30)."
    )
    rest_s: float = Field(default=2.0, ge=0.0, le=30.0, description="Rest after, s (0–30).")


class JointAngleGoal(_Timing):
    """Reach a flexion angle at one finger joint (its peak over the segment)."""

    kind: Literal["joint_angle"] = "joint_angle"
    joint: Literal["mcp", "pip", "dip"] = "pip"
    angle_deg: float = Field(ge=-60.0, le=130.0, description="Target flexion, deg (−60–130).")


class FingerFlexionGoal(_Timing):
    """Reach a whole-finger flexion, as % of the patient's passive ROM (0 % = extended)."""

    kind: Literal["finger_flexion"] = "finger_flexion"
    percent_rom: float = Field(ge=0.0, le=100.0, description="Finger flexion, % of ROM (0–100).")


class FingertipForceGoal(_Timing):
    """Hold a fingertip force against the object (needs an elastic object or isometric hold)."""

    kind: Literal["fingertip_force"] = "fingertip_force"
    force_n: float = Field(ge=0.1, le=40.0, description="Fingertip force, N (0.1–40).")


Goal = Annotated[
    JointAngleGoal | FingerFlexionGoal | FingertipForceGoal, Field(discriminator="kind")
]


class GoalPlanRequest(BaseModel):
    """A plan stated as goals, for one patient; derived, saved and simulated in one call."""

    model_config = ConfigDict(extra="forbid")
    patient_id: str = Field(min_length=1, max_length=64)
    name: str = Field(default="Goal plan", min_length=1, max_length=120)
    goals: list[Goal] = Field(
        min_length=1, max_length=int(LIMITS["segments_max"]), description="Ordered goal segments."
    )
    repetitions: int = Field(default=1, ge=1, le=int(LIMITS["repetitions_max"]))
    contact: ContactScenario = Field(default_factory=FreeContact)
    speed_cap_deg_s: float | None = Field(
        default=None,
        ge=5.0,
        le=360.0,
        description="Crank speed cap, deg/s (5–360); the patient's limit applies if lower.",
    )
    plan_id: int | None = Field(
        default=None, ge=1, le=2**62, description="Update this saved plan instead of a new one."
    )
    plan_version: int | None = Field(
        default=None, ge=1, le=2**31, description="Version the update is based on (409 if stale)."
    )


class GoalInfeasible(Exception):
    """A goal the patient's limits (or the device) do not allow.

    Attributes:
        index: 0-based goal index.
        field: The goal's field the refusal is about (``angle_deg``, ``percent_rom``,
            ``force_n``, ``ramp_s``) or ``contact``.
        binding: The binding limit (see :class:`twin.analysis.inverse.Infeasible`).
        value: What the goal needs, in ``unit``; ``None`` if unknown.
        limit: The limit, in ``unit``; ``None`` if unknown.
        unit: ``deg``, ``N``, ``deg/s``, ``N·m`` or ``""``.
        best: Best reachable target value inside the limits (deg or N), if known.
    """

    def __init__(
        self,
        index: int,
        field_name: str,
        message: str,
        binding: str,
        value: float | None = None,
        limit: float | None = None,
        unit: str = "",
        best: float | None = None,
    ) -> None:
        self.index = index
        self.field = field_name
        self.binding = binding
        self.value = value
        self.limit = limit
        self.unit = unit
        self.best = best
        super().__init__(message)


@dataclass
class DerivedGoal:
    """One goal turned into a motor segment.

    Attributes:
        segment: The plan segment (N·m, s), ready for :class:`app.models.Segment`.
        joint: The joint planned for (angle and flexion goals), else ``None``.
        target: The planned target: flexion of ``joint`` [deg] or fingertip force [N].
        unit: ``deg`` or ``N``.
        percent_rom: The asked finger flexion, % (flexion goals only).
        adjustments: What the planner changed, in words (e.g. a lengthened ramp).
    """

    segment: dict[str, float]
    joint: str | None
    target: float
    unit: str
    percent_rom: float | None = None
    adjustments: list[str] = field(default_factory=list)


def _round(x: float, digits: int = 3) -> float:
    return float(round(x, digits))


def describe_goal(goal: Any) -> str:
    """The goal in a therapist's words (degrees / % / N, seconds)."""
    t = (
        f"in {goal.ramp_s:g} s, hold {goal.hold_s:g} s, release {goal.release_s:g} s, "
        f"rest {goal.rest_s:g} s"
    )
    if goal.kind == "joint_angle":
        return f"{JOINT_NAMES[goal.joint]} to {goal.angle_deg:g}° {t}"
    if goal.kind == "finger_flexion":
        return f"finger flexion to {goal.percent_rom:g} % of ROM {t}"
    return f"fingertip force {goal.force_n:g} N {t}"


def _joint_column(mechanism: Any, joint: str) -> int:
    model = mechanism.model
    return int(model.joints[model.getJointId(joint)].idx_q)


def finger_flexion_percent(
    table: Any, rom_deg: dict[str, tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Finger flexion (% of passive ROM) along the crank grid.

    Args:
        table: The patient-fitted :class:`twin.TabulatedDynamics`.
        rom_deg: The patient's passive ROM per joint, deg.

    Returns:
        ``(theta_rad, percent, joints_deg)``: the grid [rad], the mean over joints of each
        joint's position in its ROM [%], and each joint's angle along the grid [deg].
    """
    grid = np.asarray(table.grid, dtype=float)
    q = table.configuration(grid)
    mech = table.mechanism
    joints = {
        j: np.degrees(q[:, _joint_column(mech, j)]) for j in mech.human_joints if j in rom_deg
    }
    parts = [
        (v - rom_deg[j][0]) / max(rom_deg[j][1] - rom_deg[j][0], 1e-9) for j, v in joints.items()
    ]
    percent = 100.0 * np.mean(parts, axis=0) if parts else np.zeros_like(grid)
    return grid, percent, joints


def _flexion_target(
    index: int,
    goal: FingerFlexionGoal,
    table: Any,
    rom_deg: dict[str, tuple[float, float]],
    theta0: float,
) -> tuple[str, float]:
    """The (joint, angle [deg]) equivalent to a finger-flexion goal along this device."""
    grid, percent, joints = finger_flexion_percent(table, rom_deg)
    p = goal.percent_rom
    lo, hi = float(percent.min()), float(percent.max())
    if not lo <= p <= hi:
        raise GoalInfeasible(
            index,
            "percent_rom",
            f"the fitted device moves the finger only between {max(lo, 0):.0f} % and "
            f"{min(hi, 100):.0f} % of the patient's ROM: {p:g} % is out of its reach",
            "device_range",
            p,
            hi if p > hi else lo,
            "%",
        )
    start = int(np.clip(np.searchsorted(grid, theta0), 0, len(grid) - 1))
    if percent[start] <= p:
        hits = np.nonzero(percent[start:] >= p)[0]
        k = start + int(hits[0])
    else:
        hits = np.nonzero(percent[: start + 1] <= p)[0]
        k = int(hits[-1])
    # plan on the joint that moves most per crank angle there (best resolved)
    k0, k1 = max(k - 1, 0), min(k + 1, len(grid) - 1)
    joint = max(joints, key=lambda j: abs(joints[j][k1] - joints[j][k0]))
    return joint, float(joints[joint][k])


def _plan_limits(
    patient: PatientPublic, fitted: FittedPatient, speed_cap_deg_s: float | None
) -> Any:
    from twin.analysis.inverse import PlanLimits

    speed = float(patient.limits.max_crank_speed_deg_s)
    if speed_cap_deg_s is not None:
        speed = min(speed, float(speed_cap_deg_s))
    return PlanLimits(
        max_fingertip_force=float(patient.limits.max_fingertip_force_n),
        max_cuff_force=float(patient.limits.max_cuff_force_n),
        max_crank_speed=speed / DEG,
        rom={j: (lo / DEG, hi / DEG) for j, (lo, hi) in fitted.rom_deg.items()},
        max_motor_torque=float(LIMITS["peak_torque_nm_abs_max"]),
    )


_GOAL_FIELD = {
    "joint_angle": "angle_deg",
    "finger_flexion": "percent_rom",
    "fingertip_force": "force_n",
}


def _refusal(
    index: int, goal: Any, exc: Any, joint: str | None, percent: float | None
) -> GoalInfeasible:
    """A :class:`GoalInfeasible` from the planner's ``Infeasible`` (units kept: deg, N…)."""
    binding = exc.binding
    field_name = _GOAL_FIELD[goal.kind]
    if binding == "contact":
        field_name = "contact"
    elif binding == "max_crank_speed":
        field_name = "ramp_s"
    message = str(exc)
    if percent is not None:
        message = f"finger flexion {percent:g} % of ROM: " + message
    value = None if math.isnan(exc.value) else float(exc.value)
    limit = None if math.isnan(exc.limit) else float(exc.limit)
    best = exc.best
    if best is not None and goal.kind != "fingertip_force":
        best = float(best) * DEG  # the planner reports a joint angle in rad
    return GoalInfeasible(index, field_name, message, binding, value, limit, exc.unit, best)


def derive_segments(
    planner: Planner,
    patient: PatientPublic,
    goals: list[Any],
    contact: dict[str, Any],
    speed_cap_deg_s: float | None,
) -> list[DerivedGoal]:
    """Each goal as a ramp–hold–release motor segment within the patient's limits.

    Args:
        planner: The service's planner (fitted device and tabulation caches).
        patient: ``patients.model.PatientPublic``.
        goals: The request's goals (:class:`JointAngleGoal`, … ).
        contact: Contact scenario (API units).
        speed_cap_deg_s: Crank speed cap [deg/s], or ``None`` for the patient's limit.

    Returns:
        One :class:`DerivedGoal` per goal, in order.

    Raises:
        GoalInfeasible: The first goal that cannot be met, naming the binding limit.
    """
    from twin import TwinError
    from twin.analysis.inverse import Infeasible, Target, plan_inverse, rest_crank_angle

    fitted = planner.fitted(patient)
    limits = _plan_limits(patient, fitted, speed_cap_deg_s)
    out: list[DerivedGoal] = []
    with fitted.lock:
        table, _ = planner.tabulated(fitted, contact)
        theta0 = rest_crank_angle(table)
        for index, goal in enumerate(goals):
            joint: str | None = None
            percent: float | None = None
            if goal.kind == "joint_angle":
                joint = goal.joint
                target = Target.joint_angle(joint, goal.angle_deg / DEG)
                value, unit = float(goal.angle_deg), "deg"
            elif goal.kind == "finger_flexion":
                percent = goal.percent_rom
                joint, value = _flexion_target(index, goal, table, fitted.rom_deg, theta0)
                target = Target.joint_angle(joint, value / DEG)
                unit = "deg"
            else:
                target = Target.fingertip_force(goal.force_n)
                value, unit = float(goal.force_n), "N"
            try:
                plan = plan_inverse(
                    table,
                    target,
                    limits,
                    theta0,
                    hold=goal.hold_s,
                    rest=goal.rest_s,
                    ramp_bounds=(goal.ramp_s, max(goal.ramp_s, RAMP_MAX_S)),
                )
            except Infeasible as exc:
                raise _refusal(index, goal, exc, joint, percent) from exc
            except TwinError as exc:  # e.g. the run left the table: say so at the goal
                raise GoalInfeasible(
                    index,
                    _GOAL_FIELD[goal.kind],
                    f"the twin cannot plan this goal for this patient: {exc}",
                    "twin_error",
                ) from exc
            p = plan.profile
            adjustments = []
            if p.ramp_up > goal.ramp_s + 1e-6:
                adjustments.append(
                    f"ramp lengthened from {goal.ramp_s:g} s to {p.ramp_up:.1f} s to keep the "
                    f"crank under {limits.max_crank_speed * DEG:.0f}°/s"
                )
            segment = {
                "peak_torque_nm": _round(p.peak_torque, 5),
                "ramp_up_s": _round(p.ramp_up, 2),
                "hold_s": _round(goal.hold_s, 2),
                "ramp_down_s": _round(max(goal.release_s, 0.0), 2),
                "rest_s": _round(goal.rest_s, 2),
            }
            out.append(DerivedGoal(segment, joint, value, unit, percent, adjustments))
    return out


def achieved_on_run(derived: list[DerivedGoal], result: dict[str, Any]) -> list[dict[str, Any]]:
    """Each goal's achieved value on the simulated run (first repetition).

    Args:
        derived: The derived goals, in plan order.
        result: The simulation's ``result`` (``series`` in deg, N, s).

    Returns:
        Per goal ``{target, achieved, unit, error, joint}``: the joint's peak flexion in the
        segment's ramp + hold window [deg], or the fingertip force at the end of the hold
        [N]; ``achieved`` is ``None`` when the run stopped before the segment.
    """
    series = result["series"]
    t = np.asarray(series["time_s"], dtype=float)
    out = []
    start = 0.0
    for d in derived:
        s = d.segment
        end_hold = start + s["ramp_up_s"] + s["hold_s"]
        window = (t >= start) & (t <= end_hold + 1e-9)
        achieved: float | None = None
        if window.any() and t[-1] >= end_hold - 1e-6:
            if d.unit == "deg" and d.joint is not None:
                ys = np.asarray(series["joint_angles_deg"][d.joint], dtype=float)[window]
                achieved = float(ys.max() if d.target >= ys[0] else ys.min())
            else:
                ys = np.asarray(series["fingertip_force_n"], dtype=float)[window]
                achieved = float(ys[-1])
        out.append(
            {
                "joint": d.joint,
                "target": d.target,
                "percent_rom": d.percent_rom,
                "achieved": None if achieved is None else _round(achieved, 2),
                "unit": d.unit,
                "error": None if achieved is None else _round(achieved - d.target, 2),
                "segment": s,
                "adjustments": d.adjustments,
            }
        )
        start = end_hold + s["ramp_down_s"] + s["rest_s"]
    return out


def joint_map(planner: Planner, patient: PatientPublic, points: int = 121) -> dict[str, Any]:
    """The finger joints along the fitted device's crank range (free motion), in degrees.

    Lets the page speak of device positions in finger terms ("the object touches when the
    PIP is at 60°") and convert them to the crank angle the contact scenarios take.

    Args:
        planner: The service's planner (fitted device and tabulation caches).
        patient: ``patients.model.PatientPublic``.
        points: Samples along the crank range.

    Returns:
        ``{crank_angle_deg, joint_angles_deg: {joint: [...]}, rest_crank_angle_deg,
        patient_version}``.
    """
    from twin.analysis.inverse import rest_crank_angle

    fitted = planner.fitted(patient)
    with fitted.lock:
        table, _ = planner.tabulated(fitted, {"kind": "free"})
        low, high = table.theta_range
        theta = np.linspace(low, high, int(points))
        q = table.configuration(theta)
        rest = rest_crank_angle(table)
        mech = table.mechanism
        joints = {
            j: [round(float(v), 2) for v in np.degrees(q[:, _joint_column(mech, j)])]
            for j in mech.human_joints
        }
    return {
        "crank_angle_deg": [round(float(v), 3) for v in np.degrees(theta)],
        "joint_angles_deg": joints,
        "rest_crank_angle_deg": round(float(rest) * DEG, 3),
        "patient_version": int(patient.version),
    }
