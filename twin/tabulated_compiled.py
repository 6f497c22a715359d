"""The compiled tabulated loop (``twin/tabulated_rk4.cpp``) behind :func:`twin.simulate`.

The loop is :mod:`twin.integrator`'s (error-controlled Dormand–Prince 5(4), sub-steps ending
at profile breakpoints, contact events by Illinois regula falsi with each side in its own
regime, the rigid isometric lock, end stops as events, the work integral) on the
right-hand side of
:class:`~twin.tabulated.TabulatedDynamics`; it is compiled with the θ-terms stage by
:func:`twin.native.build` and used for ramp–hold–release profiles and sequences with the
built-in friction and contact laws (anything else runs the Python loop), periodic tables
(θ wrapped into the tabulated turn) and URDF joint Coulomb friction included.
:meth:`TabulatedRK4.batch` runs the same loop for many parameter samples of one table
(:func:`twin.analysis.batch.simulate_batch`).
"""

from __future__ import annotations

import ctypes

import numpy as np

from .contact import ContactModel
from .exceptions import ToleranceNotMet
from .friction import CrankFriction
from .integrator import DEFAULT_TOLERANCE, MAX_EVALUATIONS, MAX_SUBSTEPS, Integration
from .native import OK, NativeUnavailable, load, status
from .profiles import ProfileSequence, RampHoldRelease
from .tabulated import OutOfTable, TabulatedDynamics

__all__ = ["TabulatedRK4", "cuff_forces"]

_END_STOP, _NON_FINITE, _TOLERANCE = 1, 2, 3


def _declare(library) -> None:
    """ctypes signature of the run configuration (the other entry points: twin.native)."""
    if getattr(library, "_exo_tab_configured", False):
        return
    library.exo_tab_extend.restype = None
    library.exo_tab_extend.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
    ]
    library.exo_tab_batch.restype = ctypes.c_long
    library.exo_tab_batch.argtypes = [
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_int,
        ctypes.c_double,
        ctypes.c_long,
        ctypes.c_long,
        ctypes.c_double,
        ctypes.c_long,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
    ]
    library.exo_tab_products.restype = None
    library.exo_tab_products.argtypes = [
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_long,
        ctypes.c_long,
        ctypes.c_long,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
    ]
    library.exo_tab_configure.restype = None
    library.exo_tab_configure.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.c_double,
        ctypes.c_long,
        ctypes.c_long,
        ctypes.c_double,
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_long,
    ]
    library._exo_tab_configured = True


def cuff_forces(table, theta, theta_dot, theta_ddot, motor_torque, fingertip_force=None):
    """:meth:`TabulatedDynamics.cuff_forces <twin.tabulated.TabulatedDynamics.cuff_forces>`
    with the operator products compiled (``exo_tab_products``), for flat arrays (n,).

    The same interpolant (the folded operators' cubic cells) evaluated and applied in one
    pass per state; without the compiled library the table's own method runs.

    Returns:
        (n, n_loops, 3) [N].
    """
    library = load()
    theta = np.ascontiguousarray(theta, dtype=float)
    if library is None or type(table) is not TabulatedDynamics or theta.ndim != 1:
        return table.cuff_forces(theta, theta_dot, theta_ddot, motor_torque, fingertip_force)
    _declare(library)
    cached = table._compiled_operators
    if cached is None:
        cached = table._compiled_operators = _cells(table._folded_operators)
    weights = np.ascontiguousarray(
        table.cuff_loads(theta, theta_dot, theta_ddot, motor_torque, fingertip_force)
    )
    out = _products(library, cached, np.ascontiguousarray(table._wrap(theta)), weights)
    return -out.reshape(len(theta), -1, 3)


def _cells(spline) -> tuple[np.ndarray, np.ndarray, int, int]:
    """A matrix-valued cubic spline's cells for ``exo_tab_products``: (coefficients
    (cells, 4, m·k) in ascending powers, breakpoints, m, k)."""
    c = np.asarray(spline.c)  # (4, cells, m, k), highest power first
    ascending = np.ascontiguousarray(c[::-1].transpose(1, 0, 2, 3).reshape(c.shape[1], 4, -1))
    return ascending, np.ascontiguousarray(spline.x, dtype=float), c.shape[2], c.shape[3]


def _products(library, cells, wrapped: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Σ_k A_k(θ_i) w_ik (n, m) for the spline ``cells`` at wrapped crank angles (n,) [rad]."""
    coefficients, breakpoints, rows, cols = cells
    out = np.empty((len(wrapped), rows))
    library.exo_tab_products(
        coefficients.ctypes.data,
        breakpoints.ctypes.data,
        len(breakpoints) - 1,
        rows,
        cols,
        len(wrapped),
        wrapped.ctypes.data,
        weights.ctypes.data,
        out.ctypes.data,
    )
    return out


def multiplier_products(table, theta, weights) -> np.ndarray:
    """Loop multipliers Σ_k Λ_k(θ) w_k (n, m) at crank angles (n,) [rad] for loads (n, k).

    The table's interpolated load-to-multiplier operators (:meth:`TabulatedDynamics.
    multiplier_operators <twin.tabulated.TabulatedDynamics.multiplier_operators>`, the
    passive torques not folded in: the batch's per-sample laws) evaluated and applied in one
    compiled pass per state (``exo_tab_products``, as :func:`cuff_forces` for the folded
    operators); numpy (the same interpolant, to round-off) without the compiled library.
    """
    theta = np.ascontiguousarray(theta, dtype=float)
    weights = np.ascontiguousarray(weights, dtype=float)
    library = load()
    if library is None or theta.ndim != 1:
        return np.einsum("...mk,...k->...m", table.multiplier_operators(theta), weights)
    _declare(library)
    cached = getattr(table, "_compiled_multiplier_operators", None)
    if cached is None:
        cached = table._compiled_multiplier_operators = _cells(table._operators)
    cols = cached[3]
    if weights.shape != (len(theta), cols):
        raise ValueError(f"weights must be ({len(theta)}, {cols})")
    return _products(
        library, cached, np.ascontiguousarray(table._wrap(theta), dtype=float), weights
    )


class TabulatedRK4:
    """The compiled loop of :func:`twin.integrator.integrate` for a tabulated model.

    Use :meth:`for_run`, which returns ``None`` when the run needs the Python loop: the
    library is not built, the profile is not a :class:`~twin.profiles.RampHoldRelease` or
    :class:`~twin.profiles.ProfileSequence` (the loop evaluates τ_m(t) from their knots), or
    the friction or contact model is a subclass with its own force law.
    """

    def __init__(self, table, profile, dt: float, breakpoints: list[float], end_time: float):
        library = load()
        if library is None:
            raise NativeUnavailable(status())
        dyn = table.dynamics
        coefficients = np.ascontiguousarray(table._rhs_coefficients.transpose(0, 2, 1))
        knot_times, knot_torques = (np.ascontiguousarray(a, dtype=float) for a in profile.knots())
        points = np.ascontiguousarray(sorted(breakpoints), dtype=float)
        split = np.zeros(1, dtype=np.int64)  # unused by the adaptive loop (ABI kept)
        channels = [channel for channel, _ in table._friction_channels]
        friction_channels = np.ascontiguousarray(channels, dtype=np.int64).reshape(-1)
        friction_coulomb = np.ascontiguousarray(
            [coulomb for _, coulomb in table._friction_channels], dtype=float
        ).reshape(-1)
        self._keep = (
            coefficients,
            knot_times,
            knot_torques,
            points,
            split,
            friction_channels,
            friction_coulomb,
        )
        _declare(library)
        friction, contact = dyn.friction, dyn.contact
        self._library = library
        self._handle = ctypes.c_void_p(
            library.exo_tab_create(
                coefficients.ctypes.data,
                coefficients.shape[0],
                coefficients.shape[1],
                table.theta_range[0],
                table.theta_range[1],
                table._step,
                friction.viscous,
                friction.coulomb,
                friction.epsilon,
                float(contact.stiffness),
                float(contact.damping),
                knot_times.ctypes.data,
                knot_torques.ctypes.data,
                len(knot_times),
                points.ctypes.data,
                len(points),
                split.ctypes.data,
                0,
            )
        )
        library.exo_tab_extend(
            self._handle,
            int(bool(table._with_contact)),
            float(table._period),
            friction_channels.ctypes.data,
            friction_coulomb.ctypes.data,
            len(friction_channels),
        )
        self.table = table

    @classmethod
    def for_run(cls, table, profile, dt: float, breakpoints: list[float], end_time: float):
        """The compiled loop for this run, or ``None`` if it must run in Python."""
        dyn = table.dynamics
        contact = type(dyn.contact)
        eligible = (
            type(table) is TabulatedDynamics
            and type(profile) in (RampHoldRelease, ProfileSequence)
            and type(dyn.friction) is CrankFriction
            and (
                not dyn.has_contact
                or (
                    contact.gap is ContactModel.gap
                    and contact.force_magnitude is ContactModel.force_magnitude
                    and table._rhs_channels >= 7
                )
            )
        )
        if not eligible or load() is None:
            return None
        return cls(table, profile, dt, breakpoints, end_time)

    def __del__(self):
        handle = getattr(self, "_handle", None)
        if handle is not None and handle.value:
            self._library.exo_tab_destroy(handle)
            self._handle = ctypes.c_void_p()  # NULL: destroyed once

    def integrate(
        self,
        times: np.ndarray,
        theta: float,
        theta_dot: float,
        tolerance: float = DEFAULT_TOLERANCE,
        max_substeps: int = MAX_SUBSTEPS,
        max_evaluations: int = MAX_EVALUATIONS,
        report=None,
    ) -> Integration:
        """Like :func:`~twin.integrator.integrate` on this table (same result type).

        Raises:
            ToleranceNotMet: The tolerance cannot be met within the work limit.
            FloatingPointError: A non-finite state appeared.
        """
        capacity = 4 * (len(times) - 1) + 1000
        while True:
            result, needed = self._integrate(
                times,
                theta,
                theta_dot,
                tolerance,
                max_substeps,
                max_evaluations,
                report,
                capacity,
            )
            if needed <= capacity:
                return result
            capacity = needed  # a stiff run: again, with room for every sub-step sample

    def _integrate(
        self, times, theta, theta_dot, tolerance, max_substeps, max_evaluations, report, capacity
    ):
        steps = len(times) - 1
        dt = float(times[1] - times[0])
        library = self._library
        rigid = bool(self.table.dynamics.has_contact and self.table.dynamics.contact.rigid)
        samples = np.zeros((capacity, 3))
        library.exo_tab_configure(
            self._handle,
            int(rigid),
            tolerance,
            max_substeps,
            max_evaluations,
            theta,
            theta_dot,
            samples.ctypes.data,
            capacity,
        )
        outputs = [np.zeros(steps + 1) for _ in range(5)]
        info = np.zeros(12)
        completed, events = ctypes.c_long(-1), ctypes.c_long(0)
        chunk = max(1, steps // 100) if report is not None else max(1, steps)
        end, code = 0, OK
        while True:
            end = min(steps, end + chunk)
            code = library.exo_tab_run(
                self._handle,
                dt,
                steps,
                end,
                *[out.ctypes.data for out in outputs],
                ctypes.byref(completed),
                ctypes.byref(events),
                info.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
            )
            if code != OK or end == steps:
                break
            if report is not None:
                report(completed.value)
        count = completed.value + 1
        theta_out, velocity, work, impact, locked = (out[:count] for out in outputs)
        result: Integration[None] = Integration(  # arrays; the Python loop: lists
            crank_angle=theta_out,
            crank_velocity=velocity,
            work=work,
            impact_loss=impact,
            locked=locked > 0.5,
            events=events.value,
            max_local_error=float(info[3]),
            evaluations=int(info[2]),
            substeps=int(info[0]),
            rejected=int(info[1]),
            samples=samples[: min(int(info[11]), capacity)],
        )
        if code == _END_STOP:
            result.end_stop = True
            result.stop_time, result.stop_theta = float(info[4]), float(info[5])
            result.stopped_by = OutOfTable(float(info[5]), self.table.theta_range)
        elif code == _NON_FINITE:
            raise FloatingPointError(f"non-finite crank state at t = {info[6]:.6f} s")
        elif code == _TOLERANCE:
            reason = {
                1: f"more than {max_substeps} sub-steps within the output step of {dt:g} s "
                "(max_substeps)",
                2: f"more than {max_evaluations} right-hand-side evaluations",
                3: f"the sub-step fell below {1e-10 * dt:.3g} s",
                4: f"the model failed at θ = {info[9]:.6g} rad (outside the tabulated range)",
            }[int(info[8])]
            raise ToleranceNotMet(tolerance, float(info[6]), float(info[7]), reason)
        elif report is not None:
            report(steps)
        return result, int(info[11])

    def batch(
        self,
        dt: float,
        steps: int,
        passive: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
        params: np.ndarray,
        tolerance: float = DEFAULT_TOLERANCE,
        max_substeps: int = MAX_SUBSTEPS,
        max_evaluations: int = MAX_EVALUATIONS,
        out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        workers: int = 1,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The loop for many parameter samples of this table (``exo_tab_batch``).

        Args:
            dt: Output step [s].
            steps: Output steps.
            passive: ``None`` (the table's P(θ), D(θ)) or per sample ``(weights, values,
                slopes)``: weights (2·S, b) of P [N·m] (row 2s) and D [N·m·s/rad] (row
                2s + 1) on b basis functions whose values at the table's grid and spline
                slopes are ``values`` and ``slopes`` (b, grid points); a sample's P and D
                at the grid are those combinations (computed per sample by the loop), each
                cell's cubic built from them as
                :class:`scipy.interpolate.CubicHermiteSpline` does.
            params: (S, 7): crank viscous b [N·m·s/rad], Coulomb f_c [N·m], contact k [N/m],
                contact c [N·s/m], motor-torque scale, θ0 [rad], θ̇0 [rad/s].
            tolerance, max_substeps, max_evaluations: As :meth:`integrate`.
            out: Arrays to write θ (S, steps + 1), θ̇ (S, steps + 1) and the summary
                (S, 12) into (C-contiguous float64, e.g. row blocks of a larger batch's
                arrays); new arrays by default.
            workers: Threads that share the samples (the calling one included; the GIL is
                released). Each runs its samples on its own copy of the table, so the
                result does not depend on it.

        Returns:
            θ (S, steps + 1) [rad], θ̇ (S, steps + 1) [rad/s] and the summary (S, 12):
            status (0 done, 1 end stop, 2 non-finite, 3 tolerance not met), last grid index,
            stop (or failure) time [s], stop (or failure) θ [rad], peak |θ̇| [rad/s], peak
            fingertip force [N], θ min and max [rad], max local error [rad], evaluations,
            sub-steps, failure reason code.
        """
        params = np.ascontiguousarray(params, dtype=float)
        samples = params.shape[0]
        coefficients = self._keep[0].copy()  # the samples overwrite its P, D channels
        cells = coefficients.shape[0]
        pointers: list[int | None] = [None, None, None, 0, None]
        if passive is not None:
            weights, values, slopes = (np.ascontiguousarray(a, dtype=float) for a in passive)
            basis = weights.shape[1] if weights.ndim == 2 else -1
            if (
                weights.shape != (2 * samples, basis)
                or values.shape != (basis, cells + 1)
                or slopes.shape != values.shape
            ):
                raise ValueError(
                    f"passive weights must be ({2 * samples}, b), values and slopes "
                    f"(b, {cells + 1})"
                )
            dx = np.ascontiguousarray(np.diff(self.table.grid), dtype=float)
            self._batch_passive = (weights, values, slopes, dx)
            pointers = [
                weights.ctypes.data,
                values.ctypes.data,
                slopes.ctypes.data,
                basis,
                dx.ctypes.data,
            ]
        self._batch_keep = coefficients  # the handle points at it from now on
        rigid = bool(self.table.dynamics.has_contact and self.table.dynamics.contact.rigid)
        if out is None:
            theta = np.empty((samples, steps + 1))
            velocity = np.empty((samples, steps + 1))
            summary = np.zeros((samples, 12))
        else:
            theta, velocity, summary = out
            shapes = ((samples, steps + 1), (samples, steps + 1), (samples, 12))
            for array, shape in zip(out, shapes, strict=True):
                if (
                    array.shape != shape
                    or array.dtype != np.float64
                    or not array.flags.c_contiguous
                    or not array.flags.writeable
                ):
                    raise ValueError(f"out arrays must be writeable C-contiguous float64 {shapes}")
            summary[:] = 0.0
        self._library.exo_tab_batch(
            self._handle,
            coefficients.ctypes.data,
            samples,
            int(rigid),
            tolerance,
            max_substeps,
            max_evaluations,
            dt,
            steps,
            *pointers,
            params.ctypes.data,
            theta.ctypes.data,
            velocity.ctypes.data,
            summary.ctypes.data,
            max(1, int(workers)),
        )
        return theta, velocity, summary
