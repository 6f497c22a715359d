"""Inverse planning: the ramp–hold–release plan that reaches a target within every limit.

Targets: reach a human joint flexion angle (the joint's extreme over the run, so the
target is never overshot by more than the tolerance), or hold a fingertip force (the force
at the end of the hold; needs a contact model in the table). Limits: fingertip force, cuff
force (each loop), crank speed, and each joint's range of motion.

Method, on the tabulated twin (every evaluation is one :func:`twin.simulate` run):

1. static guess: the crank angle θ* where the target is met, from the table's
   interpolants, and the torque that holds it statically, G(θ*) + P(θ*) + contact;
2. ramp times from the speed limit (a quasi-static ramp moves the crank at about
   Δθ / ramp), hold and release as asked;
3. a safeguarded secant (Illinois) search on the peak torque until the simulated run meets
   the target within its tolerance — a jump of the achieved value across the target
   (snap-through of the linkage, or the end stop) is reported, not papered over;
4. the run found is checked against every limit: too fast → the ramps are stretched and
   the search repeated; any other limit → :class:`Infeasible` names it with the numbers,
   and with the best the patient can reach inside all limits when that is cheap to find.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..exceptions import SpecError, TwinError
from ..profiles import RampHoldRelease
from ..simulate import Trajectory, simulate
from ..tabulated import TabulatedDynamics

__all__ = [
    "Infeasible",
    "InversePlan",
    "PlanLimits",
    "Target",
    "limit_report",
    "plan_inverse",
    "rest_crank_angle",
]


@dataclass(frozen=True)
class PlanLimits:
    """Limits a plan must respect (SI).

    Attributes:
        max_fingertip_force: [N].
        max_cuff_force: Largest force on any cuff [N].
        max_crank_speed: [rad/s].
        rom: Allowed range per human joint ``{joint: (low, high)}`` [rad].
        max_motor_torque: The motor's limit [N·m].
    """

    max_fingertip_force: float = math.inf
    max_cuff_force: float = math.inf
    max_crank_speed: float = math.inf
    rom: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    max_motor_torque: float = 1.0


@dataclass(frozen=True)
class Target:
    """What the plan must achieve.

    Attributes:
        kind: ``"joint_angle"`` or ``"fingertip_force"``.
        value: Flexion angle [rad] or force [N].
        joint: Human joint for an angle target.
        tolerance: Accepted error [rad] or [N].
    """

    kind: str
    value: float
    joint: str | None = None
    tolerance: float = math.radians(1.0)

    @classmethod
    def joint_angle(cls, joint: str, angle: float, tolerance: float = math.radians(1.0)) -> Target:
        """Reach ``angle`` [rad] of flexion at ``joint`` (± ``tolerance`` [rad])."""
        return cls("joint_angle", float(angle), joint, float(tolerance))

    @classmethod
    def fingertip_force(cls, force: float, tolerance: float = 0.1) -> Target:
        """Hold a fingertip force ``force`` [N] (± ``tolerance`` [N]) at the end of the hold."""
        return cls("fingertip_force", float(force), None, float(tolerance))

    @property
    def angle_joint(self) -> str:
        """The human joint of an angle target.

        Raises:
            SpecError: Not an angle target with a joint (make one with :meth:`joint_angle`).
        """
        if self.kind != "joint_angle" or self.joint is None:
            raise SpecError(
                f"target {self.kind!r} has no joint: make an angle target with "
                "Target.joint_angle(joint, angle)"
            )
        return self.joint

    def describe(self, value: float | None = None) -> str:
        """The target (or ``value`` in its units) in words, degrees/N."""
        v = self.value if value is None else value
        if self.kind == "joint_angle":
            return f"{(self.joint or '').upper()} {math.degrees(v):.1f}°"
        return f"fingertip force {v:.2f} N"


class Infeasible(TwinError):
    """No ramp–hold–release plan reaches the target within the limits.

    Attributes:
        binding: The limit that makes it infeasible (``max_fingertip_force``,
            ``max_cuff_force``, ``max_crank_speed``, ``rom:<joint>``, ``max_motor_torque``,
            ``device_range``, ``contact``, ``snap_through``).
        value: What the plan would need or produce, in ``unit``.
        limit: The limit, in ``unit``.
        unit: Unit of ``value`` and ``limit`` (N, deg, deg/s, N·m).
        best: The best value of the target reachable inside every limit, when known.
    """

    def __init__(
        self,
        binding: str,
        message: str,
        value: float = math.nan,
        limit: float = math.nan,
        unit: str = "",
        best: float | None = None,
    ):
        self.binding = binding
        self.value = float(value)
        self.limit = float(limit)
        self.unit = unit
        self.best = best
        super().__init__(message)


@dataclass
class InversePlan:
    """A plan found by :func:`plan_inverse` and the run that verifies it.

    Attributes:
        profile: The plan.
        theta0: Initial crank angle [rad].
        achieved: Achieved target value [rad] or [N].
        trajectory: The verifying run (:func:`twin.simulate` on the table).
        peaks: Peak fingertip force [N], cuff force [N], crank speed [rad/s] and joint
            ranges [rad] of that run.
        evaluations: Simulations used.
        compute_s: Wall time [s].
    """

    profile: RampHoldRelease
    theta0: float
    achieved: float
    trajectory: Trajectory = field(repr=False)
    peaks: dict
    evaluations: int
    compute_s: float


def rest_crank_angle(table: TabulatedDynamics) -> float:
    """Stable rest crank angle at zero motor torque [rad] (nearest the straight finger).

    θ̈(θ, 0, 0) changes sign from + to − there; the straight finger (0, clipped to the
    table) when there is no such point.
    """
    grid = np.asarray(table.grid)
    acc = table.acceleration_array(grid, np.zeros_like(grid), np.zeros_like(grid))
    crossings = np.nonzero((acc[:-1] > 0.0) & (acc[1:] <= 0.0))[0]
    if not len(crossings):
        return float(np.clip(0.0, grid[0], grid[-1]))
    k = int(crossings[np.argmin(np.abs(grid[crossings]))])
    a0, a1 = acc[k], acc[k + 1]
    return float(grid[k] + (grid[k + 1] - grid[k]) * a0 / (a0 - a1))


def limit_report(trajectory: Trajectory) -> dict:
    """Peaks of a run: fingertip force [N], cuff force [N], crank speed [rad/s], joints [rad]."""
    cuffs = trajectory.cuff_force_norms
    return {
        "fingertip_force": float(trajectory.fingertip_force_norm.max()),
        "cuff_force": float(cuffs.max()) if cuffs.size else 0.0,
        "cuff_force_per_loop": cuffs.max(axis=0).tolist() if cuffs.size else [],
        "crank_speed": float(np.abs(trajectory.crank_velocity).max()),
        "joint_range": {
            j: (float(trajectory.joint_angles[j].min()), float(trajectory.joint_angles[j].max()))
            for j in trajectory.human_joints
        },
        "termination": trajectory.termination,
    }


class _Evaluator:
    """Runs the plan for a peak torque and measures the target (counts simulations)."""

    def __init__(self, table, target, theta0, timing, dt, direction):
        self.table, self.target, self.theta0, self.dt = table, target, theta0, dt
        self.timing = timing  # (ramp_up, hold, ramp_down, rest) [s]
        self.direction = direction  # +1: the target lies above the start value, −1 below
        self.count = 0
        self.runs: dict[float, tuple[float, Trajectory]] = {}

    def profile(self, torque: float) -> RampHoldRelease:
        ramp_up, hold, ramp_down, rest = self.timing
        return RampHoldRelease(torque, ramp_up, hold, ramp_down, rest=rest)

    def __call__(self, torque: float) -> tuple[float, Trajectory]:
        if torque in self.runs:
            return self.runs[torque]
        profile = self.profile(torque)
        traj = simulate(self.table, profile, profile.duration, self.dt, theta0=self.theta0)
        self.count += 1
        result = (self.measure(traj, profile), traj)
        self.runs[torque] = result
        return result

    def measure(self, traj: Trajectory, profile: RampHoldRelease) -> float:
        if self.target.kind == "joint_angle":
            angles = traj.joint_angles[self.target.joint]
            if traj.termination:  # end stop: beyond anything the target can ask
                return math.copysign(math.inf, self.direction)
            return float(angles.max() if self.direction > 0 else angles.min())
        end_of_hold = profile.ramp_up + profile.hold
        k = min(round(end_of_hold / self.dt), len(traj.time) - 1)
        if traj.termination and len(traj.time) - 1 < round(end_of_hold / self.dt):
            return math.inf
        return float(traj.fingertip_force_norm[k])


def _static_guess(table: TabulatedDynamics, target: Target, theta0: float) -> tuple[float, float]:
    """(θ* [rad], static holding torque [N·m]) for the target, from the interpolants."""
    grid = np.asarray(table.grid)
    rhs = table.rhs_channels(grid)
    static = rhs[:, 2] + rhs[:, 3]
    if table.dynamics.has_contact:
        depth, slope = rhs[:, 5], rhs[:, 6]
        static = static + table.dynamics.contact.stiffness * np.maximum(depth, 0.0) * slope
    mech = table.mechanism
    if target.kind == "joint_angle":
        column = mech.model.joints[mech.model.getJointId(target.joint)].idx_q
        values = table.configuration(grid)[:, column]
    else:
        values = np.linalg.norm(table.fingertip_force(grid, np.zeros_like(grid)), axis=1)
    above = values >= target.value
    start = int(np.clip(np.searchsorted(grid, theta0), 0, len(grid) - 1))
    if values[start] < target.value:  # move up the crank range
        hits = np.nonzero(above[start:])[0]
        k = start + int(hits[0]) if len(hits) else None
    else:
        hits = np.nonzero(~above[: start + 1])[0]
        k = int(hits[-1]) if len(hits) else None
    if k is None:
        return math.nan, math.nan
    return float(grid[k]), float(static[k])


def plan_inverse(
    table: TabulatedDynamics,
    target: Target,
    limits: PlanLimits,
    theta0: float | None = None,
    hold: float = 2.0,
    rest: float = 0.5,
    ramp_bounds: tuple[float, float] = (0.3, 8.0),
    dt: float = 1e-3,
) -> InversePlan:
    """Find the ramp–hold–release plan that meets ``target`` within ``limits``.

    Args:
        table: The patient-fitted tabulated twin (with the session's contact model).
        target: What to reach.
        limits: What not to exceed.
        theta0: Initial crank angle [rad] (default: the rest angle at zero torque).
        hold: Plateau time [s].
        rest: Zero-torque time after the release [s].
        ramp_bounds: Shortest and longest ramp [s] (the ramps follow the speed limit).
        dt: Integration step [s].

    Returns:
        The plan and its verifying run.

    Raises:
        Infeasible: Names the binding limit, with numbers.
        SpecError: Bad target (unknown joint, …).
    """
    started = time.perf_counter()
    mech = table.mechanism
    if target.kind not in ("joint_angle", "fingertip_force"):
        raise SpecError(f"target kind must be joint_angle or fingertip_force, not {target.kind!r}")
    if not (math.isfinite(target.value) and target.tolerance > 0):
        raise SpecError("target value must be finite and its tolerance > 0")
    if not (hold > 0 and rest >= 0 and 0 < ramp_bounds[0] <= ramp_bounds[1] and 0 < dt <= 0.01):
        raise SpecError(
            f"need hold > 0 s, rest ≥ 0 s, 0 < shortest ≤ longest ramp and 0 < dt ≤ 10 ms; got "
            f"hold={hold!r}, rest={rest!r}, ramp_bounds={ramp_bounds!r}, dt={dt!r}"
        )
    if target.kind == "joint_angle" and target.joint not in mech.human_joints:
        raise SpecError(f"target joint {target.joint!r} not in {list(mech.human_joints)}")
    _precheck(table, target, limits)
    theta0 = rest_crank_angle(table) if theta0 is None else float(theta0)
    theta_star, torque_star = _static_guess(table, target, theta0)
    if not math.isfinite(theta_star):
        raise _out_of_reach(table, target)
    start_value = _start_value(table, target, theta0)
    direction = 1.0 if target.value >= start_value else -1.0
    evaluator = _Evaluator(table, target, theta0, (0.0, hold, 0.0, rest), dt, direction)
    if abs(target.value - start_value) <= target.tolerance:
        torque_star = 0.0
    speed = limits.max_crank_speed
    travel = abs(theta_star - theta0)
    ramp = ramp_bounds[0] if not math.isfinite(speed) else 2.0 * travel / speed
    ramp = float(np.clip(ramp, *ramp_bounds))
    for _ in range(6):
        evaluator.timing = (ramp, hold, ramp, rest)
        evaluator.runs.clear()
        torque, value, traj = _solve(evaluator, target, torque_star, limits)
        peaks = limit_report(traj)
        if peaks["crank_speed"] <= speed:
            break
        if ramp >= ramp_bounds[1] - 1e-9:
            raise Infeasible(
                "max_crank_speed",
                f"reaching {target.describe()} moves the crank at "
                f"{math.degrees(peaks['crank_speed']):.0f} deg/s even with {ramp:.1f} s ramps, "
                f"above the limit {math.degrees(speed):.0f} deg/s",
                math.degrees(peaks["crank_speed"]),
                math.degrees(speed),
                "deg/s",
            )
        ramp = float(min(ramp_bounds[1], ramp * 1.15 * peaks["crank_speed"] / speed))
        torque_star = torque
    else:  # pragma: no cover - six stretches always reach the ramp bound first
        raise Infeasible("max_crank_speed", "the crank-speed limit cannot be met")
    _check_limits(evaluator, target, limits, torque, peaks)
    return InversePlan(
        profile=evaluator.profile(torque),
        theta0=theta0,
        achieved=value,
        trajectory=traj,
        peaks=peaks,
        evaluations=evaluator.count,
        compute_s=time.perf_counter() - started,
    )


def _start_value(table: TabulatedDynamics, target: Target, theta0: float) -> float:
    mech = table.mechanism
    if target.kind == "joint_angle":
        q = table.configuration(np.array([theta0]))[0]
        return float(mech.joint_angle(q, target.angle_joint))
    return float(np.linalg.norm(table.fingertip_force(np.array([theta0]), np.zeros(1))[0]))


def _precheck(table: TabulatedDynamics, target: Target, limits: PlanLimits) -> None:
    if target.kind == "joint_angle" and target.angle_joint in limits.rom:
        low, high = limits.rom[target.angle_joint]
        if not low - 1e-9 <= target.value <= high + 1e-9:
            bound = high if target.value > high else low
            raise Infeasible(
                f"rom:{target.joint}",
                f"the target {target.describe()} is outside the patient's passive ROM of the "
                f"{target.angle_joint.upper()} ({math.degrees(low):.0f}–{math.degrees(high):.0f}°)",
                math.degrees(target.value),
                math.degrees(bound),
                "deg",
            )
    if target.kind == "fingertip_force":
        if not table.dynamics.has_contact:
            raise Infeasible(
                "contact",
                "a fingertip force can only be held against an object: the session's contact "
                "is free motion (choose an elastic object or an isometric hold)",
            )
        if target.value > limits.max_fingertip_force:
            raise Infeasible(
                "max_fingertip_force",
                f"the target fingertip force {target.value:.2f} N is above the patient's limit "
                f"{limits.max_fingertip_force:.2f} N",
                target.value,
                limits.max_fingertip_force,
                "N",
            )


def _out_of_reach(table: TabulatedDynamics, target: Target) -> Infeasible:
    grid = np.asarray(table.grid)
    mech = table.mechanism
    if target.kind == "joint_angle":
        column = mech.model.joints[mech.model.getJointId(target.joint)].idx_q
        values = np.degrees(table.configuration(grid)[:, column])
        return Infeasible(
            "device_range",
            f"the fitted device moves the {target.angle_joint.upper()} only between "
            f"{values.min():.1f}° and {values.max():.1f}°: {target.describe()} is out of its "
            "reach",
            math.degrees(target.value),
            float(values.max() if math.degrees(target.value) > values.max() else values.min()),
            "deg",
        )
    forces = np.linalg.norm(table.fingertip_force(grid, np.zeros_like(grid)), axis=1)
    return Infeasible(
        "device_range",
        f"the contact gives at most {forces.max():.2f} N over the crank range: "
        f"{target.describe()} is out of reach",
        target.value,
        float(forces.max()),
        "N",
    )


def _solve(evaluator: _Evaluator, target: Target, guess: float, limits: PlanLimits):
    """Regula falsi (Illinois) on the peak torque; returns (torque, value, run).

    The bracket is [torque where the target is not reached, torque where it is passed];
    an end stop counts as passed. When the bracket shrinks below 1e-4 of the torque while
    the achieved value still jumps across the target, the target is not reachable stably.
    """
    cap = limits.max_motor_torque
    f = _residual_function(evaluator, target)
    direction = evaluator.direction
    short, f_short = 0.0, f(0.0)  # "short" side: target not reached (f·direction < 0)
    if abs(f_short) <= target.tolerance:
        value, traj = evaluator(0.0)
        return 0.0, value, traj
    guess = guess if math.isfinite(guess) and guess * direction > 0 else 0.05 * direction
    over = float(np.clip(guess, -cap, cap))
    f_over = f(over)
    while f_over * direction < 0 and abs(f_over) > target.tolerance:
        short, f_short = over, f_over
        over = float(np.clip(over * 1.6, -cap, cap))
        if over == short:
            raise Infeasible(
                "max_motor_torque",
                f"the motor's {cap:.2f} N·m limit does not reach {target.describe()} "
                f"(it gives {target.describe(evaluator(over)[0])})",
                abs(over),
                cap,
                "N·m",
            )
        f_over = f(over)
    w_short, w_over = f_short, f_over  # Illinois weights
    for _ in range(60):
        for torque, residual in ((over, f_over), (short, f_short)):
            if abs(residual) <= target.tolerance:
                value, traj = evaluator(torque)
                return torque, value, traj
        if abs(over - short) <= 1e-4 * max(abs(over), 1e-3):
            raise Infeasible(
                "snap_through",
                f"{target.describe()} cannot be held stably: between {min(short, over):.4f} "
                f"and {max(short, over):.4f} N·m the run jumps from "
                f"{target.describe(evaluator(short)[0])} to "
                f"{_described(target, evaluator(over)[0])} (the linkage and passive torques "
                "pass a maximum there)",
                target.value,
            )
        if math.isfinite(w_over):
            t = over - w_over * (over - short) / (w_over - w_short)
            if not min(short, over) < t < max(short, over):
                t = 0.5 * (short + over)
        else:
            t = 0.5 * (short + over)
        ft = f(t)
        if ft * direction < 0:
            short, f_short, w_short = t, ft, ft
            w_over *= 0.5
        else:
            over, f_over, w_over = t, ft, ft
            w_short *= 0.5
    raise Infeasible(  # pragma: no cover - the bracket always shrinks first
        "snap_through", f"no converged plan for {target.describe()}"
    )


def _described(target: Target, value: float) -> str:
    return target.describe(value) if math.isfinite(value) else "the crank's end stop"


def _residual_function(evaluator: _Evaluator, target: Target):
    def f(torque: float) -> float:
        value = evaluator(torque)[0]
        return value - target.value if math.isfinite(value) else value

    return f


def _check_limits(
    evaluator: _Evaluator, target: Target, limits: PlanLimits, torque: float, peaks: dict
) -> None:
    checks = [
        (
            "max_fingertip_force",
            "fingertip force",
            peaks["fingertip_force"],
            limits.max_fingertip_force,
        ),
        ("max_cuff_force", "cuff force", peaks["cuff_force"], limits.max_cuff_force),
    ]
    unit = "N"
    for binding, label, value, limit in checks:
        if value > limit:
            best = _best_within(evaluator, target, torque, lambda p, k=binding: _peak(p, k), limit)
            best_text = (
                f"; the most reachable within the limit is {target.describe(best)}"
                if best is not None
                else ""
            )
            raise Infeasible(
                binding,
                f"reaching {target.describe()} needs a peak torque of {torque:.4f} N·m, at which "
                f"the {label} reaches {value:.2f} {unit}, above the patient's limit "
                f"{limit:.2f} {unit}{best_text}",
                value,
                limit,
                unit,
                best,
            )
    for joint, (low, high) in limits.rom.items():
        if joint not in peaks["joint_range"]:
            continue
        lo, hi = peaks["joint_range"][joint]
        if hi > high + math.radians(0.5) or lo < low - math.radians(0.5):
            over = hi if hi > high + math.radians(0.5) else lo
            bound = high if over is hi else low
            raise Infeasible(
                f"rom:{joint}",
                f"reaching {target.describe()} moves the {joint.upper()} to "
                f"{math.degrees(over):.1f}°, outside the patient's passive ROM "
                f"{math.degrees(low):.0f}–{math.degrees(high):.0f}° (the linkage couples the "
                "joints)",
                math.degrees(over),
                math.degrees(bound),
                "deg",
            )
    if peaks["termination"]:
        raise Infeasible(
            "device_range", f"the plan drives the crank to its end stop: {peaks['termination']}"
        )


def _peak(peaks: dict, binding: str) -> float:
    return peaks["fingertip_force"] if binding == "max_fingertip_force" else peaks["cuff_force"]


def _best_within(evaluator, target, torque, peak_of, limit, iterations: int = 12):
    """The target value at the largest torque (same sign) whose run keeps peak ≤ limit."""
    low, high = 0.0, torque
    best = None
    for _ in range(iterations):
        mid = 0.5 * (low + high)
        value, traj = evaluator(mid)
        if peak_of(limit_report(traj)) <= limit:
            low, best = mid, value
        else:
            high = mid
    return best
