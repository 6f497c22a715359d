"""Time integration of the reduced model and the trajectory it returns.

Three pipelines share one :func:`simulate` entry point:

* ``mode="direct"``: error-controlled Dormand–Prince 5(4) on (θ, θ̇) with events
  (:mod:`twin.integrator`); every stage closes the chain (Gauss-Newton, warm start +
  second-order predictor) and evaluates the model with the exact dB/dθ.
* ``mode="tabulated"``: the same integrator on the interpolated θ-only terms
  (:class:`~twin.tabulated.TabulatedDynamics`; compiled loop for ramp–hold–release
  profiles); outputs are computed vectorised afterwards.
* ``mode="paper"``: the seed paper's pipeline for side-by-side comparison: bounded TRF
  closure (scipy), B by least squares, Ḃ by a backward difference in time, semi-implicit
  Euler.

When the crank reaches the end of its range (the reachable range in direct mode, the
table's range in tabulated mode) the run ends there — located as an event, the same way in
both modes — and the trajectory says why in :attr:`Trajectory.termination` rather than
raising. Each trajectory carries its accuracy evidence: the largest estimated local error
and the work–energy balance residual |W − ΔKE − ΔPE − impact losses|.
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

from .direct_compiled import DirectDP5, DirectRun
from .dynamics import ReducedDynamics, ThetaTerms
from .exceptions import ClosureFailed, SimulationDiverged, SpecError, StartsInContact
from .integrator import (
    DEFAULT_TOLERANCE,
    MAX_EVALUATIONS,
    MAX_SUBSTEPS,
    Integration,
    integrate,
)
from .tabulated import OutOfTable, TabulatedDynamics
from .tabulated_compiled import TabulatedRK4
from .tabulated_compiled import cuff_forces as compiled_cuff_forces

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
        locked: Whether the crank is held by a rigid stop (isometric hold) per step.
        max_local_error: Largest estimated local θ error of an accepted sub-step [rad].
        work: Work of the non-conservative loads over the run [J].
        impact_loss: Kinetic energy lost in plastic impacts on a rigid stop [J].
        energy_balance_residual: max over the steps of |W − ΔKE − ΔPE − impact loss| [J].
        peak_kinetic_energy: Largest ½ I_eff θ̇² of the run [J].
        end_stop_time: When the end stop was reached [s] (``None`` without one).
        end_stop_angle: Crank angle there [rad] (on the range boundary).
        tolerance: Local error per unit step the run was integrated to [rad/s].
        evaluations: Right-hand-side evaluations (each a loop closure in direct mode).
        substeps: Accepted sub-steps.
        peak_fingertip_force: Largest |f_tip| over every step and integrator sub-step [N]
            (a stiff contact transient can fall between two output steps).
        peak_cuff_force: Largest cuff force over every step and sub-step [N].
        peak_crank_speed: Largest |θ̇| over every step and sub-step [rad/s].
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
    locked: np.ndarray | None = None
    max_local_error: float = math.nan
    work: float = math.nan
    impact_loss: float = 0.0
    energy_balance_residual: float = math.nan
    peak_kinetic_energy: float = math.nan
    end_stop_time: float | None = None
    end_stop_angle: float | None = None
    tolerance: float | None = None
    evaluations: int = 0
    substeps: int = 0
    peak_fingertip_force: float = math.nan
    peak_cuff_force: float = math.nan
    peak_crank_speed: float = math.nan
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

    @property
    def energy_balance_relative(self) -> float:
        """:attr:`energy_balance_residual` over :attr:`peak_kinetic_energy` (NaN at rest)."""
        if not self.peak_kinetic_energy > 0.0:
            return math.nan
        return self.energy_balance_residual / self.peak_kinetic_energy

    def accuracy(self) -> dict:
        """The run's accuracy evidence (JSON-ready; NaN → ``None``)."""

        def clean(value):
            return None if value is None or not math.isfinite(value) else float(value)

        return {
            "tolerance_rad_per_s": clean(self.tolerance),
            "max_local_error_rad": clean(self.max_local_error),
            "energy_balance_residual_J": clean(self.energy_balance_residual),
            "energy_balance_relative": clean(self.energy_balance_relative),
            "peak_kinetic_energy_J": clean(self.peak_kinetic_energy),
            "work_J": clean(self.work),
            "impact_loss_J": clean(self.impact_loss),
            "rhs_evaluations": int(self.evaluations),
            "substeps": int(self.substeps),
            "peak_fingertip_force_N": clean(self.peak_fingertip_force),
            "peak_cuff_force_N": clean(self.peak_cuff_force),
            "peak_crank_speed_rad_s": clean(self.peak_crank_speed),
        }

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
            "end_stop_time_s": self.end_stop_time,
            "end_stop_angle_rad": self.end_stop_angle,
            "accuracy": self.accuracy(),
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


def _table_bounds(table: TabulatedDynamics) -> tuple[float, float]:
    """Crank interval a tabulated run may cover [rad]: unbounded for a periodic table."""
    if getattr(table, "periodic", False):
        return (-math.inf, math.inf)
    return table.theta_range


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
    tolerance: float = DEFAULT_TOLERANCE,
    max_substeps: int = MAX_SUBSTEPS,
    max_evaluations: int = MAX_EVALUATIONS,
) -> Trajectory:
    """Integrate the reduced model under a motor-torque profile.

    Args:
        dynamics: The direct model, or a tabulated one (implies ``mode="tabulated"``).
        profile: Motor torque [N·m] as a function of time [s] (e.g. RampHoldRelease);
            profiles with ``sample`` are evaluated vectorised.
        duration: Simulated time [s].
        dt: Output step [s] (the integrator sub-steps inside it as the tolerance needs).
        theta0: Initial crank angle [rad].
        theta_dot0: Initial crank velocity [rad/s].
        mode: ``"direct"`` (default for a direct model), ``"tabulated"`` or ``"paper"``.
        progress: Called as ``progress(done_steps, total_steps)`` about every 1 %.
        tolerance: Local error per unit step [rad/s]: the θ (and θ̇) error of each sub-step
            stays below ``tolerance`` times its length, i.e. about ``tolerance`` rad per
            second simulated (default 1e-8). Not used by ``mode="paper"``.
        max_substeps: Work limit: sub-steps (accepted + rejected) within one output step.
        max_evaluations: Work limit: right-hand-side evaluations of the run.

    Returns:
        The trajectory (shorter than ``duration`` if an end stop was reached).

    Raises:
        SpecError: Bad arguments.
        StartsInContact: The fingertip starts inside the contact (past the hold pose or
            inside the object).
        ClosureFailed: ``theta0`` outside the reachable range.
        ToleranceNotMet: The tolerance cannot be met within the work limit.
        SimulationDiverged: A non-finite state appeared.
    """
    steps = _validate(duration, dt, theta0, theta_dot0)
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise SpecError(f"tolerance must be a finite number > 0 rad/s, got {tolerance!r}")
    for name, value in (("max_substeps", max_substeps), ("max_evaluations", max_evaluations)):
        if not isinstance(value, int) or value < 1:
            raise SpecError(f"{name} must be a positive integer, got {value!r}")
    if isinstance(dynamics, TabulatedDynamics):
        if mode not in (None, "tabulated"):
            raise SpecError(f"a tabulated model only runs mode='tabulated', not {mode!r}")
        table, mode = dynamics, "tabulated"
    else:
        mode = mode or "direct"
        table = None
    if mode not in ("direct", "tabulated", "paper"):
        raise SpecError(f"unknown mode {mode!r}; modes: ['direct', 'tabulated', 'paper']")
    if mode == "tabulated" and table is None:
        table = dynamics.tabulate()  # type: ignore[union-attr]
    mechanism = (table.dynamics if table is not None else dynamics).mechanism
    reachable = _table_bounds(table) if table is not None else mechanism.reachable_range()
    if not reachable[0] <= theta0 <= reachable[1]:
        raise ClosureFailed(
            theta0, math.nan, reachable, "initial crank angle outside the reachable range"
        )
    _refuse_start_in_contact(table if table is not None else dynamics, theta0)
    times = np.arange(steps + 1) * dt
    if hasattr(profile, "sample"):
        torque_full = profile.sample(times)
    else:
        torque_full = np.array([profile(float(t)) for t in times])
    if not np.all(np.isfinite(torque_full)):
        raise SpecError("the torque profile returned a non-finite value")
    limits = (tolerance, max_substeps, max_evaluations)
    try:
        if mode == "tabulated":
            return _run_tabulated(
                table, profile, times, torque_full, theta0, theta_dot0, progress, limits
            )
        if isinstance(dynamics, TabulatedDynamics):  # refused above; narrows the type
            raise SpecError(f"a tabulated model only runs mode='tabulated', not {mode!r}")
        if mode == "direct":
            return _run_direct(
                dynamics, profile, times, torque_full, theta0, theta_dot0, progress, limits
            )
        return _run_paper(dynamics, times, torque_full, theta0, theta_dot0, progress)
    except FloatingPointError as error:
        raise SimulationDiverged(float("nan"), str(error)) from error


#: Penetration at the start above which a run is refused [m].
_START_DEPTH = 1e-9


def _refuse_start_in_contact(model, theta0: float) -> None:
    """Raise :class:`StartsInContact` if the fingertip starts inside the contact."""
    dyn = model.dynamics if isinstance(model, TabulatedDynamics) else model
    if not dyn.has_contact:
        return
    if isinstance(model, TabulatedDynamics):
        depth = float(model.rhs_channels(np.asarray(theta0))[..., 5])
    else:
        if dyn.contact.rigid:
            depth = float(dyn.contact.crank_depth(theta0))
        else:
            terms = model.theta_terms(theta0)
            depth = float(dyn.contact.penetration(terms.fingertip_position)[0])
            model.reset()
    if depth > _START_DEPTH:
        what = "isometric hold (past the hold pose)" if dyn.contact.rigid else "elastic object"
        angle = float(getattr(dyn.contact, "crank_angle", math.nan))
        raise StartsInContact(theta0, angle, depth, what)


def _reporter(progress: Progress | None, total: int):
    if progress is None:
        return None
    every = max(1, total // 100)
    reported = [0]  # the last 1 % bucket reported

    def report(done: int) -> None:
        # the compiled loops report after chunks whose last sub-step may run past the chunk
        # (dense output): report whenever a new bucket is reached, not only on multiples
        if done // every > reported[0] or done == total:
            reported[0] = done // every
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


def _evidence(result, inertia, velocity, potential, tolerance) -> dict:
    """Accuracy fields of a trajectory from the integration result and the grid states."""
    kinetic = 0.5 * np.asarray(inertia) * np.asarray(velocity) ** 2
    potential = np.asarray(potential, dtype=float)
    work = np.asarray(result.work)
    impact = np.asarray(result.impact_loss)
    balance = work - (kinetic - kinetic[0]) - (potential - potential[0]) - impact
    termination = None
    if result.end_stop:
        termination = result.stop_theta, result.stop_time
    return {
        "max_local_error": float(result.max_local_error),
        "work": float(work[-1]),
        "impact_loss": float(impact[-1]),
        "energy_balance_residual": float(np.abs(balance).max()),
        "peak_kinetic_energy": float(kinetic.max()),
        "end_stop_time": None if termination is None else float(result.stop_time),
        "end_stop_angle": None if termination is None else float(result.stop_theta),
        "tolerance": float(tolerance),
        "evaluations": int(result.evaluations),
        "substeps": int(result.substeps),
        "locked": np.array(result.locked, dtype=bool),
    }


def _peaks(fingertip, cuffs, velocity, sample_tip, sample_cuffs, sample_velocity) -> dict:
    """Peak loads and speed over the grid rows and the integrator's sub-step samples."""

    def peak(grid, extra):
        values = [np.max(grid)] if np.size(grid) else []
        if np.size(extra):
            values.append(np.max(extra))
        return float(max(values)) if values else 0.0

    cuff = np.linalg.norm(cuffs, axis=-1) if np.size(cuffs) else np.zeros(0)
    sample_cuff = np.linalg.norm(sample_cuffs, axis=-1) if np.size(sample_cuffs) else np.zeros(0)
    return {
        "peak_fingertip_force": peak(
            np.linalg.norm(fingertip, axis=-1), np.linalg.norm(sample_tip, axis=-1)
        ),
        "peak_cuff_force": peak(cuff, sample_cuff),
        "peak_crank_speed": peak(np.abs(velocity), np.abs(sample_velocity)),
    }


def _profile_at(profile, times: np.ndarray) -> np.ndarray:
    if hasattr(profile, "sample"):
        return np.asarray(profile.sample(times), dtype=float)
    return np.array([profile(float(t)) for t in times])


def _termination(result, reachable) -> str | None:
    if not result.end_stop:
        return None
    return _end_stop_message(result.stop_theta, result.stop_time, reachable)


def _run_tabulated(table, profile, times, torque_full, theta, theta_dot, progress, limits):
    steps = len(times) - 1
    dt = float(times[1] - times[0])
    tolerance, max_substeps, max_evaluations = limits
    breakpoints = _breakpoints(profile)
    dyn = table.dynamics
    contact = dyn.has_contact
    rigid = contact and dyn.contact.rigid
    compiled = TabulatedRK4.for_run(table, profile, dt, breakpoints, float(times[-1]))
    if compiled is not None:  # the same loop, compiled (twin/tabulated_rk4.cpp)
        result = compiled.integrate(
            times,
            theta,
            theta_dot,
            tolerance,
            max_substeps,
            max_evaluations,
            _reporter(progress, steps),
        )
    else:
        result = integrate(
            table._stage,
            profile,
            times,
            theta,
            theta_dot,
            _table_bounds(table),
            (OutOfTable,),
            breakpoints=breakpoints,
            gap=table.contact_gap if contact else None,
            rigid=rigid,
            slope=table.contact_slope if rigid else None,
            inertia=table.effective_inertia if rigid else None,
            tolerance=tolerance,
            max_substeps=max_substeps,
            max_evaluations=max_evaluations,
            report=_reporter(progress, steps),
        )
    count = len(result.crank_angle)
    samples = np.array(result.samples, dtype=float).reshape(-1, 3)
    # the grid rows and the sub-step samples (peaks between grid points) evaluated together:
    # one interpolation per output quantity
    theta_all = np.concatenate([np.asarray(result.crank_angle, dtype=float), samples[:, 1]])
    velocity_all = np.concatenate([np.asarray(result.crank_velocity, dtype=float), samples[:, 2]])
    motor_all = np.concatenate([torque_full[:count], _profile_at(profile, samples[:, 0])])
    channels_all = table.rhs_channels(theta_all)
    acceleration_all = table.acceleration_array(
        theta_all, velocity_all, motor_all, channels=channels_all
    )
    fingertip_all = table.fingertip_force(theta_all, velocity_all)
    theta_arr, velocity_arr, motor = theta_all[:count], velocity_all[:count], motor_all[:count]
    channels = channels_all[:count]
    locked = np.array(result.locked, dtype=bool)
    if locked.any():  # statics of the rigid hold: F = I_eff θ̈_free / (dδ/dθ) along ∇δ
        rows = np.flatnonzero(locked)
        free = acceleration_all[rows]
        force = channels[rows, 0] * free / channels[rows, 6]
        _, gradient = dyn.contact.penetration(table.fingertip_position(theta_arr[rows]))
        fingertip_all[rows] = force[:, None] * gradient
        acceleration_all[rows] = 0.0
    cuffs_all = compiled_cuff_forces(
        table, theta_all, velocity_all, acceleration_all, motor_all, fingertip_all
    )
    acceleration, fingertip, cuffs = (
        acceleration_all[:count],
        fingertip_all[:count],
        cuffs_all[:count],
    )
    sample_tip, sample_cuffs = fingertip_all[count:], cuffs_all[count:]
    q = table.configuration(theta_arr)
    mechanism = table.mechanism
    return _trajectory(
        mechanism,
        "tabulated",
        dt,
        _termination(result, table.theta_range),
        time=times[:count],
        crank_angle=theta_arr,
        crank_velocity=velocity_arr,
        crank_acceleration=acceleration,
        motor_torque=motor,
        q=q,
        fingertip_force=fingertip,
        cuff_forces=cuffs,
        closure_residual=table.closure_residual_along(theta_arr),
        **_evidence(
            result, channels[:, 0], velocity_arr, table.gravity_potential(theta_arr), tolerance
        ),
        **_peaks(fingertip, cuffs, velocity_arr, sample_tip, sample_cuffs, samples[:, 2]),
    )


def _python_direct_loop(
    dyn: ReducedDynamics, profile, times, theta, theta_dot, limits, progress=None
) -> Integration:
    """The direct run's integration in Python (:func:`twin.integrator.integrate` on the
    θ-terms stage): the reference the compiled loop (twin/direct_dp5.cpp) follows."""
    steps = len(times) - 1
    tolerance, max_substeps, max_evaluations = limits
    dyn.reset()
    theta_terms, from_terms = dyn.theta_terms, dyn.acceleration_from_terms
    contact = dyn.has_contact
    rigid = contact and dyn.contact.rigid

    def stage(th: float, thd: float, tau: float, regime):
        terms = theta_terms(th)
        accel = from_terms(terms, thd, tau, regime)
        net = (
            terms.effective_inertia * accel
            + terms.velocity_coefficient * thd * thd
            + terms.gravity_torque
        )
        return accel, net * thd

    def slope(th: float) -> float:
        terms = theta_terms(th)
        return dyn.contact.normal_kinematics(terms.fingertip_position, terms.fingertip_lever)[1]

    reachable = dyn.mechanism.reachable_range()
    return integrate(
        stage,
        profile,
        times,
        theta,
        theta_dot,
        reachable,
        (ClosureFailed,),
        breakpoints=_breakpoints(profile),
        gap=(lambda th, thd: float(dyn.contact.crank_depth(th)))
        if rigid
        else (dyn.contact_gap if contact else None),
        rigid=rigid,
        slope=slope if rigid else None,
        inertia=(lambda th: theta_terms(th).effective_inertia) if rigid else None,
        tolerance=tolerance,
        max_substeps=max_substeps,
        max_evaluations=max_evaluations,
        payload=theta_terms,
        report=_reporter(progress, steps),
    )


def _run_direct(
    dyn: ReducedDynamics, profile, times, torque_full, theta, theta_dot, progress, limits
):
    steps = len(times) - 1
    tolerance = limits[0]
    compiled = DirectDP5.for_run(dyn, profile)
    if compiled is not None:  # the same loop, compiled (twin/direct_dp5.cpp)
        run = compiled.integrate(
            times,
            theta,
            theta_dot,
            tolerance,
            limits[1],
            limits[2],
            report=_reporter(progress, steps),
        )
        if run is not None:  # None: a singular closure, which the Python path handles
            return _direct_trajectory(dyn, profile, times, torque_full, run, tolerance)
    theta_terms, from_terms = dyn.theta_terms, dyn.acceleration_from_terms
    reachable = dyn.mechanism.reachable_range()
    result = _python_direct_loop(dyn, profile, times, theta, theta_dot, limits, progress)
    count = len(result.payloads)
    terms = result.payloads
    velocity = np.array(result.crank_velocity)
    motor = torque_full[:count]
    locked = np.array(result.locked, dtype=bool)
    acceleration = np.array(
        [
            0.0 if held else from_terms(t, v, tau)
            for t, v, tau, held in zip(
                terms, velocity.tolist(), motor.tolist(), locked, strict=True
            )
        ]
    )
    given = None
    if locked.any():  # statics of the rigid hold: F = I_eff θ̈_free / (dδ/dθ) along ∇δ
        given = np.zeros((count, 3))
        for i in np.flatnonzero(locked):
            t = terms[i]
            _, gradient = dyn.contact.penetration(t.fingertip_position)
            free = from_terms(t, 0.0, float(motor[i]), False)
            given[i] = t.effective_inertia * free / float(gradient @ t.fingertip_lever) * gradient
        if not locked.all():
            free_rows = ~locked
            tip = np.array([t.fingertip_position for t in terms])[free_rows]
            lever = np.array([t.fingertip_lever for t in terms])[free_rows]
            given[free_rows] = dyn.contact.fingertip_force(tip, lever, velocity[free_rows])
    fingertip_force, cuff_forces = dyn.loads_and_cuff_forces(
        terms, velocity, acceleration, motor, given
    )
    potential = [float(pin.computePotentialEnergy(dyn.model, dyn.data, t.q)) for t in terms]
    samples = np.array(result.samples, dtype=float).reshape(-1, 3)
    sample_tip = sample_cuffs = np.zeros((0, 3))
    if len(samples):
        s_terms = [theta_terms(float(th)) for th in samples[:, 1]]
        s_velocity = samples[:, 2]
        s_motor = _profile_at(profile, samples[:, 0])
        s_acceleration = np.array(
            [
                from_terms(t, v, tau)
                for t, v, tau in zip(s_terms, s_velocity.tolist(), s_motor.tolist(), strict=True)
            ]
        )
        sample_tip, sample_cuffs = dyn.loads_and_cuff_forces(
            s_terms, s_velocity, s_acceleration, s_motor
        )
    return _trajectory(
        dyn.mechanism,
        "direct",
        float(times[1] - times[0]),
        _termination(result, reachable),
        time=times[:count],
        crank_angle=np.array(result.crank_angle),
        crank_velocity=velocity,
        crank_acceleration=acceleration,
        motor_torque=motor,
        q=np.array([t.q for t in terms]),
        fingertip_force=fingertip_force,
        cuff_forces=cuff_forces,
        closure_residual=np.array([t.closure_residual for t in terms]),
        **_evidence(result, [t.effective_inertia for t in terms], velocity, potential, tolerance),
        **_peaks(fingertip_force, cuff_forces, velocity, sample_tip, sample_cuffs, samples[:, 2]),
    )


def _stacked_terms(dyn: ReducedDynamics, buffers: np.ndarray) -> dict[str, np.ndarray]:
    """The θ-terms buffers of the compiled loop (rows, size) as stacked ThetaTerms fields."""
    assert dyn._native is not None
    q, b, _, a, m, scalars, tip, lever, g, bias, jac, _ = dyn._native.layout.slices
    n, nv = len(buffers), dyn.model.nv
    configuration = buffers[:, q]
    direction = buffers[:, b]
    return {
        "q": configuration,
        "motion_direction": direction,
        "constraint_jacobian": buffers[:, a].reshape(n, -1, nv),
        "mass_matrix": buffers[:, m].reshape(n, nv, nv),
        "scalars": buffers[:, scalars],  # residual, I_eff, Γ, G
        "fingertip_position": buffers[:, tip],
        "fingertip_lever": buffers[:, lever],
        "gravity_vector": buffers[:, g],
        "velocity_bias": buffers[:, bias],
        "fingertip_jacobian": buffers[:, jac].reshape(n, 3, nv),
        "human_angles": configuration[:, dyn._human_q],
        "human_directions": direction[:, dyn._human_v],
    }


def _direct_trajectory(
    dyn: ReducedDynamics, profile, times, torque_full, run: DirectRun, tolerance
):
    """The direct trajectory from the compiled loop's rows (as :func:`_run_direct` builds it)."""
    result = run.integration
    count = len(result.crank_angle)
    rows = _stacked_terms(dyn, run.row_terms)
    velocity = np.asarray(result.crank_velocity)
    motor = torque_full[:count]
    locked = np.asarray(result.locked, dtype=bool)
    acceleration = np.array(run.acceleration)
    given = None
    if locked.any():  # statics of the rigid hold: F = I_eff θ̈_free / (dδ/dθ) along ∇δ
        given = np.zeros((count, 3))
        _, gradient = dyn.contact.penetration(rows["fingertip_position"][locked])
        slope = (gradient * rows["fingertip_lever"][locked]).sum(axis=-1)
        force = rows["scalars"][locked, 1] * run.free_acceleration[locked] / slope
        given[locked] = force[:, None] * gradient
        if not locked.all():
            free_rows = ~locked
            given[free_rows] = dyn.contact.fingertip_force(
                rows["fingertip_position"][free_rows],
                rows["fingertip_lever"][free_rows],
                velocity[free_rows],
            )
    fingertip_force, cuff_forces = dyn.loads_and_cuff_forces_stacked(
        rows, velocity, acceleration, motor, given
    )
    samples = np.asarray(result.samples, dtype=float).reshape(-1, 3)
    sample_tip = sample_cuffs = np.zeros((0, 3))
    if len(samples):
        s_motor = _profile_at(profile, samples[:, 0])
        sample_tip, sample_cuffs = dyn.loads_and_cuff_forces_stacked(
            _stacked_terms(dyn, run.sample_terms), samples[:, 2], run.sample_acceleration, s_motor
        )
    reachable = dyn.mechanism.reachable_range()
    return _trajectory(
        dyn.mechanism,
        "direct",
        float(times[1] - times[0]),
        _termination(result, reachable),
        time=times[:count],
        crank_angle=np.array(result.crank_angle),
        crank_velocity=velocity,
        crank_acceleration=acceleration,
        motor_torque=motor,
        q=rows["q"],
        fingertip_force=fingertip_force,
        cuff_forces=cuff_forces,
        closure_residual=rows["scalars"][:, 0],
        **_evidence(result, rows["scalars"][:, 1], velocity, run.potential, tolerance),
        **_peaks(fingertip_force, cuff_forces, velocity, sample_tip, sample_cuffs, samples[:, 2]),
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
