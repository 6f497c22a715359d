"""Actuator and joint dynamics: reflected rotor inertia and URDF <dynamics> damping/friction."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from _oracles import pinocchio_loop_constraints

from twin import ClosureSpec, CrankFriction, DeviceGeometry, Mechanism, ReducedDynamics, simulate
from twin.exceptions import SpecError
from twin.spec import Actuator

TEST_URDF = Path(__file__).resolve().parent / "urdf"
FOURBAR = (TEST_URDF / "fourbar.urdf").read_text()
SPEC = ClosureSpec.from_file(TEST_URDF / "fourbar.closure.yaml")
ROTOR, RATIO = 3.0e-8, 80.0  # kg·m², -


def damped_fourbar(damping=(0.0, 2e-4, 5e-4), friction=(0.0, 0.0, 0.0)) -> str:
    """The test four-bar with <dynamics> on crank, coupler_joint and rocker."""
    urdf = FOURBAR
    for joint, d, f in zip(("crank", "coupler_joint", "rocker"), damping, friction, strict=True):
        head = f'<joint name="{joint}"'
        start = urdf.index(head)
        axis = urdf.index('<axis xyz="0 0 1"/>', start) + len('<axis xyz="0 0 1"/>')
        urdf = urdf[:axis] + f'<dynamics damping="{d}" friction="{f}"/>' + urdf[axis:]
    return urdf


def constraint_dynamics(model, mech):
    data, constraints, constraint_data = pinocchio_loop_constraints(model, mech)
    settings = pin.ProximalSettings(1e-14, 1e-12, 200)

    def solve(q, v, tau):
        return pin.constraintDynamics(
            model, data, q, v, tau, constraints, constraint_data, settings
        )

    return solve


# ------------------------------------------------------------------ reflected inertia
def test_the_actuator_spec_round_trips_and_bad_values_are_named():
    spec = replace(SPEC, actuator=Actuator(ROTOR, RATIO))
    assert ClosureSpec.from_yaml(spec.to_yaml()) == spec
    assert spec.actuator.reflected_inertia == pytest.approx(RATIO**2 * ROTOR, rel=1e-15)
    text = SPEC.to_yaml() + "actuator: {rotor_inertia_kg_m2: 5e-8, gear_ratio: 64}\n"
    assert ClosureSpec.from_yaml(text).actuator == Actuator(5e-8, 64.0)  # YAML 1.1 '5e-8'
    for bad, field in (
        ("{rotor_inertia_kg_m2: -1.0e-8}", "rotor_inertia_kg_m2"),
        ("{gear_ratio: 0}", "gear_ratio"),
        ("{gear_ratio: fast}", "gear_ratio"),
        ("{torque_constant: 0.01}", "torque_constant"),
    ):
        with pytest.raises(SpecError, match=field):
            ClosureSpec.from_yaml(SPEC.to_yaml() + f"actuator: {bad}\n")


@pytest.mark.parametrize("native", [True, False])
def test_reflected_inertia_adds_exactly_n_squared_j_rotor(native):
    bare = Mechanism.from_strings(FOURBAR, SPEC)
    geared = Mechanism.from_strings(FOURBAR, replace(SPEC, actuator=Actuator(ROTOR, RATIO)))
    plain = ReducedDynamics(bare, native=native)
    driven = ReducedDynamics(geared, native=native)
    assert driven.uses_native == native
    reflected = RATIO**2 * ROTOR
    for theta in np.linspace(-6.0, 6.0, 25):
        with_motor, without = driven.theta_terms(theta), plain.theta_terms(theta)
        assert with_motor.effective_inertia - without.effective_inertia == pytest.approx(
            reflected, rel=1e-12
        )
        # Γ = ½ dI_eff/dθ is unchanged: a constant inertia adds no velocity term
        assert with_motor.velocity_coefficient == pytest.approx(
            without.velocity_coefficient, rel=1e-12, abs=1e-18
        )


def test_reflected_inertia_in_the_tabulated_model():
    bare = Mechanism.from_strings(FOURBAR, SPEC)
    geared = Mechanism.from_strings(FOURBAR, replace(SPEC, actuator=Actuator(ROTOR, RATIO)))
    plain = ReducedDynamics(bare).tabulate(points=513)
    driven = ReducedDynamics(geared).tabulate(points=513)
    thetas = np.linspace(-9.0, 9.0, 101) + 0.0013  # off the grid, over several turns
    difference = driven.rhs_channels(thetas)[:, 0] - plain.rhs_channels(thetas)[:, 0]
    assert np.abs(difference - RATIO**2 * ROTOR).max() <= 1e-12 * RATIO**2 * ROTOR


def test_the_geared_crank_matches_pinocchio_constraint_dynamics():
    geared = Mechanism.from_strings(FOURBAR, replace(SPEC, actuator=Actuator(ROTOR, RATIO)))
    dyn = ReducedDynamics(geared, gravity=(0.0, -9.81, 0.0))
    solve = constraint_dynamics(dyn.model, geared)
    assert dyn.model.armature[geared.independent_index] == RATIO**2 * ROTOR
    for theta, theta_dot, torque in ((0.3, 2.0, 0.01), (2.5, -4.0, -0.02), (-1.0, 1.0, 0.0)):
        state = dyn.evaluate(theta, theta_dot, torque)
        tau = np.zeros(dyn.model.nv)
        tau[geared.independent_index] = torque
        expected = solve(state.q, state.joint_velocities, tau)[geared.independent_index]
        assert abs(expected - state.crank_acceleration) <= 1e-8 * abs(expected)
        assert state.kkt_residual < 1e-10


def test_the_nominal_device_has_its_documented_gearmotor(nominal_mechanism):
    geometry = DeviceGeometry.nominal()
    assert nominal_mechanism.actuator == Actuator(geometry.rotor_inertia, geometry.gear_ratio)
    assert geometry.gear_ratio**2 * geometry.rotor_inertia == pytest.approx(2.048e-4)
    without = Mechanism.from_device(replace(geometry, rotor_inertia=0.0))
    assert without.actuator is None
    with_motor, bare = ReducedDynamics(nominal_mechanism), ReducedDynamics(without)
    for theta in (-0.4, 0.5, 1.8):
        difference = (
            with_motor.theta_terms(theta).effective_inertia
            - bare.theta_terms(theta).effective_inertia
        )
        assert difference == pytest.approx(2.048e-4, rel=1e-12)
    with pytest.raises(SpecError, match="gear_ratio"):
        replace(geometry, gear_ratio=-3.0)


# ------------------------------------------------------------------ URDF joint dynamics
def central_joint_velocity(mech: Mechanism, theta: float, theta_dot: float) -> np.ndarray:
    """q̇ = (dq/dθ) θ̇ from closed configurations at θ ± h (no B, no Jacobian)."""
    h = 1e-5
    q_minus, q_plus = mech.close(theta - h), mech.close(theta + h)
    return pin.difference(mech.model, q_minus, q_plus) / (2 * h) * theta_dot


def test_urdf_damping_is_read_and_dissipates_sum_d_qdot_squared():
    damping = np.array([1e-4, 2e-4, 5e-4])
    mech = Mechanism.from_strings(damped_fourbar(damping), SPEC)
    bare = Mechanism.from_strings(FOURBAR, SPEC)
    assert np.array_equal(mech.joint_damping, damping)
    damped, free = ReducedDynamics(mech), ReducedDynamics(bare)
    rng = np.random.default_rng(2)
    for theta in rng.uniform(-4.0, 4.0, 12):
        theta_dot = rng.uniform(-8.0, 8.0)
        a_damped = damped.acceleration(theta, theta_dot, 0.0)
        a_free = free.acceleration(theta, theta_dot, 0.0)
        inertia = free.theta_terms(theta).effective_inertia
        # power taken out of the motion: I_eff (θ̈_free − θ̈_damped) θ̇
        power = inertia * (a_free - a_damped) * theta_dot
        q_dot = central_joint_velocity(bare, theta, theta_dot)
        assert power == pytest.approx(float(damping @ q_dot**2), rel=1e-7)
        assert damped.theta_terms(theta).joint_damping > 0


def test_urdf_damping_and_friction_match_pinocchio_constraint_dynamics():
    damping, friction = (3e-4, 2e-4, 5e-4), (1e-3, 5e-4, 2e-3)
    mech = Mechanism.from_strings(damped_fourbar(damping, friction), SPEC)
    assert np.array_equal(mech.joint_friction, friction)
    for native in (True, False):
        dyn = ReducedDynamics(
            mech, gravity=(0.0, -9.81, 0.0), friction=CrankFriction(epsilon=0.1), native=native
        )
        solve = constraint_dynamics(dyn.model, mech)
        for theta, theta_dot, torque in ((0.2, 1.5, 0.02), (3.0, -0.05, 0.0), (-2.0, 6.0, -0.01)):
            state = dyn.evaluate(theta, theta_dot, torque)
            v = state.joint_velocities
            tau = -(np.array(damping) * v + np.array(friction) * np.tanh(v / 0.1))
            tau[mech.independent_index] += torque
            expected = solve(state.q, v, tau)[mech.independent_index]
            assert abs(expected - state.crank_acceleration) <= 1e-8 * max(1.0, abs(expected))
            # the hot path agrees with the full state
            fast = dyn.acceleration(theta, theta_dot, torque)
            assert fast == pytest.approx(state.crank_acceleration, rel=1e-12)
            assert state.kkt_residual < 1e-10


def test_joint_dynamics_in_the_tabulated_model_match_direct():
    damping, friction = (3e-4, 2e-4, 5e-4), (1e-3, 5e-4, 2e-3)
    mech = Mechanism.from_strings(damped_fourbar(damping, friction), SPEC)
    dyn = ReducedDynamics(mech, friction=CrankFriction(epsilon=0.1))
    table = dyn.tabulate(points=1025)
    assert table.periodic and table._friction_channels  # wrapped θ, friction channels
    rng = np.random.default_rng(4)
    thetas = rng.uniform(-10.0, 10.0, 40)
    velocities = rng.uniform(-6.0, 6.0, 40)
    direct = np.array(
        [dyn.acceleration(t, v, 0.01) for t, v in zip(thetas, velocities, strict=True)]
    )
    scalar = np.array(
        [table.acceleration(t, v, 0.01) for t, v in zip(thetas, velocities, strict=True)]
    )
    vector = table.acceleration_array(thetas, velocities, 0.01)
    scale = np.abs(direct).max()
    assert np.abs(scalar - direct).max() <= 1e-6 * scale
    assert np.abs(vector - scalar).max() <= 1e-12 * scale


def test_urdf_damping_shows_up_in_the_energy_balance():
    """A free swing of the damped four-bar: E(0) − E(T) = ∫ Σ d_j q̇_j² dt, with q̇ taken
    from the trajectory's own configurations (finite differences), not from B."""
    damping = np.array([2e-5, 4e-5, 6e-5])
    mech = Mechanism.from_strings(damped_fourbar(damping), SPEC)
    dyn = ReducedDynamics(mech, gravity=(0.0, -9.81, 0.0))
    dt = 2e-4
    run = simulate(dyn, lambda t: 0.0, 0.3, dt=dt, theta_dot0=25.0, mode="direct")
    assert run.termination is None
    energy = np.array(
        [sum(dyn.energy(t, v)) for t, v in zip(run.crank_angle, run.crank_velocity, strict=True)]
    )
    q = run.q
    velocities = np.array(
        [pin.difference(mech.model, q[k - 1], q[k + 1]) / (2 * dt) for k in range(1, len(q) - 1)]
    )
    power = (velocities**2) @ damping
    dissipated = float(np.sum(0.5 * (power[1:] + power[:-1])) * dt)  # trapezoid, t[1]..t[-2]
    lost = energy[1] - energy[-2]
    assert dissipated > 0.05 * energy[0]  # damping matters in this run
    assert lost == pytest.approx(dissipated, rel=2e-3)
