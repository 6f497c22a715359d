"""Fixed-step RK4 on (θ, θ̇) that keeps its order across the model's kinks.

The right-hand side is smooth except where a torque profile changes slope (known times)
and where the fingertip contact engages or releases (the force max(0, kδ + cδ̇) is only
continuous there). A step that straddles such a point is split exactly at it — profile
breakpoints directly, contact events by regula falsi (Illinois) on the contact gap — so
every sub-step integrates a smooth field and the output grid stays uniform.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RK4Result", "integrate_rk4", "split_steps"]

Acceleration = Callable[[float, float, float], float]


@dataclass
class RK4Result:
    """States on the uniform grid, plus what the first stage returned at each of them."""

    crank_angle: list[float] = field(default_factory=list)
    crank_velocity: list[float] = field(default_factory=list)
    payloads: list[object] = field(default_factory=list)
    stopped_by: Exception | None = None
    events: int = 0


def split_steps(breakpoints, dt: float, end: float) -> dict[int, list[float]]:
    """Steps that hold a breakpoint off the grid: {step index: sorted offsets in it [s]}.

    Args:
        breakpoints: Times where the profile changes slope [s].
        dt: Grid step [s].
        end: Last grid time [s] (breakpoints at or beyond it are ignored).
    """
    out: dict[int, list[float]] = {}
    for b in breakpoints:
        if 0.0 < b < end and abs(b / dt - round(b / dt)) > 1e-9:
            n = int(b // dt)
            out.setdefault(n, []).append(b - n * dt)
    return {n: sorted(v) for n, v in out.items()}


def _rk4_step(accel, profile, t, theta, theta_dot, h, a1, regime=None):
    half = 0.5 * h
    tau_mid = profile(t + half)
    v2 = theta_dot + half * a1
    a2 = accel(theta + half * theta_dot, v2, tau_mid, regime)
    v3 = theta_dot + half * a2
    a3 = accel(theta + half * v2, v3, tau_mid, regime)
    v4 = theta_dot + h * a3
    a4 = accel(theta + h * v3, v4, profile(t + h), regime)
    return (
        theta + h * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
        theta_dot + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0,
    )


def integrate_rk4(
    accel: Acceleration,
    first_stage: Callable[[float, float, float], tuple[float, object]],
    profile: Callable[[float], float],
    times: np.ndarray,
    torque_full: np.ndarray,
    torque_half: np.ndarray,
    theta: float,
    theta_dot: float,
    breakpoints: list[float],
    gap: Callable[[float, float], float] | None,
    end_stop: tuple[type[Exception], ...],
    report: Callable[[int], None] | None = None,
) -> RK4Result:
    """Integrate on the grid ``times``.

    Args:
        accel: θ̈(θ, θ̇, τ_m) [rad/s²].
        first_stage: Like ``accel`` but also returns a payload stored per grid point
            (the direct model returns its full state there).
        profile: τ_m(t) [N·m] for off-grid times (split steps).
        times: Uniform grid [s].
        torque_full, torque_half: τ_m on the grid and at the mid-points [N·m].
        theta, theta_dot: Initial state [rad, rad/s].
        breakpoints: Times where the profile changes slope [s].
        gap: Contact gap g(θ, θ̇) [m]; the contact force is active iff g > 0 (None: no
            contact).
        end_stop: Exceptions that mean the crank left its range (the run ends there).
        report: Progress callback taking the number of completed steps.
    """
    steps = len(times) - 1
    dt = float(times[1] - times[0])
    half = 0.5 * dt
    split = split_steps(breakpoints, dt, float(times[-1]))
    result = RK4Result()
    tau_full, tau_half = torque_full.tolist(), torque_half.tolist()
    try:
        a1, payload = first_stage(theta, theta_dot, tau_full[0])
        result.crank_angle.append(theta)
        result.crank_velocity.append(theta_dot)
        result.payloads.append(payload)
        g_start = gap(theta, theta_dot) if gap is not None else 0.0
        for n in range(steps):
            t = n * dt
            if n in split:
                inner = sorted(b - t for b in breakpoints if t < b < t + dt)
                theta_next, theta_dot_next = _piecewise(
                    accel, profile, t, theta, theta_dot, [*inner, dt], a1
                )
            else:
                tau_mid = tau_half[n]
                v2 = theta_dot + half * a1
                a2 = accel(theta + half * theta_dot, v2, tau_mid)
                v3 = theta_dot + half * a2
                a3 = accel(theta + half * v2, v3, tau_mid)
                v4 = theta_dot + dt * a3
                a4 = accel(theta + dt * v3, v4, tau_full[n + 1])
                theta_next = theta + dt * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
                theta_dot_next = theta_dot + dt * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
            if gap is not None:
                g_end = gap(theta_next, theta_dot_next)
                if (g_start > 0.0) != (g_end > 0.0):
                    theta_next, theta_dot_next = _through_event(
                        accel, profile, gap, t, theta, theta_dot, dt, a1, g_start, g_end
                    )
                    g_end = gap(theta_next, theta_dot_next)
                    result.events += 1
                g_start = g_end
            if not (math.isfinite(theta_next) and math.isfinite(theta_dot_next)):
                raise FloatingPointError(f"non-finite crank state at t = {times[n + 1]:.4f} s")
            theta, theta_dot = theta_next, theta_dot_next
            a1, payload = first_stage(theta, theta_dot, tau_full[n + 1])
            result.crank_angle.append(theta)
            result.crank_velocity.append(theta_dot)
            result.payloads.append(payload)
            if report is not None:
                report(n + 1)
    except end_stop as error:
        result.stopped_by = error
    return result


def _piecewise(accel, profile, t, theta, theta_dot, ends, a1):
    """RK4 through consecutive sub-steps ending at ``ends`` (offsets from t) [s]."""
    start = 0.0
    for end in ends:
        h = end - start
        if h > 1e-15:
            if start > 0.0:
                a1 = accel(theta, theta_dot, profile(t + start), None)
            theta, theta_dot = _rk4_step(accel, profile, t + start, theta, theta_dot, h, a1)
        start = end
    return theta, theta_dot


def _through_event(accel, profile, gap, t, theta, theta_dot, dt, a1, g_start, g_end):
    """Split a step at the contact event g = 0 (Illinois regula falsi on the step size).

    With damping the contact force jumps at engagement, so each side is integrated in its
    own regime (the contact forced off before the event and on after it, or the reverse):
    no stage ever samples the other side of the jump.
    """
    before, after = g_start > 0.0, g_end > 0.0
    a_start = accel(theta, theta_dot, profile(t), before)
    low, high, g_low, g_high = 0.0, dt, g_start, g_end
    side = 0
    h = 0.5 * dt
    for _ in range(60):
        h = (low * g_high - high * g_low) / (g_high - g_low)
        if not low < h < high:
            h = 0.5 * (low + high)
        g = gap(*_rk4_step(accel, profile, t, theta, theta_dot, h, a_start, before))
        if abs(g) < 1e-15 or high - low <= 1e-12 * dt:
            break
        if (g > 0.0) == before:
            low, g_low = h, g
            if side == -1:
                g_high *= 0.5
            side = -1
        else:
            high, g_high = h, g
            if side == 1:
                g_low *= 0.5
            side = 1
    event_theta, event_velocity = _rk4_step(accel, profile, t, theta, theta_dot, h, a_start, before)
    a_event = accel(event_theta, event_velocity, profile(t + h), after)
    return _rk4_step(accel, profile, t + h, event_theta, event_velocity, dt - h, a_event, after)
