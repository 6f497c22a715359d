"""Error-controlled integration of the reduced model on (θ, θ̇), with events.

Dormand–Prince 5(4) with FSAL on (θ, θ̇, W), W the work of every non-conservative load
(motor − friction − contact − passive, integrated alongside the state by the same scheme).
The output grid stays uniform (``dt``); the sub-steps are not clipped to it: each adapts so
that the embedded local-error estimate stays below ``tolerance · h`` (error per unit step:
the θ error [rad] below ``tolerance`` per second simulated; the θ̇ error likewise in rad/s
per second, relative to |θ̇| above 1 rad/s — the iterative loop closure makes the direct
right-hand side noisy at ~1e-12 relative, a floor an absolute velocity test would hit at
high accelerations), bounded by a work limit and by ``H_MAX`` output steps. The step taken
is the largest rung of a geometric ladder dt·2^(j/16) not above the controller's proposal,
so that round-off differences between this loop and the compiled ones (tabulated_rk4.cpp,
direct_dp5.cpp, the batch) do not change the step sequence.

Grid rows inside a sub-step come from the Dormand–Prince continuous extension (dense
output, 4th order, from the seven FSAL stages; :func:`_dense`, the same operations as
dp5_core.hpp); a row that coincides with a sub-step end (within 1e-12·dt) is that end.
W at the rows is interpolated the same way, so the energy balance holds at the rows.

The right-hand side is smooth except at known points, and every sub-step integrates a
smooth field:

* torque-profile kinks (breakpoints) and the run's end: sub-steps end exactly there;
* contact onset/release (the penalty force max(0, kδ + cδ̇) is only continuous): each
  sub-step runs in the regime it started in; the gap is checked at every grid row inside
  an accepted sub-step (from the dense output) and at its end, so a contact shorter than a
  sub-step is not stepped over when it spans a row; a change of sign is located by
  Illinois regula falsi on the sub-step length, between the last state without the change
  (the start or a row) and the first with it, re-integrating from the sub-step's start
  (not on the dense polynomial: the located state is a true DP5 step end), and the run
  continues in the other regime;
* a rigid stop (isometric hold): reaching it (gap 0 → > 0) is a plastic impact — θ locks,
  θ̇ → 0 and the kinetic energy lost is recorded; the lock releases when the free crank
  acceleration would point away from the stop (the contact force would turn negative);
  that instant is located on τ_m(t). A lock needs the crank deeper than the stop and
  than where the sub-step started, so a crank released on the stop (its gap of rounding
  size) is not re-locked where it stands;
* end stops (the crank reaching the model's range, checked at rows and sub-step ends): a
  sub-step whose stages leave the range is shortened until the crank sits on the boundary,
  and the run ends there.

Samples (for peaks between rows) are the ends of sub-steps that hold no grid row, and every
event; with sub-steps longer than the grid the rows themselves resolve the peaks.

A torque jump without a declared breakpoint is passed by a vanishing sub-step (its error
bounded by the tolerance of one output step). A sub-step that still fails below
``1e-10 · dt``, more than ``max_substeps`` sub-steps in one output step or more than
``max_evaluations`` right-hand-side evaluations in the run raise
:class:`~twin.exceptions.ToleranceNotMet` (never a fake end stop).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from .exceptions import ToleranceNotMet

__all__ = [
    "DEFAULT_TOLERANCE",
    "MAX_EVALUATIONS",
    "MAX_SUBSTEPS",
    "Integration",
    "integrate",
    "split_steps",
]

#: Default tolerance: θ (and θ̇) error per second simulated [rad/s, rad/s²].
DEFAULT_TOLERANCE = 1e-8
#: Default work limit: accepted plus rejected sub-steps within one output step.
MAX_SUBSTEPS = 20_000
#: Default work limit: right-hand-side evaluations in one run.
MAX_EVALUATIONS = 20_000_000

#: stage(θ, θ̇, τ_m, regime) → (θ̈ [rad/s²], power of the non-conservative loads [W]).
Stage = Callable[[float, float, float, "bool | None"], tuple[float, float]]
#: What ``payload(θ)`` returns (direct mode: :class:`~twin.dynamics.ThetaTerms`).
PayloadT = TypeVar("PayloadT")

# Dormand–Prince 5(4) tableau
_C2, _C3, _C4, _C5 = 1 / 5, 3 / 10, 4 / 5, 8 / 9
_A21 = 1 / 5
_A31, _A32 = 3 / 40, 9 / 40
_A41, _A42, _A43 = 44 / 45, -56 / 15, 32 / 9
_A51, _A52, _A53, _A54 = 19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729
_A61, _A62, _A63, _A64, _A65 = 9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656
_B1, _B3, _B4, _B5, _B6 = 35 / 384, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84
_E1, _E3, _E4, _E5, _E6, _E7 = (
    71 / 57600,
    -71 / 16695,
    71 / 1920,
    -17253 / 339200,
    22 / 525,
    -1 / 40,
)
# its continuous extension (Hairer's DOPRI5 dense output, 4th order; k2 has no weight)
_D1 = -12715105075 / 11282082432
_D3 = 87487479700 / 32700410799
_D4 = -10690763975 / 1880347072
_D5 = 701980252875 / 199316789632
_D6 = -1453857185 / 822651844
_D7 = 69997945 / 29380423
#: Shortest sub-step, relative to the output step.
_H_MIN = 1e-10
#: Longest sub-step, relative to the output step (the rows check events in between; a
#: bound below the compiled loops' progress chunks keeps progress reports every 1 %).
H_MAX = 16.0
#: The crank is "on" a range boundary within this distance [rad].
_STOP_REACH = 1e-9
#: A stage failure within this distance of a range boundary [rad] is the end stop.
_STOP_ZONE = 1e-5


@dataclass
class Integration(Generic[PayloadT]):
    """What :func:`integrate` returns: the grid states and the run's accuracy evidence.

    The series are lists from :func:`integrate` and arrays from the compiled loop
    (:mod:`twin.tabulated_compiled`), with the same values: read them with ``np.asarray``.

    Attributes:
        crank_angle: θ per grid point [rad].
        crank_velocity: θ̇ per grid point [rad/s].
        work: W per grid point: work of the non-conservative loads since t = 0 [J].
        impact_loss: Kinetic energy lost in plastic impacts since t = 0, per grid point [J].
        locked: Whether the crank is held by the rigid stop at each grid point.
        payloads: What ``payload(θ)`` returned per grid point (direct mode: θ-terms).
        stopped_by: The exception a stage raised at the end stop (``None`` when the crank
            reached the boundary without one, or ran to the end).
        end_stop: Whether the run ended at an end stop.
        stop_time: Time the end stop was reached [s] (``None`` without one).
        stop_theta: Crank angle there [rad].
        events: Contact events (onset, release, lock, unlock).
        impacts: (time [s], θ [rad], energy lost [J]) per plastic impact.
        samples: (t [s], θ [rad], θ̇ [rad/s]) at the end of every accepted sub-step that
            holds no grid point, and at every event (just before a plastic impact): where
            peaks between grid points are read (the output grid may step over a short
            contact transient resolved by shorter sub-steps).
        max_local_error: Largest accepted local θ-error estimate [rad].
        evaluations: Right-hand-side evaluations.
        substeps: Accepted sub-steps.
        rejected: Rejected sub-steps.
        jumps: Vanishing sub-steps passed over a jump of τ_m(t) (profiles that jump
            without declaring breakpoints).
    """

    crank_angle: list[float] | np.ndarray = field(default_factory=list)
    crank_velocity: list[float] | np.ndarray = field(default_factory=list)
    work: list[float] | np.ndarray = field(default_factory=list)
    impact_loss: list[float] | np.ndarray = field(default_factory=list)
    locked: list[bool] | np.ndarray = field(default_factory=list)
    payloads: list[PayloadT] = field(default_factory=list)
    stopped_by: Exception | None = None
    end_stop: bool = False
    stop_time: float | None = None
    stop_theta: float | None = None
    events: int = 0
    impacts: list[tuple[float, float, float]] = field(default_factory=list)
    samples: list[tuple[float, float, float]] | np.ndarray = field(default_factory=list)
    max_local_error: float = 0.0
    evaluations: int = 0
    substeps: int = 0
    rejected: int = 0
    jumps: int = 0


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


def _dp5(stage, profile, t, theta, v, work, h, a1, p1, regime):
    """One Dormand–Prince step → (θ, θ̇, W, a7, p7, θ-error, θ̇-error, stages).

    ``stages`` holds what the continuous extension needs: the stage velocities, the stage
    accelerations and the stage powers (k1, k3 … k7 of θ, θ̇ and W; k2 has no weight).
    """
    v2 = v + h * _A21 * a1
    a2, _ = stage(theta + h * _A21 * v, v2, profile(t + _C2 * h), regime)
    v3 = v + h * (_A31 * a1 + _A32 * a2)
    a3, p3 = stage(theta + h * (_A31 * v + _A32 * v2), v3, profile(t + _C3 * h), regime)
    v4 = v + h * (_A41 * a1 + _A42 * a2 + _A43 * a3)
    a4, p4 = stage(theta + h * (_A41 * v + _A42 * v2 + _A43 * v3), v4, profile(t + _C4 * h), regime)
    v5 = v + h * (_A51 * a1 + _A52 * a2 + _A53 * a3 + _A54 * a4)
    a5, p5 = stage(
        theta + h * (_A51 * v + _A52 * v2 + _A53 * v3 + _A54 * v4),
        v5,
        profile(t + _C5 * h),
        regime,
    )
    v6 = v + h * (_A61 * a1 + _A62 * a2 + _A63 * a3 + _A64 * a4 + _A65 * a5)
    a6, p6 = stage(
        theta + h * (_A61 * v + _A62 * v2 + _A63 * v3 + _A64 * v4 + _A65 * v5),
        v6,
        profile(t + h),
        regime,
    )
    theta_new = theta + h * (_B1 * v + _B3 * v3 + _B4 * v4 + _B5 * v5 + _B6 * v6)
    v_new = v + h * (_B1 * a1 + _B3 * a3 + _B4 * a4 + _B5 * a5 + _B6 * a6)
    work_new = work + h * (_B1 * p1 + _B3 * p3 + _B4 * p4 + _B5 * p5 + _B6 * p6)
    a7, p7 = stage(theta_new, v_new, profile(t + h), regime)
    error_theta = h * (_E1 * v + _E3 * v3 + _E4 * v4 + _E5 * v5 + _E6 * v6 + _E7 * v_new)
    error_v = h * (_E1 * a1 + _E3 * a3 + _E4 * a4 + _E5 * a5 + _E6 * a6 + _E7 * a7)
    stages = (
        (v, v3, v4, v5, v6, v_new),
        (a1, a3, a4, a5, a6, a7),
        (p1, p3, p4, p5, p6, p7),
    )
    return theta_new, v_new, work_new, a7, p7, error_theta, error_v, stages


def _dense(y0, y1, k, h, sigma):
    """Dormand–Prince continuous extension (4th order) at σ = (t − t0)/h of a sub-step.

    ``y0``, ``y1`` the component at the sub-step's ends, ``k`` its stage derivatives
    (k1, k3 … k7), ``h`` the sub-step [s]. The same operations as dp5_core.hpp.
    """
    k1, k3, k4, k5, k6, k7 = k
    difference = y1 - y0
    spline = h * k1 - difference
    fourth = difference - h * k7 - spline
    fifth = h * (_D1 * k1 + _D3 * k3 + _D4 * k4 + _D5 * k5 + _D6 * k6 + _D7 * k7)
    rest = 1.0 - sigma
    return y0 + sigma * (difference + rest * (spline + sigma * (fourth + rest * fifth)))


def _rung(h: float, dt: float) -> float:
    """The sub-step taken for the controller's proposal h [s]: the largest of the geometric
    ladder dt·2^(j/16) not above it. Round-off differences between the loops (Python,
    compiled, batch) then leave the step sequence unchanged (the same as dp5_core.hpp)."""
    return dt * 2.0 ** (math.floor(16.0 * math.log2(h / dt)) / 16.0)


def _illinois(function, low, high, f_low, f_high, width):
    """Root of ``function`` in (low, high) (signs of f_low, f_high differ) by Illinois."""
    side = 0
    x = 0.5 * (low + high)
    for _ in range(80):
        x = (low * f_high - high * f_low) / (f_high - f_low)
        if not low < x < high:
            x = 0.5 * (low + high)
        f = function(x)
        if f == 0.0 or high - low <= width:
            break
        if (f > 0.0) == (f_low > 0.0):
            low, f_low = x, f
            if side == -1:
                f_high *= 0.5
            side = -1
        else:
            high, f_high = x, f
            if side == 1:
                f_low *= 0.5
            side = 1
    return x


def integrate(
    stage: Stage,
    profile: Callable[[float], float],
    times: np.ndarray,
    theta: float,
    theta_dot: float,
    theta_range: tuple[float, float],
    end_stop: tuple[type[Exception], ...],
    breakpoints: Sequence[float] = (),
    gap: Callable[[float, float], float] | None = None,
    rigid: bool = False,
    slope: Callable[[float], float] | None = None,
    inertia: Callable[[float], float] | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    max_substeps: int = MAX_SUBSTEPS,
    max_evaluations: int = MAX_EVALUATIONS,
    payload: Callable[[float], PayloadT] | None = None,
    report: Callable[[int], None] | None = None,
) -> Integration[PayloadT]:
    """Integrate on the uniform grid ``times`` with error control and events.

    Args:
        stage: θ̈ and the power of the non-conservative loads at (θ, θ̇, τ_m) in a contact
            regime (``None`` decide from the state, ``False`` contact off, ``True`` on).
        profile: τ_m(t) [N·m].
        times: Uniform output grid [s].
        theta, theta_dot: Initial state [rad, rad/s].
        theta_range: The model's crank range [rad]; reaching it ends the run (end stop).
        end_stop: Exceptions a stage raises outside the range (carrying ``.theta``).
        breakpoints: Times where the profile changes slope [s].
        gap: Contact gap g(θ, θ̇) [m]: contact iff g > 0 (None: no contact).
        rigid: The contact is a rigid stop (lock on reaching it) rather than a penalty law.
        slope: dδ/dθ(θ) [m/rad] of the rigid stop (the side it pushes on).
        inertia: I_eff(θ) [kg·m²] (impact losses of the rigid stop).
        tolerance: Local error per unit step [rad/s] (θ; θ̇ in rad/s per second, relative
            to |θ̇| above 1 rad/s).
        max_substeps: Sub-steps (accepted + rejected) allowed within one output step.
        max_evaluations: Right-hand-side evaluations allowed in the run.
        payload: Called with θ at every grid point; results kept in ``payloads``.
        report: Progress callback taking the number of completed steps.

    Raises:
        ToleranceNotMet: The tolerance cannot be met within the work limit.
        FloatingPointError: A non-finite state appeared.
    """
    if not (math.isfinite(tolerance) and tolerance > 0.0):
        raise ValueError(f"tolerance must be > 0, got {tolerance!r}")
    steps = len(times) - 1
    dt = float(times[1] - times[0])
    low, high = float(theta_range[0]), float(theta_range[1])
    h_min = _H_MIN * dt
    # the series, appended to as lists here (the compiled loop returns arrays)
    angles: list[float] = []
    velocities: list[float] = []
    works: list[float] = []
    losses: list[float] = []
    locks: list[bool] = []
    samples: list[tuple[float, float, float]] = []
    out: Integration[PayloadT] = Integration(
        crank_angle=angles,
        crank_velocity=velocities,
        work=works,
        impact_loss=losses,
        locked=locks,
        samples=samples,
    )
    counter = [0]

    def rhs(th, thd, tau, regime):
        counter[0] += 1
        return stage(th, thd, tau, regime)

    def push(th: float, t: float) -> float:
        """Free crank acceleration towards the rigid stop at θ̇ = 0 (≥ 0: held)."""
        accel = rhs(th, 0.0, profile(t), False)[0]
        return accel if slope is None or slope(th) >= 0.0 else -accel

    # contact regime: penalty contacts run each sub-step in the regime they started in
    regime: bool | None = None
    g_prev = 0.0
    locked = False
    impact_total = 0.0
    if gap is not None:
        g_prev = gap(theta, theta_dot)
        if rigid:
            regime = False
            if g_prev > 0.0:  # on the stop from the start (simulate refuses deeper)
                energy = 0.5 * inertia(theta) * theta_dot**2 if inertia is not None else 0.0
                if energy:
                    out.impacts.append((0.0, theta, energy))
                    impact_total += energy
                theta_dot = 0.0
                locked = push(theta, 0.0) >= 0.0
                g_prev = gap(theta, 0.0)  # the real gap: see the lock test
        else:
            regime = g_prev > 0.0
    work = 0.0
    t = 0.0
    a, p = rhs(theta, theta_dot, profile(0.0), regime)
    h = dt
    ordered = sorted(float(b) for b in breakpoints)

    def record(th: float, thd: float, w: float) -> None:
        angles.append(th)
        velocities.append(thd)
        works.append(w)
        losses.append(impact_total)
        locks.append(locked)
        if payload is not None:
            out.payloads.append(payload(th))

    def fail(reason: str) -> ToleranceNotMet:
        return ToleranceNotMet(tolerance, t, theta, reason)

    record(theta, theta_dot, work)
    index = 0
    n = 0
    attempts = 0
    t_end = float(times[steps])
    near = 1e-12 * dt
    h_max = H_MAX * dt
    while True:
        # the grid rows the state has reached (the rows inside a sub-step were written
        # from its continuous extension when it was accepted)
        while n < steps and float(times[n + 1]) <= t + near:
            n += 1
            attempts = 0
            record(theta, theta_dot, work)
            if report is not None:
                report(n)
        if n >= steps:
            break
        t_next = float(times[n + 1])
        while index < len(ordered) and ordered[index] <= t + near:
            index += 1
        # sub-steps end exactly at breakpoints and at the run's end, not at the grid
        hard = ordered[index] if index < len(ordered) and ordered[index] < t_end - near else t_end
        if locked:
            seg_end = min(hard, t_next)
            if push(theta, seg_end) >= 0.0:
                t = seg_end
                continue
            p_start = push(theta, t)
            t = _illinois(
                lambda s, held=theta: push(held, s),
                t,
                seg_end,
                p_start if p_start != 0.0 else 1e-300,
                push(theta, seg_end),
                1e-13 * dt,
            )
            locked, theta_dot = False, 0.0
            g_prev = gap(theta, 0.0) if gap is not None else 0.0
            out.events += 1
            a, p = rhs(theta, 0.0, profile(t), regime)
            continue
        attempts += 1
        if attempts > max_substeps:
            raise fail(
                f"more than {max_substeps} sub-steps within the output step of "
                f"{dt:g} s (max_substeps)"
            )
        if counter[0] > max_evaluations:
            raise fail(f"more than {max_evaluations} right-hand-side evaluations")
        remaining = hard - t
        rung = _rung(h, dt)
        clipped = rung >= remaining
        step = remaining if clipped else rung
        try:
            th_n, v_n, w_n, a_n, p_n, e_th, e_v, ks = _dp5(
                rhs, profile, t, theta, theta_dot, work, step, a, p, regime
            )
        except end_stop as error:
            bad = float(getattr(error, "theta", math.nan))
            at_end = bad >= high - _STOP_ZONE or bad <= low + _STOP_ZONE
            if at_end and (min(high - theta, theta - low) <= _STOP_REACH or step <= h_min):
                out.stopped_by, out.stop_time, out.stop_theta = error, t, theta
                out.end_stop = True
                break
            if step <= h_min:
                raise fail(f"the model failed at θ = {bad:.6g} rad ({error})") from error
            h = 0.25 * step
            out.rejected += 1
            continue
        scale = tolerance * step
        err = max(abs(e_th), abs(e_v) / max(1.0, abs(theta_dot))) / scale
        if not math.isfinite(err) or not (math.isfinite(th_n) and math.isfinite(v_n)):
            if step <= h_min:
                raise FloatingPointError(f"non-finite crank state at t = {t:.6f} s")
            h = 0.25 * step
            out.rejected += 1
            continue
        if err > 1.0:
            if step > h_min:
                h = step * max(0.1, 0.9 * err**-0.25)
                out.rejected += 1
                continue
            # a vanishing sub-step still over the tolerance per unit step: a jump of
            # τ_m(t) at its start (a profile without breakpoints); passed if its
            # error is within the tolerance of a whole output step
            if max(abs(e_th), abs(e_v) / max(1.0, abs(theta_dot))) > tolerance * dt:
                raise fail(f"the sub-step fell below {h_min:.3g} s")
            out.jumps += 1
        # accepted. Grid rows inside the sub-step come from its continuous extension,
        # each checked for an event (the crank leaving the range, the gap changing sign)
        # before it is written, then the sub-step's end: an event is located between the
        # last state without one (the start or a row) and the first with one.
        t_new = hard if clipped else t + step
        sampled = t_new < t_next - near  # no grid row in the sub-step: its end is a sample
        event = None
        base, f_base, bound = 0.0, 0.0, high
        last_th, last_v = theta, theta_dot
        g_n = 0.0
        while n < steps and float(times[n + 1]) < t_new - near:
            t_row = float(times[n + 1])
            sigma = (t_row - t) / step
            th_r = _dense(theta, th_n, ks[0], step, sigma)
            v_r = _dense(theta_dot, v_n, ks[1], step, sigma)
            if th_r > high or th_r < low:
                event, end_offset, bound = "end", t_row - t, high if th_r > high else low
                f_end = th_r - bound
            elif gap is not None:
                g_r = gap(th_r, v_r)
                if rigid:
                    # an impact moves the crank deeper than the stop and than where
                    # the sub-step started: a crank released on the stop (θ̇ = 0, its
                    # gap ±1e-20 m of rounding) is not re-locked where it stands
                    if g_r > 0.0 and g_r > g_prev:
                        event = "lock"
                elif (g_r > 0.0) != regime:
                    event = "contact"
                if event is not None:
                    end_offset, f_end = t_row - t, g_r
            if event is not None:
                break
            n += 1
            attempts = 0
            record(th_r, v_r, _dense(work, w_n, ks[2], step, sigma))
            if report is not None:
                report(n)
            base, last_th, last_v = t_row - t, th_r, v_r
        if event is None:
            if th_n > high or th_n < low:
                event, end_offset, bound = "end", step, high if th_n > high else low
                f_end = th_n - bound
            elif gap is not None:
                g_n = gap(th_n, v_n)
                if rigid:
                    if g_n > 0.0 and g_n > g_prev:  # (as at the rows above)
                        event = "lock"
                elif (g_n > 0.0) != regime:
                    event = "contact"
                end_offset, f_end = step, g_n
        if event is not None:
            start = (t, theta, theta_dot, work, a, p)

            def probe(
                s,
                start: tuple[float, float, float, float, float, float] = start,
                side=regime,
            ):
                return _dp5(rhs, profile, *start[:4], s, *start[4:], side)

            def measure(s, probe=probe, event=event, bound=bound):
                th_s, v_s = probe(s)[:2]
                if event == "end" or gap is None:  # without a gap the end is the only event
                    return th_s - bound
                return gap(th_s, v_s)

            f_base = last_th - bound if event == "end" or gap is None else gap(last_th, last_v)
            if f_base == 0.0 or (f_base > 0.0) == (f_end > 0.0):
                f_base = -f_end if f_end != 0.0 else -1e-300
            s = _illinois(measure, base, end_offset, f_base, f_end, 1e-12 * dt)
            th_n, v_n, w_n, a_n, p_n, e_th, e_v, ks = probe(s)
            step = s
            clipped = False
            t_new = t + step
            sampled = True
        out.max_local_error = max(out.max_local_error, abs(e_th))
        out.substeps += 1
        t, theta, theta_dot, work, a, p = t_new, th_n, v_n, w_n, a_n, p_n
        if sampled:
            samples.append((t, theta, theta_dot))
        if event is None:
            if gap is not None:
                g_prev = g_n
            grown = step * min(5.0, 0.9 * max(err, 1e-10) ** -0.25)
            h = min(max(h, grown) if clipped else grown, h_max)
            continue
        out.events += 1
        if event == "end":
            out.end_stop, out.stop_time, out.stop_theta = True, t, theta
            break
        if event == "contact":
            regime = not regime
            g_prev = 0.0
            a, p = rhs(theta, theta_dot, profile(t), regime)
        else:  # plastic impact on the rigid stop
            energy = 0.5 * inertia(theta) * theta_dot**2 if inertia is not None else 0.0
            out.impacts.append((t, theta, energy))
            impact_total += energy
            theta_dot = 0.0
            g_prev = gap(theta, 0.0) if gap is not None else 0.0
            locked = push(theta, t) >= 0.0
            a, p = rhs(theta, 0.0, profile(t), regime)
        h = min(max(h, step, 1e-3 * dt), h_max)
    out.evaluations = counter[0]
    return out
