"""Time integration of the reduced model and the trajectory it returns.

Three pipelines share one :func:`simulate` entry point:

* ``mode="direct"``: classic RK4 on (θ, θ̇); every stage closes the chain (Gauss-Newton,
  warm start + second-order predictor) and evaluates the model with the exact dB/dθ.
* ``mode="tabulated"``: the same RK4 on the interpolated θ-only terms
  (:class:`~twin.tabulated.TabulatedDynamics`); outputs are computed vectorised afterwards.
* ``mode="paper"``: the seed paper's pipeline for side-by-side comparison: bounded TRF
  closure (scipy), B by least squares, Ḃ by a backward difference in time, semi-implicit
  Euler.

When the crank would leave its reachable range (end stop), the run ends there and the
trajectory says why in :attr:`Trajectory.termination` rather than raising.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from .dynamics import ReducedDynamics, ThetaTerms
from .exceptions import ClosureFailed, SimulationDiverged, SpecError
from .integrator import integrate_rk4
from .tabulated import OutOfTable, TabulatedDynamics
from .tabulated_compiled import TabulatedRK4

__all__ = ["MAX_STEPS", "Trajectory", "simulate"]

#: Upper bound on the number of integration steps of one run.
MAX_STEPS = 2_000_000

Progress = Callable[[int, int], None]


@dataclass
class Trajectory:
    """A simulated run; every array has one row per step, t = 0 included.

    Attributes:
        time: [s].
        crank_angle: θ [rad].
        crank_velocity: θ̇ [rad/s].
        crank_acceleration: θ̈ [rad/s²].
        motor_torque: τ_m [N·m].
        q: Closed configurations (steps, nq).
        fingertip_force: Force the fingertip exerts on the environment (steps, 3) [N].
        cuff_forces: Force of the linkage on the finger per loop (steps, n_loops, 3) [N]
            (NaN in ``mode="paper"``, which does not recover multipliers).
        closure_residual: Largest loop gap per step [m].
        joint_names: Names of the joints in q order.
        loop_names: Names of the loops in cuff-force order.
        human_joints: Names of the human joints.
        mode: Pipeline that produced it.
        dt: Step [s].
        termination: Why the run ended early (``None`` when it ran to the end).
    """

    time: np.ndarray
    crank_angle: np.ndarray
    crank_velocity: np.ndarray
    crank_acceleration: np.ndarray
    motor_torque: np.ndarray
    q: np.ndarray
    fingertip_force: np.ndarray
    cuff_forces: np.ndarray
    closure_residual: np.ndarray
    joint_names: list[str]
    loop_names: list[str]
    human_joints: list[str]
    mode: str
    dt: float
    termination: str | None = None
    _joint_columns: dict[str, int] = field(default_factory=dict, repr=False)

    @property
    def fingertip_force_norm(self) -> np.ndarray:
        """|f_tip| per step [N]."""
        return np.linalg.norm(self.fingertip_force, axis=1)

    @property
    def cuff_force_norms(self) -> np.ndarray:
        """|cuff force| per step and loop (steps, n_loops) [N]."""
        return np.linalg.norm(self.cuff_forces, axis=2)

    @property
    def joint_angles(self) -> dict[str, np.ndarray]:
        """Angle of every joint over time [rad] (joints with nq = 1 read straight from q)."""
        return {name: self.q[:, column] for name, column in self._joint_columns.items()}

    def __len__(self) -> int:
        return len(self.time)

    def columns(self) -> dict[str, np.ndarray]:
        """Flat named columns with units in the names (what CSV and JSON hold)."""
        out: dict[str, np.ndarray] = {
            "time_s": self.time,
            "crank_angle_rad": self.crank_angle,
            "crank_velocity_rad_s": self.crank_velocity,
            "crank_acceleration_rad_s2": self.crank_acceleration,
            "motor_torque_Nm": self.motor_torque,
        }
        for name in self.human_joints:
            out[f"{name}_angle_rad"] = self.joint_angles[name]
        out["fingertip_force_x_N"] = self.fingertip_force[:, 0]
        out["fingertip_force_z_N"] = self.fingertip_force[:, 2]
        out["fingertip_force_N"] = self.fingertip_force_norm
        for index, name in enumerate(self.loop_names):
            out[f"{name}_cuff_force_N"] = self.cuff_force_norms[:, index]
        out["closure_residual_m"] = self.closure_residual
        return out

    def to_csv(self, path: str | Path) -> Path:
        """Write :meth:`columns` as CSV (SI units in the header)."""
        path = Path(path)
        columns = self.columns()
        with path.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(columns)
            writer.writerows(np.column_stack(list(columns.values())).tolist())
        return path

    def to_dict(self) -> dict:
        """JSON-ready dictionary: metadata plus :meth:`columns` as lists."""
        return {
            "mode": self.mode,
            "dt_s": self.dt,
            "termination": self.termination,
            "joint_names": self.joint_names,
            "loop_names": self.loop_names,
            "columns": {key: value.tolist() for key, value in self.columns().items()},
        }

    def to_json(self, path: str | Path | None = None) -> str:
        """JSON text of :meth:`to_dict`, also written to ``path`` if given."""
        text = json.dumps(self.to_dict())
        if path is not None:
            Path(path).write_text(text)
        return text


def _validate(duration: float, dt: float, theta0: float, theta_dot0: float) -> int:
    for name, value in (
        ("duration", duration),
        ("dt", dt),
        ("theta0", theta0),
        ("theta_dot0", theta_dot0),
    ):
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise SpecError(f"{name} must be a finite number, got {value!r}")
    if duration <= 0:
        raise SpecError(f"duration must be > 0 s, got {duration!r}")
    if not 0 < dt <= 0.05:
        raise SpecError(f"dt must be in (0, 0.05] s, got {dt!r}")
    steps = round(duration / dt)
    if steps > MAX_STEPS:
        raise SpecError(
            f"{steps} steps exceed the limit of {MAX_STEPS}; raise dt or shorten the run"
        )
    return max(steps, 1)


def _end_stop_message(theta: float, time: float, reachable: tuple[float, float]) -> str:
    end = "flexion" if theta > 0.5 * (reachable[0] + reachable[1]) else "extension"
    return (
        f"crank reached its {end} end stop (reachable range [{reachable[0]:.3f}, "
        f"{reachable[1]:.3f}] rad) at t = {time:.3f} s"
    )


def simulate(
    dynamics: ReducedDynamics | TabulatedDynamics,
    profile: Callable[[float], float],
    duration: float,
    dt: float = 1e-3,
    theta0: float = 0.0,
    theta_dot0: float = 0.0,
    mode: str | None = None,
    progress: Progress | None = None,
) -> Trajectory:
    """Integrate the reduced model under a motor-torque profile.

    Args:
        dynamics: The direct model, or a tabulated one (implies ``mode="tabulated"``).
        profile: Motor torque [N·m] as a function of time [s] (e.g. RampHoldRelease);
            profiles with ``sample`` are evaluated vectorised.
        duration: Simulated time [s].
        dt: Step [s].
        theta0: Initial crank angle [rad].
        theta_dot0: Initial crank velocity [rad/s].
        mode: ``"direct"`` (default for a direct model), ``"tabulated"`` or ``"paper"``.
        progress: Called as ``progress(done_steps, total_steps)`` about every 1 %.

    Returns:
        The trajectory (shorter than ``duration`` if an end stop was reached).

    Raises:
        SpecError: Bad arguments.
        ClosureFailed: ``theta0`` outside the reachable range.
        SimulationDiverged: A non-finite state appeared.
    """
    steps = _validate(duration, dt, theta0, theta_dot0)
    if isinstance(dynamics, TabulatedDynamics):
        if mode not in (None, "tabulated"):
            raise SpecError(f"a tabulated model only runs mode='tabulated', not {mode!r}")
        table, mode = dynamics, "tabulated"
    else:
        mode = mode or "direct"
        table = None
    if mode == "tabulated" and table is None:
        table = dynamics.tabulate()  # type: ignore[union-attr]
    mechanism = (table.dynamics if table is not None else dynamics).mechanism
    reachable = mechanism.reachable_range()
    if not reachable[0] <= theta0 <= reachable[1]:
        raise ClosureFailed(
            theta0, math.nan, reachable, "initial crank angle outside the reachable range"
        )
    times = np.arange(steps + 1) * dt
    if hasattr(profile, "sample"):
        torque_full = profile.sample(times)
        torque_half = profile.sample(times[:-1] + 0.5 * dt)
    else:
        torque_full = np.array([profile(float(t)) for t in times])
        torque_half = np.array([profile(float(t) + 0.5 * dt) for t in times[:-1]])
    if not (np.all(np.isfinite(torque_full)) and np.all(np.isfinite(torque_half))):
        raise SpecError("the torque profile returned a non-finite value")
    try:
        if mode == "tabulated":
            return _run_tabulated(
                table, profile, times, torque_full, torque_half, theta0, theta_dot0, progress
            )
        if mode == "direct":
            return _run_direct(
                dynamics, profile, times, torque_full, torque_half, theta0, theta_dot0, progress
            )
        if mode == "paper":
            return _run_paper(dynamics, times, torque_full, theta0, theta_dot0, progress)
    except FloatingPointError as error:
        raise SimulationDiverged(float("nan"), str(error)) from error
    raise SpecError(f"unknown mode {mode!r}; modes: ['direct', 'tabulated', 'paper']")


def _reporter(progress: Progress | None, total: int):
    if progress is None:
        return None
    every = max(1, total // 100)

    def report(done: int) -> None:
        if done % every == 0 or done == total:
            progress(done, total)

    return report


def _joint_columns(mechanism) -> dict[str, int]:
    return {
        name: mechanism.model.joints[mechanism.model.getJointId(name)].idx_q
        for name in mechanism.joint_names
        if mechanism.model.joints[mechanism.model.getJointId(name)].nq == 1
    }


def _trajectory(mechanism, mode, dt, termination, **arrays) -> Trajectory:
    return Trajectory(
        joint_names=list(mechanism.joint_names),
        loop_names=list(mechanism.loop_names),
        human_joints=list(mechanism.human_joints),
        mode=mode,
        dt=dt,
        termination=termination,
        _joint_columns=_joint_columns(mechanism),
        **arrays,
    )


def _breakpoints(profile) -> list[float]:
    return list(profile.breakpoints()) if hasattr(profile, "breakpoints") else []


def _run_tabulated(table, profile, times, torque_full, torque_half, theta, theta_dot, progress):
    steps = len(times) - 1
    dt = float(times[1] - times[0])
    accel = table._acceleration  # the bound hot-path function
    breakpoints = _breakpoints(profile)
    compiled = TabulatedRK4.for_run(table, profile, dt, breakpoints, float(times[-1]))
    if compiled is not None:  # the same loop, compiled (twin/tabulated_rk4.cpp)
        result = compiled.integrate(
            times, torque_full, torque_half, theta, theta_dot, _reporter(progress, steps)
        )
    else:
        result = integrate_rk4(
            accel,
            lambda th, thd, tau: (accel(th, thd, tau), None),
            profile,
            times,
            torque_full,
            torque_half,
            theta,
            theta_dot,
            breakpoints,
            table.contact_gap if table.dynamics.has_contact else None,
            (OutOfTable,),
            _reporter(progress, steps),
        )
    termination = None
    if result.stopped_by is not None:
        termination = _end_stop_message(
            result.stopped_by.theta, times[len(result.crank_angle) - 1], table.theta_range
        )
    count = len(result.crank_angle)
    theta_arr = np.array(result.crank_angle)
    velocity_arr = np.array(result.crank_velocity)
    motor = torque_full[:count]
    acceleration = table.acceleration_array(theta_arr, velocity_arr, motor)
    q = table.configuration(theta_arr)
    mechanism = table.mechanism
    # the interpolated q is checked against Φ at ~200 evenly spaced steps (and interpolated
    # between them); tests check every step
    checked = np.unique(np.linspace(0, count - 1, min(count, 200)).astype(int))
    residual = np.array([mechanism.closure_residual(q[i]) for i in checked])
    return _trajectory(
        mechanism,
        "tabulated",
        dt,
        termination,
        time=times[:count],
        crank_angle=theta_arr,
        crank_velocity=velocity_arr,
        crank_acceleration=acceleration,
        motor_torque=motor,
        q=q,
        fingertip_force=table.fingertip_force(theta_arr, velocity_arr),
        cuff_forces=table.cuff_forces(theta_arr, velocity_arr, acceleration, motor),
        closure_residual=np.interp(np.arange(count), checked, residual),
    )


def _run_direct(
    dyn: ReducedDynamics, profile, times, torque_full, torque_half, theta, theta_dot, progress
):
    steps = len(times) - 1
    dyn.reset()
    theta_terms, from_terms = dyn.theta_terms, dyn.acceleration_from_terms

    def first_stage(th: float, thd: float, tau: float):
        terms = theta_terms(th)
        acceleration = from_terms(terms, thd, tau)
        return acceleration, (terms, acceleration)

    result = integrate_rk4(
        dyn.acceleration,
        first_stage,
        profile,
        times,
        torque_full,
        torque_half,
        theta,
        theta_dot,
        _breakpoints(profile),
        dyn.contact_gap if dyn.has_contact else None,
        (ClosureFailed,),
        _reporter(progress, steps),
    )
    termination = None
    if result.stopped_by is not None:
        termination = _end_stop_message(
            result.stopped_by.theta,
            times[len(result.crank_angle) - 1],
            dyn.mechanism.reachable_range(),
        )
    # θ̈ at the grid points, then the forces vectorised over the stored θ-terms
    count = len(result.payloads)
    terms = [payload[0] for payload in result.payloads]
    acceleration = np.array([payload[1] for payload in result.payloads])
    velocity = np.array(result.crank_velocity)
    motor = torque_full[:count]
    fingertip_force, cuff_forces = dyn.loads_and_cuff_forces(terms, velocity, acceleration, motor)
    return _trajectory(
        dyn.mechanism,
        "direct",
        float(times[1] - times[0]),
        termination,
        time=times[:count],
        crank_angle=np.array(result.crank_angle),
        crank_velocity=velocity,
        crank_acceleration=acceleration,
        motor_torque=motor,
        q=np.array([t.q for t in terms]),
        fingertip_force=fingertip_force,
        cuff_forces=cuff_forces,
        closure_residual=np.array([t.closure_residual for t in terms]),
    )


def _run_paper(dyn: ReducedDynamics, times, torque_full, theta, theta_dot, progress):
    """The seed paper's pipeline (§VI): TRF closure, FD Ḃ in time, semi-implicit Euler."""
    mech, model, data = dyn.mechanism, dyn.model, dyn.data
    steps = len(times) - 1
    dt = float(times[1] - times[0])
    report = _reporter(progress, steps)
    q = mech.close(theta, method="trf")
    previous_direction = None
    rows = []
    termination = None
    for n in range(steps + 1):
        tau = float(torque_full[n])
        try:
            q = mech.close(theta, q, method="trf")
        except ClosureFailed as error:
            termination = _end_stop_message(error.theta, times[n], mech.reachable_range())
            break
        jac = mech.constraint_jacobian(q)
        direction = np.zeros(model.nv)
        direction[mech.independent_index] = 1.0
        direction[mech.dependent_indices] = np.linalg.lstsq(
            jac[:, mech.dependent_indices], -jac[:, mech.independent_index], rcond=None
        )[0]
        direction_rate = (
            np.zeros(model.nv)
            if previous_direction is None
            else (direction - previous_direction) / dt
        )
        previous_direction = direction
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        velocity = direction * theta_dot
        bias = pin.rnea(model, data, q, velocity, np.zeros(model.nv))
        inertia = float(direction @ M @ direction)
        projection = float(direction @ (M @ direction_rate * theta_dot + bias))
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        if mech.contact_frame_id is not None:
            tip = data.oMf[mech.contact_frame_id].translation.copy()
            tip_jacobian = pin.getFrameJacobian(
                model, data, mech.contact_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )[:3]
        else:
            tip, tip_jacobian = np.zeros(3), np.zeros((3, model.nv))
        lever = tip_jacobian @ direction
        # the loads are the twin's own (same friction, passive and contact models)
        terms = ThetaTerms(
            theta=theta,
            q=q,
            closure_residual=math.nan,
            constraint_jacobian=jac,
            motion_direction=direction,
            motion_direction_derivative=direction_rate,
            mass_matrix=M,
            effective_inertia=inertia,
            velocity_coefficient=math.nan,
            gravity_torque=math.nan,
            fingertip_position=tip,
            fingertip_lever=lever,
            human_angles=q[dyn._human_q],
            human_directions=direction[mech.human_joint_indices],
            gravity_vector=np.full(model.nv, math.nan),
            velocity_bias=np.full(model.nv, math.nan),
            fingertip_jacobian=tip_jacobian,
        )
        friction, passive, _, external, fingertip_force = dyn._load_torques(terms, theta_dot)
        theta_ddot = (tau - friction - external - passive - projection) / inertia
        rows.append(
            (
                times[n],
                theta,
                theta_dot,
                theta_ddot,
                tau,
                q.copy(),
                fingertip_force,
                mech.closure_residual(q),
            )
        )
        theta_dot = theta_dot + dt * theta_ddot
        theta = theta + dt * theta_dot
        if report is not None and n < steps:
            report(n + 1)
    count = len(rows)
    return _trajectory(
        mech,
        "paper",
        dt,
        termination,
        time=np.array([r[0] for r in rows]),
        crank_angle=np.array([r[1] for r in rows]),
        crank_velocity=np.array([r[2] for r in rows]),
        crank_acceleration=np.array([r[3] for r in rows]),
        motor_torque=np.array([r[4] for r in rows]),
        q=np.array([r[5] for r in rows]),
        fingertip_force=np.array([r[6] for r in rows]),
        cuff_forces=np.full((count, mech.n_loops, 3), np.nan),
        closure_residual=np.array([r[7] for r in rows]),
    )
