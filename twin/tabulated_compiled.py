"""The compiled tabulated RK4 loop (``twin/tabulated_rk4.cpp``) behind :func:`twin.simulate`.

The loop is :mod:`twin.integrator`'s (profile-breakpoint splits, contact events by Illinois
regula falsi, each side in its own regime) on the right-hand side of
:class:`~twin.tabulated.TabulatedDynamics`; it is compiled with the θ-terms stage by
:func:`twin.native.build` and used for ramp–hold–release profiles and sequences with the
built-in friction and contact laws (anything else runs the Python loop).
"""

from __future__ import annotations

import ctypes
import math

import numpy as np

from .contact import ContactModel
from .friction import CrankFriction
from .integrator import Integration, split_steps
from .native import OK, NativeUnavailable, load, status
from .profiles import ProfileSequence, RampHoldRelease
from .tabulated import OutOfTable, TabulatedDynamics

__all__ = ["TabulatedRK4"]


class TabulatedRK4:
    """The compiled RK4 loop of :func:`twin.integrator.integrate_rk4` for a tabulated model.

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
        split = np.array(sorted(split_steps(breakpoints, dt, end_time)), dtype=np.int64)
        self._keep = (coefficients, knot_times, knot_torques, points, split)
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
                len(split),
            )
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
                    and table._rhs_channels == 7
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
            self._handle = None

    def integrate(
        self,
        times: np.ndarray,
        torque_full: np.ndarray,
        torque_half: np.ndarray,
        theta: float,
        theta_dot: float,
        report=None,
    ):
        """Like :func:`~twin.integrator.integrate_rk4` (same arguments, same result type).

        Raises:
            FloatingPointError: A non-finite state appeared.
        """
        steps = len(times) - 1
        dt = float(times[1] - times[0])
        full = np.ascontiguousarray(torque_full, dtype=float)
        half = np.ascontiguousarray(torque_half, dtype=float)
        out_theta, out_theta_dot = np.empty(steps + 1), np.empty(steps + 1)
        state = np.array([theta, theta_dot, math.nan, 0.0])
        completed, events, fail = ctypes.c_long(-1), ctypes.c_long(0), ctypes.c_double(0.0)
        chunk = max(1, steps // 100) if report is not None else max(1, steps)
        result = Integration()
        begin, code = 0, OK
        while True:
            end = min(steps, begin + chunk)
            code = self._library.exo_tab_run(
                self._handle,
                dt,
                begin,
                end,
                full.ctypes.data,
                half.ctypes.data,
                state.ctypes.data,
                out_theta.ctypes.data,
                out_theta_dot.ctypes.data,
                ctypes.byref(completed),
                ctypes.byref(events),
                ctypes.byref(fail),
            )
            if code != OK or end == steps:
                break
            begin = end
            if report is not None:
                report(completed.value)
        count = completed.value + 1
        result.crank_angle = out_theta[:count].tolist()
        result.crank_velocity = out_theta_dot[:count].tolist()
        result.payloads = [None] * count
        result.events = events.value
        if code == 1:
            result.stopped_by = OutOfTable(fail.value, self.table.theta_range)
        elif code == 2:
            raise FloatingPointError(f"non-finite crank state at t = {fail.value:.4f} s")
        elif report is not None:
            report(steps)
        return result
