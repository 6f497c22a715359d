"""Reduced dynamics against independent oracles: KKT, Pinocchio, Lagrange, energy."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from _oracles import pinocchio_loop_constraints

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    ExponentialPassive,
    JointNotFound,
    ReducedDynamics,
    SpecError,
    simulate,
)


def loaded_dynamics(mech) -> ReducedDynamics:
    return ReducedDynamics(
        mech,
        gravity=(3.0, 0.0, -9.0),
        friction=CrankFriction(viscous=2e-3, coulomb=4e-3, epsilon=0.05),
        passive=[
            DoubleExponentialPassive.from_published(
                "mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68, damping=5e-3
            ),
            ExponentialPassive("pip", stiffness=0.01, alpha=1.5, damping=3e-3),
        ],
        contact=ElasticObject.touching_at(mech, 0.9, radius=0.02, stiffness=3000.0, damping=3.0),
    )


def numpy_kkt(dyn: ReducedDynamics, state) -> tuple[np.ndarray, np.ndarray]:
    """Full constrained solution [M Aᵀ; A 0][q̈; −λ] = [τ − h; −Ȧ q̇] (least squares)."""
    mech, model, data = dyn.mechanism, dyn.model, dyn.model.createData()
    q, v = state.q, state.joint_velocities
    nv, m = model.nv, 3 * mech.n_loops
    tau = np.zeros(nv)
    tau[mech.independent_index] = state.motor_torque - state.friction_torque
    for index, torque in zip(mech.human_joint_indices, state.passive_joint_torques, strict=True):
        tau[index] -= torque
    tau -= mech.frame_jacobian(q, mech.contact_frame).T @ state.fingertip_force
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.rnea(model, data, q, v, np.zeros(nv))
    A = mech.constraint_jacobian(q)
    A_dot = mech.constraint_jacobian_time_variation(q, v)
    kkt = np.block([[M, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([tau - h, -A_dot @ v])
    solution = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    return solution[:nv], -solution[nv:]


def random_states(mech, count, seed=7):
    rng = np.random.default_rng(seed)
    low, high = mech.reachable_range()
    return [
        (rng.uniform(low + 0.01, high - 0.01), rng.uniform(-6.0, 6.0), rng.uniform(-0.3, 0.5))
        for _ in range(count)
    ]


def test_reduced_acceleration_equals_the_full_kkt_solution(nominal_mechanism):
    dyn = loaded_dynamics(nominal_mechanism)
    crank = nominal_mechanism.independent_index
    in_contact = 0
    for theta, theta_dot, torque in random_states(nominal_mechanism, 24):
        state = dyn.evaluate(theta, theta_dot, torque)
        q_ddot, multipliers = numpy_kkt(dyn, state)
        assert abs(q_ddot[crank] - state.crank_acceleration) <= 1e-8 * abs(q_ddot[crank])
        # the multipliers are the cuff forces (min-norm λ; planar loops: no y component)
        assert np.abs(-multipliers.reshape(-1, 3) - state.cuff_forces).max() <= 1e-8 * max(
            1.0, np.abs(state.cuff_forces).max()
        )
        assert state.kkt_residual < 1e-9
        in_contact += np.linalg.norm(state.fingertip_force) > 0
    assert in_contact >= 3  # the contact term was exercised


def test_reduced_acceleration_equals_pinocchio_constraint_dynamics(nominal_mechanism):
    mech = nominal_mechanism
    dyn = ReducedDynamics(mech, gravity=(0.0, 0.0, -9.81))
    model = dyn.model
    data, constraints, constraint_data = pinocchio_loop_constraints(model, mech)
    settings = pin.ProximalSettings(1e-14, 1e-10, 200)
    for theta, theta_dot, torque in random_states(mech, 20, seed=11):
        state = dyn.evaluate(theta, theta_dot, torque)
        tau = np.zeros(model.nv)
        tau[mech.independent_index] = torque
        q_ddot = pin.constraintDynamics(
            model,
            data,
            state.q,
            state.joint_velocities,
            tau,
            constraints,
            constraint_data,
            settings,
        )
        expected = q_ddot[mech.independent_index]
        assert abs(expected - state.crank_acceleration) <= 1e-8 * abs(expected)
        forces = np.array([d.contact_force.linear for d in constraint_data])
        assert np.abs(forces + state.cuff_forces).max() <= 1e-7 * max(1.0, np.abs(forces).max())


def test_projection_term_obeys_the_lagrangian_identity(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism)
    h = 1e-5
    for theta in (-0.3, 0.1, 0.6, 1.1, 1.7):
        terms = dyn.theta_terms(theta)
        slope = (
            dyn.theta_terms(theta + h).effective_inertia
            - dyn.theta_terms(theta - h).effective_inertia
        ) / (2 * h)
        assert terms.velocity_coefficient == pytest.approx(0.5 * slope, rel=1e-6)
        # proj(θ, θ̇) = Γ θ̇² + G exactly (quadratic in θ̇): compare two velocities
        for theta_dot in (0.5, 3.0):
            state = dyn.evaluate(theta, theta_dot, 0.0)
            projection = -state.crank_acceleration * terms.effective_inertia
            assert projection == pytest.approx(
                terms.velocity_coefficient * theta_dot**2 + terms.gravity_torque, rel=1e-10
            )


def test_gravity_torque_is_the_slope_of_the_potential_energy(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, gravity=(9.81, 0.0, 0.0))
    h = 1e-5
    for theta in (0.0, 0.8, 1.5):
        slope = (dyn.energy(theta + h, 0.0)[1] - dyn.energy(theta - h, 0.0)[1]) / (2 * h)
        assert dyn.theta_terms(theta).gravity_torque == pytest.approx(slope, rel=1e-6)


@pytest.mark.parametrize("mode", ["direct", "tabulated"])
def test_energy_is_conserved_without_friction_passive_or_torque(nominal_mechanism, mode):
    dyn = ReducedDynamics(nominal_mechanism, gravity=(9.81, 0.0, 0.0))  # hand pointing down
    trajectory = simulate(dyn, lambda t: 0.0, duration=2.0, dt=1e-3, theta0=0.6, mode=mode)
    assert trajectory.termination is None
    energies = np.array(
        [
            sum(dyn.energy(th, thd))
            for th, thd in zip(trajectory.crank_angle, trajectory.crank_velocity, strict=True)
        ]
    )
    kinetic = np.array(
        [
            dyn.energy(th, thd)[0]
            for th, thd in zip(trajectory.crank_angle, trajectory.crank_velocity, strict=True)
        ]
    )
    assert kinetic.max() > 1e-4  # it really swings
    assert np.ptp(energies) <= 1e-6 * kinetic.max()


def test_friction_and_passive_terms_enter_with_their_signs(nominal_mechanism):
    free = ReducedDynamics(nominal_mechanism)
    rubbing = ReducedDynamics(nominal_mechanism, friction=CrankFriction(1e-2, 0.0))
    stiff = ReducedDynamics(nominal_mechanism, passive=[ExponentialPassive("mcp", 0.05, 2.0)])
    base = free.acceleration(1.0, 2.0, 0.1)
    assert rubbing.acceleration(1.0, 2.0, 0.1) < base  # friction opposes θ̇ > 0
    assert stiff.acceleration(1.0, 2.0, 0.1) < base  # a flexed MCP resists flexion
    state = stiff.evaluate(1.0, 2.0, 0.1)
    mcp = nominal_mechanism.human_joints.index("mcp")
    assert state.passive_torque == pytest.approx(
        state.terms.human_directions[mcp] * state.passive_joint_torques[mcp]
    )


def test_contact_force_pushes_back_along_the_fingertip_path(nominal_mechanism):
    contact = ElasticObject.touching_at(
        nominal_mechanism, 0.9, radius=0.02, stiffness=3000.0, damping=0.0
    )
    dyn = ReducedDynamics(nominal_mechanism, contact=contact)
    before = dyn.evaluate(0.85, 0.0, 0.1)
    assert np.linalg.norm(before.fingertip_force) == 0.0
    inside = dyn.evaluate(1.0, 0.0, 0.1)
    force = inside.fingertip_force
    assert np.linalg.norm(force) > 0.1
    assert inside.external_torque == pytest.approx(float(inside.terms.fingertip_lever @ force))
    assert inside.external_torque > 0  # the object resists further flexion


def test_bad_construction_arguments_are_named(nominal_mechanism):
    with pytest.raises(JointNotFound, match="'thumb' not in model"):
        ReducedDynamics(nominal_mechanism, passive=[ExponentialPassive("thumb", 0.1, 1.0)])
    with pytest.raises(SpecError, match="gravity"):
        ReducedDynamics(nominal_mechanism, gravity=(0.0, float("nan"), 0.0))


def test_fingertip_lever_is_the_fingertip_velocity_per_crank_velocity(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism)
    h = 1e-6
    mech = nominal_mechanism
    for theta in (0.2, 1.3):
        lever = dyn.theta_terms(theta).fingertip_lever
        numeric = (
            mech.frame_position(mech.close(theta + h), "fingertip")
            - mech.frame_position(mech.close(theta - h), "fingertip")
        ) / (2 * h)
        assert np.abs(lever - numeric).max() < 1e-8
        assert dyn.theta_terms(theta).mechanical_advantage == pytest.approx(
            1 / np.linalg.norm(numeric), rel=1e-6
        )
