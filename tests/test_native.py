"""The compiled θ-terms stage (twin/native.py) against the Python implementation.

Both evaluate the same algorithm on the same model; every output must agree to round-off
on the nominal device, the four-bar (continuous joints, nq ≠ nv) and an offset
slider-crank (unaligned revolute and prismatic axes, gravity in the plane), and the
failures must raise the same errors. The physics tests elsewhere (KKT, energy,
Freudenstein) run on the compiled stage, which is the default.
"""

from __future__ import annotations

from dataclasses import fields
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
    ThetaTerms,
    healthy_index_passive,
    simulate,
)
from twin import native as native_stage

TEST_URDF = Path(__file__).resolve().parent / "urdf"
ARRAY_FIELDS = [f.name for f in fields(ThetaTerms) if f.name != "theta"]


def assert_terms_equal(
    native: ThetaTerms, python: ThetaTerms, rtol: float = 1e-10, atol: float = 1e-13
) -> None:
    """Every field equal up to rtol relative to the field's own scale (plus atol near 0)."""
    assert native.theta == python.theta
    for name in ARRAY_FIELDS:
        a = np.asarray(getattr(native, name), dtype=float)
        b = np.asarray(getattr(python, name), dtype=float)
        assert a.shape == b.shape, name
        if name == "closure_residual":
            assert a <= 1e-10 and b <= 1e-10
            continue
        scale = float(np.abs(b).max(initial=0.0))
        assert np.abs(a - b).max(initial=0.0) <= rtol * scale + atol, (name, a, b)


@pytest.fixture(scope="module")
def slider_crank() -> Mechanism:
    return Mechanism.from_urdf(TEST_URDF / "slider_crank.urdf")


def pair(mechanism: Mechanism, **kwargs) -> tuple[ReducedDynamics, ReducedDynamics]:
    return (
        ReducedDynamics(mechanism, native=True, **kwargs),
        ReducedDynamics(mechanism, native=False, **kwargs),
    )


def test_the_compiled_stage_is_built_and_used(nominal_mechanism):
    # the README's test command builds it; a missing build is a failure, not a skip
    assert native_stage.load() is not None, native_stage.status()
    dyn = ReducedDynamics(nominal_mechanism)
    assert dyn.uses_native
    assert dyn.native_status.startswith("in use")
    assert not ReducedDynamics(nominal_mechanism, native=False).uses_native


def test_device_terms_match_python_from_the_reference_branch(nominal_mechanism):
    contact = ElasticObject.touching_at(nominal_mechanism, 1.0, radius=0.02, stiffness=2500.0)
    native, python = pair(nominal_mechanism, contact=contact)
    low, high = nominal_mechanism.reachable_range()
    for theta in np.random.default_rng(3).uniform(low, high, 25):
        native.reset()
        python.reset()
        assert_terms_equal(native.theta_terms(theta), python.theta_terms(theta))


def test_device_terms_match_python_along_the_predictor(nominal_mechanism):
    native, python = pair(nominal_mechanism, gravity=(0.0, 9.81, -3.0))
    low, high = nominal_mechanism.reachable_range()
    for theta in np.linspace(low + 0.01, high - 0.01, 400):  # warm-started sweep
        assert_terms_equal(native.theta_terms(theta), python.theta_terms(theta))


def test_fourbar_continuous_joints_match_python(fourbar):
    native, python = pair(fourbar)
    assert fourbar.reachable_range() == (-np.inf, np.inf)  # the crank turns fully round
    for theta in np.linspace(-2.0 * np.pi, 2.0 * np.pi, 60):
        assert_terms_equal(native.theta_terms(theta), python.theta_terms(theta))


def test_slider_crank_unaligned_and_prismatic_joints_match_python(slider_crank):
    kinds = [joint.shortname() for joint in slider_crank.model.joints[1:]]
    assert kinds == [
        "JointModelRevoluteUnaligned",
        "JointModelRevoluteUnaligned",
        "JointModelPrismaticUnaligned",
    ]
    native, python = pair(slider_crank, gravity=(0.0, -9.81, 0.0))
    low, high = slider_crank.reachable_range()
    for theta in np.random.default_rng(5).uniform(low, high, 20):
        native.reset()
        python.reset()
        terms = native.theta_terms(theta)
        assert_terms_equal(terms, python.theta_terms(theta))
        assert abs(terms.gravity_torque) > 0.0  # gravity lies in the plane of motion


def test_an_explicit_guess_is_honoured(nominal_mechanism):
    native, python = pair(nominal_mechanism)
    guess = nominal_mechanism.close(0.8)
    assert_terms_equal(native.theta_terms(0.81, guess), python.theta_terms(0.81, guess))


def test_joint_limit_errors_match_python(nominal_mechanism):
    # tighten the PIP limits: closing from a guess then lands outside them
    urdf = nominal_mechanism.urdf_xml.replace(
        '<limit lower="-0.7" upper="2" effort="5" velocity="20"/>',
        '<limit lower="-0.7" upper="0.3" effort="5" velocity="20"/>',
    )
    assert urdf != nominal_mechanism.urdf_xml
    tight = Mechanism.from_strings(urdf, nominal_mechanism.spec)
    native, python = pair(tight)
    guess = nominal_mechanism.close(1.5)
    messages = []
    for dyn in (native, python):
        with pytest.raises(ClosureFailed, match="'pip' would be at") as error:
            dyn.theta_terms(1.5, guess)
        messages.append(str(error.value))
    assert messages[0] == messages[1]


def test_non_convergence_errors_match_python(nominal_mechanism):
    # far below the reachable range the loops cannot close: Gauss-Newton stalls
    native, python = pair(nominal_mechanism)
    guess = nominal_mechanism.close(1.8)
    messages = []
    for dyn in (native, python):
        with pytest.raises(ClosureFailed, match="Gauss-Newton did not converge") as error:
            dyn.theta_terms(-1.5, guess)
        assert error.value.residual > 1e-3
        messages.append(str(error.value))
    assert messages[0] == messages[1]


def test_outside_the_reachable_range_names_it(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, native=True)
    with pytest.raises(ClosureFailed, match="reachable crank range"):
        dyn.theta_terms(2.5)


def test_direct_runs_agree_and_forces_match_the_per_state_kkt(nominal_mechanism):
    mech = nominal_mechanism
    kwargs = dict(
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(mech, 0.9, radius=0.02, stiffness=2500.0),
    )
    native, python = pair(mech, **kwargs)
    profile = RampHoldRelease(peak_torque=0.25, ramp_up=0.3, hold=0.4, ramp_down=0.3)
    fast = simulate(native, profile, 1.2, 1e-3)
    slow = simulate(python, profile, 1.2, 1e-3)
    assert np.abs(fast.crank_angle - slow.crank_angle).max() <= 1e-9
    assert np.abs(fast.q - slow.q).max() <= 1e-9
    assert fast.closure_residual.max() <= 1e-10
    assert fast.fingertip_force_norm.max() > 0.1  # the run does press into the object
    # the vectorised forces equal the per-state KKT solution (State.cuff_forces); θ̈ to
    # round-off of the torque balance (1e-12 N·m over I_eff ~ 1e-5 kg·m² near rest)
    scale = np.abs(fast.crank_acceleration).max()
    for index in np.linspace(0, len(fast) - 1, 25).astype(int):
        state = python.evaluate(
            fast.crank_angle[index], fast.crank_velocity[index], fast.motor_torque[index]
        )
        assert abs(state.crank_acceleration - fast.crank_acceleration[index]) <= 1e-8 * scale
        np.testing.assert_allclose(fast.fingertip_force[index], state.fingertip_force, atol=1e-9)
        np.testing.assert_allclose(fast.cuff_forces[index], state.cuff_forces, atol=1e-8)


def test_isometric_contact_runs_agree(nominal_mechanism):
    native, python = pair(nominal_mechanism, contact=IsometricHold(crank_angle=0.6))
    profile = RampHoldRelease(peak_torque=0.2, ramp_up=0.3, hold=0.3, ramp_down=0.2)
    fast, slow = simulate(native, profile, 0.9, 1e-3), simulate(python, profile, 0.9, 1e-3)
    assert np.abs(fast.crank_angle - slow.crank_angle).max() <= 1e-9
    np.testing.assert_allclose(fast.fingertip_force, slow.fingertip_force, atol=1e-8)


def test_disabled_stage_falls_back_to_python(nominal_mechanism, monkeypatch):
    monkeypatch.setattr(native_stage, "_library", None)
    monkeypatch.setenv("EXOTWIN_NATIVE", "0")
    dyn = ReducedDynamics(nominal_mechanism)
    assert not dyn.uses_native
    assert "EXOTWIN_NATIVE=0" in dyn.native_status
    with pytest.raises(native_stage.NativeUnavailable, match="EXOTWIN_NATIVE=0"):
        ReducedDynamics(nominal_mechanism, native=True)
    assert dyn.theta_terms(0.5).closure_residual <= 1e-10


def test_build_errors_are_reported(monkeypatch, tmp_path):
    monkeypatch.setenv("EXOTWIN_NATIVE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native_stage.NativeUnavailable, match="no C\\+\\+ compiler"):
        native_stage.build()
    monkeypatch.setenv("CXX", "false")
    failed = r"compiling closed_chain\.cpp, tabulated_rk4\.cpp and direct_dp5\.cpp failed"
    with pytest.raises(native_stage.NativeUnavailable, match=failed):
        native_stage.build()
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob("*.tmp"))


def test_the_build_is_cached_by_source_and_pinocchio_version(monkeypatch, tmp_path):
    path = native_stage.library_path()
    assert path.is_file()
    assert native_stage.build() == path  # already built: returns at once
    monkeypatch.setenv("CXX", "clang++-does-not-exist")
    assert native_stage.library_path() != path  # another compiler, another key


def test_section_timing_counts_every_evaluation(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, native=True)
    chain = dyn._native
    chain.profile(True)
    chain.read_profile()  # reset
    for theta in np.linspace(0.1, 0.5, 41):
        dyn.theta_terms(theta)
    sections, calls = chain.read_profile()
    assert calls == 41
    assert list(sections) == list(chain.SECTIONS)
    assert all(seconds >= 0.0 for seconds in sections.values())
    assert sections["loop closure Φ(q)=0"] > 0.0
    chain.profile(False)
    dyn.theta_terms(0.6)
    assert chain.read_profile()[1] == 0  # off: nothing counted


# ---------------------------------------------------------------- compiled tabulated RK4
def _both_loops(table, profile, duration, dt=1e-3, theta0=0.0, theta_dot0=0.0):
    """(compiled, Python) results of the same tabulated run (same adaptive algorithm)."""
    from twin.integrator import integrate
    from twin.tabulated import OutOfTable
    from twin.tabulated_compiled import TabulatedRK4

    steps = round(duration / dt)
    times = np.arange(steps + 1) * dt
    breakpoints = list(profile.breakpoints())
    compiled = TabulatedRK4.for_run(table, profile, dt, breakpoints, float(times[-1]))
    assert compiled is not None
    reports: list[int] = []
    fast = compiled.integrate(times, theta0, theta_dot0, report=reports.append)
    contact = table.dynamics.has_contact
    rigid = contact and table.dynamics.contact.rigid
    slow = integrate(
        table._stage,
        profile,
        times,
        theta0,
        theta_dot0,
        (-np.inf, np.inf) if table.periodic else table.theta_range,
        (OutOfTable,),
        breakpoints=breakpoints,
        gap=table.contact_gap if contact else None,
        rigid=rigid,
        slope=table.contact_slope if rigid else None,
        inertia=table.effective_inertia if rigid else None,
    )
    if not fast.end_stop:  # progress reached the last step
        assert reports and reports[-1] == len(fast.crank_angle) - 1
    assert reports == sorted(reports)
    return fast, slow


@pytest.fixture(scope="module")
def object_table(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 0.9, radius=0.02, stiffness=2500.0),
    )
    return dyn.tabulate()


def test_compiled_tabulated_loop_matches_python_through_contact_events(object_table):
    # off-grid breakpoints (ramp of 0.3333 s) and contact engagement / release
    profile = ProfileSequence(
        [RampHoldRelease(0.3, 0.3333, 0.7, 0.4111, rest=0.2), RampHoldRelease(0.1, 0.2, 0.3, 0.2)]
    )
    fast, slow = _both_loops(object_table, profile, profile.duration)
    assert fast.events == slow.events >= 2
    assert len(fast.crank_angle) == len(slow.crank_angle)
    # the same adaptive step sequence (a step-size decision that sits on the acceptance
    # threshold may fall either way at round-off: a few sub-steps in thousands, and each
    # event's Illinois search a probe of 6 evaluations more or fewer), the same states to
    # round-off
    assert abs(fast.substeps - slow.substeps) <= max(2, slow.substeps // 1000)
    slack = max(2, slow.substeps // 1000) + fast.events
    assert abs(fast.evaluations - slow.evaluations) <= 6 * slack
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fast.crank_velocity, slow.crank_velocity, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.work, slow.work, rtol=0, atol=1e-12)
    assert fast.max_local_error == pytest.approx(slow.max_local_error, rel=1e-6)
    assert not fast.end_stop and not slow.end_stop


def test_compiled_tabulated_loop_stops_at_the_table_end_like_python(object_table):
    from twin.tabulated import OutOfTable

    low = object_table.theta_range[0]
    profile = RampHoldRelease(-0.4, 0.1, 2.0, 0.1)  # drives the crank to its extension stop
    fast, slow = _both_loops(object_table, profile, 2.2, theta0=low + 0.05)
    assert fast.end_stop and slow.end_stop
    assert isinstance(fast.stopped_by, OutOfTable)
    assert len(fast.crank_angle) == len(slow.crank_angle)
    assert fast.stop_theta == pytest.approx(slow.stop_theta, abs=1e-9)
    assert abs(fast.stop_theta - low) <= 1e-8  # on the boundary, located as an event
    assert fast.stop_time == pytest.approx(slow.stop_time, abs=1e-12)
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=1e-11)


def test_compiled_loop_matches_python_through_the_rigid_hold(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3, coulomb=2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=IsometricHold(0.7),
    )
    # gravity and the passive finger keep it on the stop at zero torque: a negative torque
    # pulls it off, and it falls back onto the stop (lock, release, lock, release, lock)
    profile = ProfileSequence(
        [RampHoldRelease(0.25, 0.3, 0.5, 0.3, rest=0.2), RampHoldRelease(-0.08, 0.2, 0.2, 0.2)],
        repetitions=2,
    )
    fast, slow = _both_loops(dyn.tabulate(), profile, profile.duration)
    assert fast.events == slow.events >= 4  # lock and release, twice
    assert any(fast.locked) and np.array_equal(fast.locked, slow.locked)
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.impact_loss, slow.impact_loss, rtol=1e-9, atol=1e-15)
    assert fast.impact_loss[-1] > 0.0


def test_tabulated_simulation_uses_the_compiled_loop_and_keeps_its_outputs(object_table):
    profile = RampHoldRelease(0.25, 0.3, 0.4, 0.3)
    trajectory = simulate(object_table, profile, 1.0, 1e-3)
    direct = simulate(object_table.dynamics, profile, 1.0, 1e-3)
    # the tabulated twin interpolates the θ-terms: agreement to the table's accuracy
    assert np.abs(trajectory.crank_angle - direct.crank_angle).max() <= 1e-6
    np.testing.assert_allclose(
        trajectory.fingertip_force, direct.fingertip_force, rtol=0, atol=2e-3
    )


def test_profiles_without_knots_run_the_python_loop(object_table):
    from twin.tabulated_compiled import TabulatedRK4

    def custom(t: float) -> float:
        return 0.1 * t

    assert TabulatedRK4.for_run(object_table, custom, 1e-3, [], 1.0) is None
    trajectory = simulate(object_table, custom, 0.3, 1e-3)
    assert len(trajectory) == 301 and trajectory.crank_angle[-1] > 0.0


def test_compiled_loop_matches_python_with_joint_friction_on_a_rotating_crank():
    """URDF <dynamics damping friction> (joint Coulomb-friction channels) and a periodic
    table (θ wrapped over several turns) in the compiled loop: the Python loop's states."""
    from test_actuator import SPEC, damped_fourbar

    from twin import Mechanism

    mech = Mechanism.from_strings(damped_fourbar((3e-4, 2e-4, 5e-4), (1e-3, 5e-4, 2e-3)), SPEC)
    dyn = ReducedDynamics(mech, gravity=(0.0, -9.81, 0.0), friction=CrankFriction(epsilon=0.1))
    table = dyn.tabulate(points=1025)
    assert table.periodic and len(table._friction_channels) == 3
    profile = ProfileSequence(
        [RampHoldRelease(0.03, 0.1, 0.3, 0.1), RampHoldRelease(-0.02, 0.1, 0.2, 0.1)]
    )
    fast, slow = _both_loops(table, profile, profile.duration, theta_dot0=25.0)
    assert not fast.end_stop and not slow.end_stop
    assert max(fast.crank_angle) > 4 * np.pi  # more than two turns: wrapped, no end stop
    np.testing.assert_allclose(fast.crank_angle, slow.crank_angle, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fast.crank_velocity, slow.crank_velocity, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.work, slow.work, rtol=0, atol=1e-12)
    assert abs(fast.substeps - slow.substeps) <= max(2, slow.substeps // 1000)
    # and the friction really acts: the same run without it differs
    bare = ReducedDynamics(
        Mechanism.from_strings(damped_fourbar((3e-4, 2e-4, 5e-4)), SPEC),
        gravity=(0.0, -9.81, 0.0),
        friction=CrankFriction(epsilon=0.1),
    ).tabulate(points=1025)
    assert not bare._friction_channels
    other, _ = _both_loops(bare, profile, profile.duration, theta_dot0=25.0)
    assert np.abs(np.array(other.crank_angle) - np.array(fast.crank_angle)).max() > 1e-3
    # simulate takes the compiled loop for it now
    run = simulate(table, profile, profile.duration, theta_dot0=25.0)
    np.testing.assert_allclose(run.crank_angle, fast.crank_angle, rtol=0, atol=1e-12)


def test_compiled_cuff_force_products_equal_the_tables(object_table):
    """The compiled operator products (simulate's tabulated outputs) equal the interpolated
    operators applied in numpy, at random states, the grid nodes and both range ends."""
    from twin.tabulated_compiled import cuff_forces

    rng = np.random.default_rng(7)
    low, high = object_table.theta_range
    theta = np.concatenate([rng.uniform(low, high, 500), object_table.grid[::64], [low, high]])
    n = len(theta)
    speed, acceleration = rng.uniform(-3, 3, n), rng.uniform(-50, 50, n)
    torque = rng.uniform(-0.3, 0.3, n)
    want = object_table.cuff_forces(theta, speed, acceleration, torque)
    got = cuff_forces(object_table, theta, speed, acceleration, torque)
    assert np.abs(want).max() > 1.0  # real loads
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    # a rigid hold's statics force replaces the contact law's
    force = rng.uniform(-2, 2, (n, 3))
    np.testing.assert_allclose(
        cuff_forces(object_table, theta, speed, acceleration, torque, force),
        object_table.cuff_forces(theta, speed, acceleration, torque, force),
        rtol=0,
        atol=1e-12 * np.abs(want).max(),
    )


def test_compiled_multipliers_equal_numpy_least_norm_solutions(nominal_mechanism):
    """exo_least_norm_multipliers (a run's cuff forces) equals numpy's normal equations at
    real poses, leaves identically zero rows out without changing the result (λ = 0 there),
    and hands a singular normal matrix back to numpy (None)."""
    dyn = ReducedDynamics(nominal_mechanism)
    low, high = nominal_mechanism.reachable_range()
    thetas = np.random.default_rng(11).uniform(low, high, 40)
    jacobian = np.array([dyn.theta_terms(t).constraint_jacobian for t in thetas])
    rhs = np.random.default_rng(12).normal(size=(len(thetas), dyn.model.nv))
    dependent = np.asarray(nominal_mechanism.dependent_indices)
    zero_rows = np.flatnonzero(~jacobian[0][:, dependent].any(axis=1))
    assert len(zero_rows) == 3  # the planar device's out-of-plane rows
    got = native_stage.least_norm_multipliers(jacobian, rhs, dependent)
    jac_dep = jacobian[:, :, dependent]
    normal = np.einsum("nri,nrj->nij", jac_dep, jac_dep)
    solution = np.linalg.solve(normal, rhs[:, dependent, None])[..., 0]
    want = np.einsum("nri,ni->nr", jac_dep, solution)
    assert got is not None
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())
    assert np.all(got[:, zero_rows] == 0.0)
    singular = jacobian.copy()
    singular[5, :, dependent[0]] = 0.0  # a dependent joint that no loop sees
    assert native_stage.least_norm_multipliers(singular, rhs, dependent) is None


def test_geared_joints_mass_matrix_and_bias_match_python():
    """The whole evaluation's world-frame passes (M, g, bias) carry a rotor's armature on
    any joint as Pinocchio's crba and rnea do: on M's diagonal and as armature·dB/dθ."""
    armature = np.array([2e-4, 5e-5, 1e-3])
    geared = Mechanism.from_urdf(TEST_URDF / "slider_crank.urdf")
    geared.model.armature[:] = armature
    plain = ReducedDynamics(
        Mechanism.from_urdf(TEST_URDF / "slider_crank.urdf"), gravity=(0.0, -9.81, 0.0)
    )
    native, python = pair(geared, gravity=(0.0, -9.81, 0.0))
    assert native.uses_native and np.array_equal(native.model.armature, armature)
    low, high = geared.reachable_range()
    for theta in np.random.default_rng(13).uniform(low, high, 10):
        for dyn in (native, python, plain):
            dyn.reset()
        terms = native.theta_terms(theta)
        assert_terms_equal(terms, python.theta_terms(theta))
        bare = plain.theta_terms(theta)
        B = terms.motion_direction
        assert terms.effective_inertia - bare.effective_inertia == pytest.approx(
            float(armature @ (B * B)), rel=1e-9
        )
