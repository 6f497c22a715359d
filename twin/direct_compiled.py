"""The compiled whole direct loop (``twin/direct_dp5.cpp``) behind :func:`twin.simulate`.

The loop is :mod:`twin.integrator`'s (error-controlled Dormand–Prince 5(4), sub-steps ending
at profile breakpoints, contact events by Illinois regula falsi with each side in its own
regime, the rigid isometric lock, end stops as events, the work integral) on the direct
right-hand side: every stage closes the chain with the compiled θ-terms stage
(``exo_chain_terms`` in ``twin/closed_chain.cpp``, warm-started by the second-order
predictor from the previous stage's solution, the mechanism's continuation table when the
predictor fails) and applies the built-in load laws in the order of
:meth:`~twin.dynamics.ReducedDynamics.acceleration_from_terms`. A direct run is one C call
(or one per 1 % of the run with a progress callback); every grid row and sub-step sample
keeps the whole θ-terms buffer, θ̈ and the potential energy, so the trajectory's outputs
need no closure in Python.

:func:`needs_python_loop` names why a run takes the Python loop instead: the compiled stage
is not in use, a profile without knots, a friction, passive or contact model with its own
law (a subclass or another type), or a ``ReducedDynamics`` subclass.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .contact import ElasticObject, FreeMotion, IsometricHold
from .dynamics import ReducedDynamics
from .exceptions import ClosureFailed, ToleranceNotMet
from .friction import CrankFriction
from .integrator import DEFAULT_TOLERANCE, MAX_EVALUATIONS, MAX_SUBSTEPS, Integration
from .mechanism import _SWEEP_STEP, CLOSURE_TOLERANCE
from .native import OK, NativeUnavailable, load, status
from .passive import DoubleExponentialPassive, ExponentialPassive, has_builtin_law
from .profiles import ProfileSequence, RampHoldRelease

__all__ = ["DirectDP5", "DirectRun", "needs_python_loop"]

_END_STOP, _NON_FINITE, _TOLERANCE, _NEED_PYTHON = 1, 2, 3, 4
_ROW_COLUMNS, _SAMPLE_COLUMNS, _INFO = 8, 4, 20


def _declare(library: ctypes.CDLL) -> bool:
    """ctypes signatures of the direct loop; False if the library predates it."""
    if getattr(library, "_exo_direct_configured", False):
        return True
    if not hasattr(library, "exo_direct_create"):
        return False
    pointer, double, long = ctypes.c_void_p, ctypes.c_double, ctypes.c_long
    library.exo_direct_create.restype = pointer
    library.exo_direct_create.argtypes = [
        pointer,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
        double,
        double,
        double,
        pointer,
        pointer,
        long,
        double,
        double,
        double,
        double,
        pointer,
        pointer,
        pointer,
        ctypes.c_int,
        pointer,
        ctypes.c_int,
        ctypes.c_int,
        pointer,
        pointer,
        pointer,
        long,
        pointer,
        long,
        ctypes.c_int,
        double,
        pointer,
    ]
    library.exo_chain_light.restype = None
    library.exo_chain_light.argtypes = [pointer, ctypes.c_int]
    library.exo_direct_destroy.restype = None
    library.exo_direct_destroy.argtypes = [pointer]
    library.exo_direct_configure.restype = None
    library.exo_direct_configure.argtypes = [pointer, double, long, long, double, double]
    long_p = ctypes.POINTER(long)
    library.exo_direct_counts.restype = None
    library.exo_direct_counts.argtypes = [pointer, long_p, long_p, long_p]
    library.exo_direct_copy.restype = None
    library.exo_direct_copy.argtypes = [pointer] * 5
    library.exo_direct_run.restype = ctypes.c_int
    library.exo_direct_run.argtypes = [pointer, double, long, long, long_p, long_p, pointer]
    setattr(library, "_exo_direct_configured", True)  # noqa: B010 (a CDLL attribute)
    return True


def needs_python_loop(dynamics: ReducedDynamics, profile: object) -> str | None:
    """Why a direct run of ``dynamics`` under ``profile`` takes the Python loop (else None).

    Args:
        dynamics: The direct model.
        profile: The motor-torque profile τ_m(t) [N·m].
    """
    if type(dynamics) is not ReducedDynamics:
        return f"a {type(dynamics).__name__} (subclass of ReducedDynamics) may change the stage"
    if dynamics._native is None:
        return f"the compiled θ-terms stage is not in use ({dynamics.native_status})"
    library = load()
    if library is None or not _declare(library):
        return f"the compiled direct loop is not available ({status()})"
    if type(profile) not in (RampHoldRelease, ProfileSequence):
        return (
            f"the profile {type(profile).__name__} has no knots (the compiled loop takes "
            "RampHoldRelease and ProfileSequence)"
        )
    if type(dynamics.friction) is not CrankFriction:
        return f"custom friction law {type(dynamics.friction).__name__}"
    for model in dynamics.passive:
        if type(model) not in (ExponentialPassive, DoubleExponentialPassive) or not (
            has_builtin_law(model)
        ):
            return f"custom passive law {type(model).__name__}"
    if type(dynamics.contact) not in (FreeMotion, ElasticObject, IsometricHold):
        return f"custom contact law {type(dynamics.contact).__name__}"
    return None


@dataclass
class DirectRun:
    """What :meth:`DirectDP5.integrate` returns.

    Attributes:
        integration: Grid states and accuracy evidence (as :func:`twin.integrator.integrate`;
            ``payloads`` stays empty: the θ-terms are in ``row_terms``).
        row_terms: θ-terms buffer of every grid row (rows, buffer size) (the layout of
            :class:`twin.native.NativeChain`).
        acceleration: θ̈ per grid row [rad/s²] (0 where the crank is locked).
        free_acceleration: θ̈ at θ̇ = 0 without the contact per row [rad/s²] (locked rows;
            NaN elsewhere): the rigid hold's statics.
        potential: Gravity potential energy per row [J].
        sample_acceleration: θ̈ at every sub-step sample [rad/s²].
        sample_terms: θ-terms buffer at every sub-step sample.
        closures: Calls of the compiled closure (a stage at an angle already closed reuses
            it).
    """

    integration: Integration
    row_terms: np.ndarray
    acceleration: np.ndarray
    free_acceleration: np.ndarray
    potential: np.ndarray
    sample_acceleration: np.ndarray
    sample_terms: np.ndarray
    closures: int = 0
    extra: dict = field(default_factory=dict)


class DirectDP5:
    """The compiled loop of :func:`twin.integrator.integrate` for a direct model.

    Use :meth:`for_run`, which returns ``None`` when the run needs the Python loop
    (:func:`needs_python_loop` says why).

    Args:
        dynamics: The direct model (the compiled stage in use).
        profile: A :class:`~twin.profiles.RampHoldRelease` or
            :class:`~twin.profiles.ProfileSequence`.
    """

    def __init__(self, dynamics: ReducedDynamics, profile: RampHoldRelease | ProfileSequence):
        library = load()
        if library is None or not _declare(library):
            raise NativeUnavailable(status())
        native = dynamics._native
        if native is None:
            raise NativeUnavailable(dynamics.native_status)
        mech = dynamics.mechanism
        low, high = mech.reachable_range()
        mech._branch_guess(mech.reference_angle)  # builds the continuation table
        assert mech._sweep is not None
        thetas, configurations = (np.ascontiguousarray(a, dtype=float) for a in mech._sweep)
        friction = dynamics.friction
        damping = np.ascontiguousarray(dynamics._joint_damping, dtype=float)
        friction_index = np.array([v for v, _ in dynamics._friction_pairs] or [0], dtype=np.intc)
        friction_coulomb = np.array([f for _, f in dynamics._friction_pairs] or [0.0])
        rows = []
        for slot, model in dynamics._passive_pairs:
            q_index, v_index = int(dynamics._human_q[slot]), int(dynamics._human_v[slot])
            if isinstance(model, ExponentialPassive):
                params = [model.stiffness, model.alpha, model.damping, 0.0, 0.0, 0.0, 0.0]
                rows.append([0.0, q_index, v_index, *params])
            else:
                params = [model.A, model.B, model.C, model.D, model.E, model.F, model.damping]
                rows.append([1.0, q_index, v_index, *params])
        passive = np.ascontiguousarray(rows or [[0.0] * 10], dtype=float)
        contact = dynamics.contact
        kind, params = 0, [0.0] * 8
        if isinstance(contact, ElasticObject):
            kind = 1
            params = [*contact.center, contact.radius, contact.stiffness, contact.damping]
            params += [0.0] * 3
        elif isinstance(contact, IsometricHold):
            assert contact.normal is not None and contact.reach is not None
            kind = 2
            params = [contact.crank_angle, contact.reach, *contact.normal, 0.0, 0.0, 0.0]
        contact_params = np.ascontiguousarray(params, dtype=float)
        winding = np.ascontiguousarray(mech._winding, dtype=float)
        knot_times, knot_torques = (np.ascontiguousarray(a, dtype=float) for a in profile.knots())
        points = np.ascontiguousarray(sorted(profile.breakpoints()), dtype=float)
        self._keep = (
            thetas,
            configurations,
            damping,
            friction_index,
            friction_coulomb,
            passive,
            contact_params,
            knot_times,
            knot_torques,
            points,
            winding,
            native,  # the chain handle must outlive this loop
        )
        model = dynamics.model
        self._library = library
        self.dynamics = dynamics
        self._handle: ctypes.c_void_p | None = ctypes.c_void_p(
            library.exo_direct_create(
                native._handle,
                model.nq,
                model.nv,
                3 * mech.n_loops,
                float(low),
                float(high),
                CLOSURE_TOLERANCE,
                thetas.ctypes.data,
                configurations.ctypes.data,
                len(thetas),
                _SWEEP_STEP,
                friction.viscous,
                friction.coulomb,
                friction.epsilon,
                damping.ctypes.data,
                friction_index.ctypes.data,
                friction_coulomb.ctypes.data,
                len(dynamics._friction_pairs),
                passive.ctypes.data,
                len(rows),
                kind,
                contact_params.ctypes.data,
                knot_times.ctypes.data,
                knot_torques.ctypes.data,
                len(knot_times),
                points.ctypes.data,
                len(points),
                int(mech.period is not None),
                float(mech.reference_angle),
                winding.ctypes.data,
            )
        )
        self._size = native.layout.size

    @classmethod
    def for_run(cls, dynamics: ReducedDynamics, profile: object) -> DirectDP5 | None:
        """The compiled loop for this run, or ``None`` if it must run in Python."""
        if needs_python_loop(dynamics, profile) is not None:
            return None
        assert isinstance(profile, RampHoldRelease | ProfileSequence)
        return cls(dynamics, profile)

    def __del__(self):
        handle = getattr(self, "_handle", None)
        if handle is not None and handle.value:
            self._library.exo_direct_destroy(handle)
            self._handle = None

    def _closure_error(self, info: np.ndarray) -> ClosureFailed:
        """The ClosureFailed the Python stage raises, from the failure fields of info."""
        mech = self.dynamics.mechanism
        kind, residual, slot, value, theta = info[12:17].tolist()
        if int(kind) == 2:
            return mech._limit_failure(theta, residual, int(slot), value)
        if int(kind) == 3:
            return ClosureFailed(theta, residual, mech._reachable, "Gauss-Newton did not converge")
        return ClosureFailed(theta, math.nan, mech.reachable_range(), "outside the reachable range")

    def integrate(
        self,
        times: np.ndarray,
        theta: float,
        theta_dot: float,
        tolerance: float = DEFAULT_TOLERANCE,
        max_substeps: int = MAX_SUBSTEPS,
        max_evaluations: int = MAX_EVALUATIONS,
        report: Callable[[int], None] | None = None,
    ) -> DirectRun | None:
        """Like :func:`~twin.integrator.integrate` on this model (``None``: the closure met a
        singular normal matrix, and the Python loop must decide).

        Args:
            times: Uniform output grid [s].
            theta: Initial crank angle [rad].
            theta_dot: Initial crank velocity [rad/s].
            tolerance: Local error per unit step [rad/s].
            max_substeps: Sub-steps allowed within one output step.
            max_evaluations: Right-hand-side evaluations allowed in the run.
            report: Progress callback taking the number of completed steps.

        Raises:
            ToleranceNotMet: The tolerance cannot be met within the work limit.
            FloatingPointError: A non-finite state appeared.
        """
        steps = len(times) - 1
        dt = float(times[1] - times[0])
        library, handle = self._library, self._handle
        assert handle is not None
        self.dynamics.reset()
        library.exo_direct_configure(
            handle, tolerance, max_substeps, max_evaluations, float(theta), float(theta_dot)
        )
        info = np.zeros(_INFO)
        completed, events = ctypes.c_long(-1), ctypes.c_long(0)
        chunk = max(1, steps // 100) if report is not None else max(1, steps)
        end, code = 0, OK
        while True:
            end = min(steps, end + chunk)
            code = library.exo_direct_run(
                handle, dt, steps, end, ctypes.byref(completed), ctypes.byref(events), info.ctypes
            )
            if code != OK or end == steps:
                break
            if report is not None:
                report(completed.value)
        self.dynamics.reset()  # the chain's predictor state is the loop's, not the model's
        if code == _NEED_PYTHON:
            return None
        if code == _NON_FINITE:
            raise FloatingPointError(f"non-finite crank state at t = {info[6]:.6f} s")
        if code == _TOLERANCE:
            reason = {
                1: f"more than {max_substeps} sub-steps within the output step of {dt:g} s "
                "(max_substeps)",
                2: f"more than {max_evaluations} right-hand-side evaluations",
                3: f"the sub-step fell below {1e-10 * dt:.3g} s",
            }.get(int(info[8]))
            if reason is None:
                error = self._closure_error(info)
                reason = f"the model failed at θ = {info[9]:.6g} rad ({error})"
            raise ToleranceNotMet(tolerance, float(info[6]), float(info[7]), reason)
        rows, samples, size = ctypes.c_long(), ctypes.c_long(), ctypes.c_long()
        library.exo_direct_counts(
            handle, ctypes.byref(rows), ctypes.byref(samples), ctypes.byref(size)
        )
        # filled whole by exo_direct_copy
        row_state = np.empty((rows.value, _ROW_COLUMNS))
        row_terms = np.empty((rows.value, size.value))
        sample_state = np.empty((samples.value, _SAMPLE_COLUMNS))
        sample_terms = np.empty((samples.value, size.value))
        library.exo_direct_copy(
            handle,
            row_state.ctypes.data,
            row_terms.ctypes.data,
            sample_state.ctypes.data,
            sample_terms.ctypes.data,
        )
        result: Integration[Any] = (
            Integration(  # arrays where the Python loop has lists (same values)
                crank_angle=row_state[:, 0],
                crank_velocity=row_state[:, 1],
                work=row_state[:, 2],
                impact_loss=row_state[:, 3],
                locked=row_state[:, 4] > 0.5,
                events=events.value,
                max_local_error=float(info[3]),
                evaluations=int(info[2]),
                substeps=int(info[0]),
                rejected=int(info[1]),
                jumps=int(info[17]),
                samples=sample_state[:, :3],
            )
        )
        if code == _END_STOP:
            result.end_stop = True
            result.stop_time, result.stop_theta = float(info[4]), float(info[5])
            result.stopped_by = self._closure_error(info) if int(info[12]) else None
        elif report is not None:
            report(steps)
        return DirectRun(
            integration=result,
            row_terms=row_terms,
            acceleration=row_state[:, 5],
            free_acceleration=row_state[:, 6],
            potential=row_state[:, 7],
            sample_acceleration=sample_state[:, 3],
            sample_terms=sample_terms,
            closures=int(info[18]),
        )
