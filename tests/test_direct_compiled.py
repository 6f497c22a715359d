"""The compiled whole direct loop (twin/direct_dp5.cpp) against the Python loop.

Both run :mod:`twin.integrator`'s algorithm on the same compiled θ-terms stage with the same
warm starts, so the accepted sub-steps are the same up to round-off (a step-size decision on
the acceptance threshold may fall either way: a few sub-steps in thousands) and the states
agree to round-off — on the nominal device with every built-in load law, through contact
events, the rigid hold and end stops, and on the published-linkage test models. The
trajectory built from the compiled rows equals the one built from Python closures, and the
compiled run is as accurate as the converged reference says.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin import (
    ClosureFailed,
    CrankFriction,
    ElasticObject,
    IsometricHold,
    Mechanism,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    ToleranceNotMet,
    healthy_index_passive,
    simulate,
)
from twin.direct_compiled import DirectDP5, needs_python_loop
from twin.integrator import DEFAULT_TOLERANCE, MAX_EVALUATIONS, MAX_SUBSTEPS
from twin.simulate import _python_direct_loop

TEST_URDF = Path(__file__).resolve().parent / "urdf"
LIMITS = (DEFAULT_TOLERANCE, MAX_SUBSTEPS, MAX_EVALUATIONS)


class PythonLoopDynamics(ReducedDynamics):
    """A ReducedDynamics subclass: simulate() runs it in the Python loop (it may override
    the stage), with the same compiled θ-terms."""


def both_loops(dyn, profile, duration, dt=1e-3, theta0=0.0, theta_dot0=0.0, limits=LIMITS):
    """(compiled, Python) integrations of the same direct run."""
    steps = round(duration / dt)
    times = np.arange(steps + 1) * dt
    compiled = DirectDP5.for_run(dyn, profile)
    assert compiled is not None, needs_python_loop(dyn, profile)
    reports: list[int] = []
    run = compiled.integrate(times, theta0, theta_dot0, *limits, report=reports.append)
    assert run is not None
    slow = _python_direct_loop(dyn, profile, times, theta0, theta_dot0, limits)
    fast = run.integration
    assert reports == sorted(reports)
    if not fast.end_stop:
        assert reports[-1] == steps
    return fast, slow, run


def assert_same_steps(fast, slow, theta_atol=1e-11, velocity_atol=1e-8):
    assert len(fast.crank_angle) == len(slow.crank_angle)
    assert fast.end_stop == slow.end_stop
    if fast.end_stop:
        # the boundary is reached as an event, or a stage fails within 1e-9 rad of it (the
        # same stop; which of the two happens is decided at round-off)
        assert abs(fast.events - slow.events) <= 1
        assert fast.stop_theta == pytest.approx(slow.stop_theta, abs=1e-9)
        assert fast.stop_time == pytest.approx(slow.stop_time, abs=1e-9)
    else:
        assert fast.events == slow.events
    # the same adaptive step sequence: a step-size decision that sits on the acceptance
    # threshold may fall either way at round-off (fast runs: a few sub-steps in hundreds)
    slack = max(5, slow.substeps // 50)
    if fast.end_stop:
        # the last approach differs with the stop's kind (an event located by Illinois, or
        # a stage failure near the boundary that quarters the sub-step until h_min)
        slack += 10
    assert abs(fast.substeps - slow.substeps) <= slack
    # (locating the boundary as an event costs Illinois probes of 6 evaluations each)
    probes = 6 * 20 if fast.end_stop else 0
    assert abs(fast.evaluations - slow.evaluations) <= 7 * slack + probes
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=theta_atol)
    np.testing.assert_allclose(fast.crank_velocity, slow.crank_velocity, rtol=0, atol=velocity_atol)
    np.testing.assert_allclose(fast.work, slow.work, rtol=1e-9, atol=1e-13)
    assert np.array_equal(np.asarray(fast.locked), np.asarray(slow.locked))
    assert fast.end_stop == slow.end_stop
    # the local-error estimate sits near the closure noise (~1e-12 rad): equal to 10 %
    assert fast.max_local_error == pytest.approx(slow.max_local_error, rel=0.1, abs=1e-15)


@pytest.fixture(scope="module")
def loaded(nominal_mechanism):
    """The nominal device with every built-in load law and an elastic object."""
    return ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 0.9, radius=0.02, stiffness=2500.0),
    )


def test_direct_runs_take_the_compiled_loop(loaded):
    assert loaded.uses_native
    assert needs_python_loop(loaded, RampHoldRelease(0.2, 0.3, 0.4, 0.3)) is None


@pytest.mark.parametrize("name", ["exo_finger", "slider_crank", "fourbar"])
def test_the_light_stage_terms_equal_the_full_ones(name):
    # the loop's stages take I_eff, Γ, G from one forward pass (no CRBA / RNEA)
    from twin.direct_compiled import _declare

    path = (
        TEST_URDF.parents[1] / "urdf" / "exo_finger.urdf"
        if name == "exo_finger"
        else TEST_URDF / f"{name}.urdf"
    )
    mechanism = Mechanism.from_urdf(path)
    dyn = ReducedDynamics(mechanism, gravity=(0.3, -9.81, 1.2))
    chain = dyn._native
    assert chain is not None and _declare(chain._library)
    scalars = chain.layout.slices[5]
    low, high = mechanism.reachable_range()
    low, high = max(low, -3.0), min(high, 3.0)
    for theta in np.linspace(low + 0.01, high - 0.01, 7):
        q = mechanism.close(float(theta))
        code, full = chain.terms(float(theta), q, 1e-10)
        chain._library.exo_chain_light(chain._handle, 1)
        try:
            light_code, light = chain.terms(float(theta), q, 1e-10)
        finally:
            chain._library.exo_chain_light(chain._handle, 0)
        assert code == light_code == 0
        inertia, gamma, gravity = full[scalars][1:]
        got = light[scalars][1:]
        assert got[0] == pytest.approx(inertia, rel=1e-12)
        assert got[1] == pytest.approx(gamma, rel=1e-10, abs=1e-12 * inertia)
        assert got[2] == pytest.approx(gravity, rel=1e-10, abs=1e-14)
        assert np.array_equal(light[: len(q)], full[: len(q)])  # the same closed q


def test_compiled_direct_loop_matches_python_through_contact_events(loaded):
    # off-grid breakpoints (ramp of 0.3333 s), contact engagement and release
    profile = ProfileSequence(
        [RampHoldRelease(0.3, 0.3333, 0.5, 0.4111, rest=0.1), RampHoldRelease(0.1, 0.2, 0.2, 0.2)]
    )
    fast, slow, run = both_loops(loaded, profile, profile.duration)
    assert fast.events >= 2 and not fast.end_stop
    assert_same_steps(fast, slow)
    # every grid row's θ-terms come from the loop: the closure is closed there
    assert run.row_terms.shape[0] == len(fast.crank_angle)
    # a stage at an angle already closed reuses it; a grid row inside a sub-step (dense
    # output) is a closure of its own
    assert run.closures <= fast.evaluations + 2 * len(fast.crank_angle)


def test_compiled_direct_loop_matches_python_through_the_rigid_hold(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=IsometricHold(0.7),
    )
    # lock, release, lock, release, lock (as the tabulated loop's test)
    profile = ProfileSequence(
        [RampHoldRelease(0.25, 0.3, 0.5, 0.3, rest=0.2), RampHoldRelease(-0.08, 0.2, 0.2, 0.2)],
        repetitions=2,
    )
    fast, slow, _ = both_loops(dyn, profile, profile.duration)
    assert fast.events >= 4 and any(fast.locked)
    assert_same_steps(fast, slow, theta_atol=1e-10)
    np.testing.assert_allclose(fast.impact_loss, slow.impact_loss, rtol=1e-9, atol=1e-15)
    assert fast.impact_loss[-1] > 0.0


def test_compiled_direct_loop_stops_at_the_range_end_like_python(loaded):
    low = loaded.mechanism.reachable_range()[0]
    profile = RampHoldRelease(-0.4, 0.1, 2.0, 0.1)  # drives the crank to its extension stop
    fast, slow, _ = both_loops(loaded, profile, 1.0, theta0=low + 0.05)
    assert fast.end_stop and slow.end_stop
    assert fast.stop_theta == pytest.approx(slow.stop_theta, abs=1e-9)
    assert abs(fast.stop_theta - low) <= 1e-8  # on the boundary, located as an event
    assert fast.stop_time == pytest.approx(slow.stop_time, abs=1e-9)
    # reached as an event, or a stage failed within 1e-9 rad of the boundary: the same
    # stop, which of the two decided at round-off (assert_same_steps)
    for run in (fast, slow):
        assert run.stopped_by is None or isinstance(run.stopped_by, ClosureFailed)
    assert_same_steps(fast, slow)


@pytest.mark.parametrize(
    ("name", "gravity", "torque", "theta0"),
    [
        ("fourbar", (0.0, -9.81, 0.0), 0.05, None),
        ("slider_crank", (0.0, 0.0, -9.81), 0.3, None),
        ("stiff_fourbar", (0.0, -9.81, 0.0), 0.02, 2.1),
        ("fourbar_stretched", (0.0, -9.81, 0.0), 0.05, None),
        ("onshape_limits", (0.0, -9.81, 0.0), 0.05, None),
        ("continuous_crank", (0.0, -9.81, 0.0), 0.05, None),
    ],
)
def test_compiled_direct_loop_matches_python_on_the_published_linkages(
    name, gravity, torque, theta0
):
    mechanism = Mechanism.from_urdf(TEST_URDF / f"{name}.urdf")
    dyn = ReducedDynamics(mechanism, gravity=gravity, friction=CrankFriction(viscous=1e-4))
    low, high = mechanism.reachable_range()
    start = float(np.clip(0.0 if theta0 is None else theta0, low + 0.01, high - 0.01))
    profile = RampHoldRelease(torque, 0.05, 0.1, 0.05)
    duration = 0.06 if name == "stiff_fourbar" else 0.3
    fast, slow, _ = both_loops(dyn, profile, duration, theta0=start)
    assert_same_steps(fast, slow, theta_atol=1e-10, velocity_atol=1e-7)


def test_urdf_joint_damping_and_friction_run_compiled():
    from test_actuator import SPEC, damped_fourbar

    mechanism = Mechanism.from_strings(damped_fourbar((1e-4, 2e-4, 5e-4), (0.0, 1e-4, 2e-4)), SPEC)
    dyn = ReducedDynamics(mechanism, gravity=(0.0, -9.81, 0.0))
    profile = RampHoldRelease(0.05, 0.05, 0.1, 0.05)
    assert dyn.has_joint_dissipation and needs_python_loop(dyn, profile) is None
    fast, slow, _ = both_loops(dyn, profile, 0.3)
    assert_same_steps(fast, slow)


def test_the_compiled_trajectory_equals_the_python_one(loaded):
    profile = RampHoldRelease(0.3, 0.3, 0.4, 0.3)
    fast = simulate(loaded, profile, 1.2, 1e-3)
    python = PythonLoopDynamics(
        loaded.mechanism,
        friction=loaded.friction,
        passive=loaded.passive,
        contact=loaded.contact,
    )
    assert needs_python_loop(python, profile) is not None
    slow = simulate(python, profile, 1.2, 1e-3)
    assert len(fast) == len(slow)
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fast.crank_acceleration, slow.crank_acceleration, atol=1e-6)
    np.testing.assert_allclose(fast.q, slow.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.fingertip_force, slow.fingertip_force, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.cuff_forces, slow.cuff_forces, rtol=0, atol=1e-7)
    assert fast.closure_residual.max() <= 1e-10
    assert fast.peak_fingertip_force == pytest.approx(slow.peak_fingertip_force, rel=1e-8)
    assert fast.peak_cuff_force == pytest.approx(slow.peak_cuff_force, rel=1e-8)
    assert fast.energy_balance_residual <= 1e-9 * fast.peak_kinetic_energy
    assert fast.work == pytest.approx(slow.work, rel=1e-9)


def test_the_rigid_hold_trajectory_keeps_its_statics(nominal_mechanism):
    hold = IsometricHold(0.7)
    dyn = ReducedDynamics(nominal_mechanism, passive=healthy_index_passive(), contact=hold)
    python = PythonLoopDynamics(nominal_mechanism, passive=healthy_index_passive(), contact=hold)
    profile = RampHoldRelease(0.3, 0.2, 0.5, 0.2)
    fast, slow = simulate(dyn, profile, 1.0), simulate(python, profile, 1.0)
    assert fast.locked.any() and np.array_equal(fast.locked, slow.locked)
    np.testing.assert_allclose(fast.fingertip_force, slow.fingertip_force, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.cuff_forces, slow.cuff_forces, rtol=1e-9, atol=1e-8)
    assert fast.impact_loss == pytest.approx(slow.impact_loss, rel=1e-9)


def test_the_compiled_direct_run_meets_its_tolerance(loaded):
    profile = RampHoldRelease(0.3, 0.3, 0.4, 0.3)
    run = simulate(loaded, profile, 1.2, 1e-3)
    reference = simulate(loaded, profile, 1.2, 1e-3, tolerance=1e-11)
    # θ error per second simulated below the tolerance (1e-8 rad/s)
    assert np.abs(run.crank_angle - reference.crank_angle).max() <= 1e-8 * 1.2
    assert run.evaluations < reference.evaluations


def test_the_work_limit_is_the_same_typed_error(loaded):
    profile = RampHoldRelease(0.3, 0.3, 0.4, 0.3)
    python = PythonLoopDynamics(
        loaded.mechanism, friction=loaded.friction, passive=loaded.passive, contact=loaded.contact
    )
    messages = []
    for dyn in (loaded, python):
        with pytest.raises(ToleranceNotMet, match="max_substeps") as caught:
            simulate(dyn, profile, 0.5, 1e-3, tolerance=1e-14, max_substeps=2)
        messages.append(str(caught.value))
    assert messages[0] == messages[1]


def test_runs_the_compiled_loop_cannot_take_say_why(loaded, nominal_mechanism):
    assert "no knots" in needs_python_loop(loaded, lambda t: 0.1 * t)

    class Stiffer(ElasticObject):
        def force_magnitude(self, depth, depth_rate):
            return 2.0 * super().force_magnitude(depth, depth_rate)

    custom = ReducedDynamics(nominal_mechanism, contact=Stiffer())
    assert "custom contact law Stiffer" in needs_python_loop(custom, RampHoldRelease(0.1))
    python = ReducedDynamics(nominal_mechanism, native=False)
    assert "not in use" in needs_python_loop(python, RampHoldRelease(0.1))
    subclass = PythonLoopDynamics(nominal_mechanism)
    assert "subclass" in needs_python_loop(subclass, RampHoldRelease(0.1))
    # and the Python loop still runs them
    trajectory = simulate(loaded, lambda t: 0.1 * t, 0.2)
    assert len(trajectory) == 201 and trajectory.crank_angle[-1] > 0.0
