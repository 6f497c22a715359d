"""Dense output: sub-steps longer than the output step, grid rows from the Dormand–Prince
continuous extension (4th order, from the seven FSAL stages), events checked on the rows.

An oscillator with a closed-form solution drives :func:`twin.integrator.integrate` directly;
the nominal device with an elastic object checks the compiled loops (tabulated and direct)
at Δt against Δt/5 through contact onset and release.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import CrankFriction, ElasticObject, RampHoldRelease, ReducedDynamics, simulate
from twin.integrator import integrate

OMEGA = 2.0 * math.pi  # rad/s
AMPLITUDE = 0.5  # rad


def _oscillator(theta, theta_dot, tau, regime):
    """θ̈ = −ω²θ (no non-conservative load: zero power)."""
    return -(OMEGA**2) * theta, 0.0


def _run(duration, dt, tolerance=1e-8, gap=None):
    steps = round(duration / dt)
    times = np.arange(steps + 1) * dt
    return times, integrate(
        _oscillator,
        lambda t: 0.0,
        times,
        AMPLITUDE,
        0.0,
        (-10.0, 10.0),
        (ValueError,),
        gap=gap,
        tolerance=tolerance,
    )


def test_rows_from_the_continuous_extension_match_the_closed_form():
    duration, dt, tolerance = 2.0, 1e-3, 1e-8
    times, run = _run(duration, dt, tolerance)
    theta = np.asarray(run.crank_angle)
    velocity = np.asarray(run.crank_velocity)
    assert len(theta) == len(times)
    # sub-steps are no longer clipped to the grid: several rows per sub-step
    assert run.substeps < len(times) / 5
    assert run.evaluations == 6 * run.substeps + 1  # FSAL, nothing rejected or re-run
    assert run.evaluations < 1.5 * len(times)  # clipped to the grid it was ≥ 6 per row
    # the tolerance's meaning: θ error per second simulated
    exact = AMPLITUDE * np.cos(OMEGA * times)
    assert np.max(np.abs(theta - exact)) <= tolerance * duration
    exact_v = -AMPLITUDE * OMEGA * np.sin(OMEGA * times)
    assert np.max(np.abs(velocity - exact_v)) <= tolerance * duration * OMEGA
    # a grid row that is also a sub-step end equals that end (no interpolation there)
    assert theta[-1] == pytest.approx(AMPLITUDE * np.cos(OMEGA * duration), abs=1e-8)
    # no sub-step end between two rows, so no samples
    assert len(run.samples) == 0


def test_a_contact_window_shorter_than_a_sub_step_is_found_on_the_rows():
    # g > 0 only while θ > 0.99999·A: a window of 2·acos(0.99999)/ω ≈ 1.4 ms around every
    # maximum (t = 0, 1, 2 s), shorter than the mean sub-step
    threshold = 0.99999 * AMPLITUDE
    window = 2.0 * math.acos(0.99999) / OMEGA
    duration = 1.5
    for dt in (1e-3, 2e-4):
        _, run = _run(duration, dt, gap=lambda theta, theta_dot: theta - threshold)
        assert duration / run.substeps > window  # the sub-steps step over the window
        # released after t = 0, engaged and released around t = 1 s
        assert run.events == 3
        onset = [t for t, theta, _ in run.samples if abs(t - 1.0) < window]
        assert len(onset) == 2  # the located onset and release (samples at events)
        # located where the closed form crosses: a θ error ≤ 1e-8 rad at |θ̇| ≈ 0.01 rad/s
        # (the window's edge) is a time error ≤ 1e-6 s
        for t in onset:
            assert abs(t - 1.0) == pytest.approx(window / 2, abs=1e-6)


@pytest.fixture(scope="module")
def object_dynamics(nominal_mechanism):
    return ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 0.9, radius=0.02, stiffness=2500.0),
    )


@pytest.mark.parametrize("mode", ["tabulated", "direct"])
def test_contact_rows_at_one_ms_match_rows_at_a_fifth_of_it(object_dynamics, mode):
    model = object_dynamics.tabulate() if mode == "tabulated" else object_dynamics
    profile = RampHoldRelease(0.3, 0.3, 0.4, 0.3)
    duration, tolerance = 1.2, 1e-8
    coarse = simulate(model, profile, duration, 1e-3, tolerance=tolerance)
    fine = simulate(model, profile, duration, 2e-4, tolerance=tolerance)
    assert coarse.termination is None and fine.termination is None
    assert np.max(np.asarray(coarse.crank_angle)) > 0.9  # the object is reached
    # the same instants: every fifth fine row
    np.testing.assert_allclose(coarse.time, fine.time[::5], rtol=0, atol=1e-12)
    error = np.max(np.abs(coarse.crank_angle - fine.crank_angle[::5]))
    assert error <= tolerance * duration
    speed = np.max(np.abs(coarse.crank_velocity - fine.crank_velocity[::5]))
    assert speed <= tolerance * duration * max(1.0, np.max(np.abs(fine.crank_velocity)))
    # peaks read on rows and sub-step samples agree closely (the finer grid resolves more)
    assert coarse.peak_fingertip_force == pytest.approx(fine.peak_fingertip_force, rel=2e-3)
    assert coarse.peak_crank_speed == pytest.approx(fine.peak_crank_speed, rel=2e-3)
