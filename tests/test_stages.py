"""The key physics oracles on both θ-terms stages, explicitly (issue 16 item 3).

The physics test files run on the default stage (compiled when it is built). Here every
oracle runs twice, with ``ReducedDynamics(native=True)`` (the compiled stage; a missing build
is a failure, not a skip) and ``native=False`` (the Python stage, what ``EXOTWIN_NATIVE=0``
selects), so a bug in either stage fails a non-differential test:

* KKT: θ̈ and the cuff forces equal the full constrained solution with loads computed by
  tests/_oracles.py;
* gravity: G(θ) = dV/dθ with V from Pinocchio's potential energy of an independent model;
* Lagrange: Γ = ½ dI_eff/dθ, and I_eff = Bᵀ M B with M from an independent CRBA;
* energy: conserved by a free swing under gravity;
* Freudenstein: the four-bar's rocker angle from the closed-form position equation.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from _oracles import LoadCase, kkt_oracle

from twin import CrankFriction, ElasticObject, ReducedDynamics, healthy_index_passive, simulate

STAGES = [pytest.param(True, id="compiled"), pytest.param(False, id="python")]
CRANK, COUPLER, ROCKER, GROUND = 0.02, 0.07, 0.05, 0.06  # tests/urdf/fourbar.urdf


def _potential(mech, gravity, theta: float) -> float:
    """V(θ) [J] of an independent Pinocchio model (own data, own gravity)."""
    model = pin.Model(mech.model)
    model.gravity.linear = np.asarray(gravity, dtype=float)
    return float(pin.computePotentialEnergy(model, model.createData(), mech.close(theta)))


@pytest.mark.parametrize("native", STAGES)
@pytest.mark.parametrize("gravity", [(0.0, 0.0, -9.81), (9.81, 0.0, 0.0), (3.0, 0.0, -9.0)])
def test_gravity_torque_is_the_slope_of_an_independent_potential(
    nominal_mechanism, native, gravity
):
    dyn = ReducedDynamics(nominal_mechanism, gravity=gravity, native=native)
    assert dyn.uses_native is native
    h = 1e-5
    for theta in (-0.2, 0.4, 0.9, 1.4):
        slope = (
            _potential(nominal_mechanism, gravity, theta + h)
            - _potential(nominal_mechanism, gravity, theta - h)
        ) / (2 * h)
        assert abs(slope) > 1e-4  # gravity really loads the crank here
        terms = dyn.theta_terms(theta)
        assert terms.gravity_torque == pytest.approx(slope, rel=1e-6)
        # and it reaches θ̈: at rest with no motor torque, I θ̈ = −G
        assert dyn.acceleration(theta, 0.0, 0.0) * terms.effective_inertia == pytest.approx(
            -slope, rel=1e-6
        )


@pytest.mark.parametrize("native", STAGES)
def test_inertia_and_lagrangian_identity(nominal_mechanism, native):
    """I_eff = Bᵀ M B (independent CRBA) and Γ = ½ dI_eff/dθ."""
    mech = nominal_mechanism
    dyn = ReducedDynamics(mech, native=native)
    model = pin.Model(mech.model)
    data = model.createData()
    h = 1e-5
    for theta in (-0.3, 0.1, 0.6, 1.1, 1.7):
        q = mech.close(theta)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        B = mech.motion_direction(q)
        terms = dyn.theta_terms(theta)
        assert terms.effective_inertia == pytest.approx(float(B @ M @ B), rel=1e-10)
        slope = (
            dyn.theta_terms(theta + h).effective_inertia
            - dyn.theta_terms(theta - h).effective_inertia
        ) / (2 * h)
        assert terms.velocity_coefficient == pytest.approx(0.5 * slope, rel=1e-6)


@pytest.mark.parametrize("native", STAGES)
def test_kkt_oracle_with_loads_computed_by_the_test(nominal_mechanism, native):
    mech = nominal_mechanism
    contact = ElasticObject.touching_at(mech, 0.9, radius=0.02, stiffness=3000.0, damping=3.0)
    passive = healthy_index_passive(damping=5e-3)
    case = LoadCase(
        "loaded",
        gravity=(3.0, 0.0, -9.0),
        friction=(2e-3, 4e-3, 0.05),
        passive=tuple(("dexp", p.joint, p.A, p.B, p.C, p.D, p.E, p.F, p.damping) for p in passive),
        contact=("cylinder", contact.center, contact.radius, 3000.0, 3.0),
    )
    dyn = ReducedDynamics(
        mech,
        gravity=case.gravity,
        friction=CrankFriction(2e-3, 4e-3, 0.05),
        passive=passive,
        contact=contact,
        native=native,
    )
    rng = np.random.default_rng(11)
    low, high = mech.reachable_range()
    pressed = 0
    for _ in range(16):
        theta, theta_dot, torque = (
            rng.uniform(low + 0.01, high - 0.01),
            rng.uniform(-5, 5),
            rng.uniform(-0.3, 0.5),
        )
        expected, cuffs, tip_force = kkt_oracle(mech, case, theta, theta_dot, torque)
        state = dyn.evaluate(theta, theta_dot, torque)
        assert state.crank_acceleration == pytest.approx(expected, rel=1e-8, abs=1e-8)
        assert dyn.acceleration(theta, theta_dot, torque) == pytest.approx(
            expected, rel=1e-8, abs=1e-8
        )
        assert np.abs(state.cuff_forces - cuffs).max() <= 1e-7 * max(1.0, np.abs(cuffs).max())
        assert np.allclose(state.fingertip_force, tip_force, atol=1e-9)
        pressed += bool(np.any(tip_force))
    assert pressed >= 2


@pytest.mark.parametrize("native", STAGES)
def test_energy_is_conserved_in_a_free_swing(nominal_mechanism, native):
    """No friction, passive, contact or torque: ½ I θ̇² + V (V independent) is constant."""
    gravity = (9.81, 0.0, 0.0)
    dyn = ReducedDynamics(nominal_mechanism, gravity=gravity, native=native)
    run = simulate(dyn, lambda t: 0.0, duration=0.6, dt=1e-3, theta0=0.6)
    assert run.termination is None
    energies, kinetic = [], []
    for theta, theta_dot in zip(run.crank_angle[::10], run.crank_velocity[::10], strict=True):
        inertia = dyn.theta_terms(float(theta)).effective_inertia
        kinetic.append(0.5 * inertia * theta_dot**2)
        energies.append(kinetic[-1] + _potential(nominal_mechanism, gravity, float(theta)))
    assert max(kinetic) > 1e-4  # it really swings
    assert np.ptp(energies) <= 1e-6 * max(kinetic)


def _freudenstein(theta: float) -> float:
    """Absolute rocker angle θ4(θ2) from K1 cos θ4 − K2 cos θ2 + K3 = cos(θ2 − θ4)."""
    a, b, c, d = CRANK, COUPLER, ROCKER, GROUND
    k1, k2, k3 = d / a, d / c, (a * a - b * b + c * c + d * d) / (2 * a * c)
    big_a, big_b = k1 - math.cos(theta), -math.sin(theta)
    big_c = k2 * math.cos(theta) - k3
    t = (-big_b + math.sqrt(big_a**2 + big_b**2 - big_c**2)) / (-(big_a + big_c))
    return 2.0 * math.atan(t)


@pytest.mark.parametrize("native", STAGES)
def test_fourbar_closure_matches_freudenstein(fourbar, native):
    dyn = ReducedDynamics(fourbar, native=native)
    assert dyn.uses_native is native
    placement = fourbar.model.jointPlacements[fourbar.model.getJointId("rocker")]
    offset = pin.rpy.matrixToRpy(placement.rotation)[2]
    worst = 0.0
    for theta in np.linspace(0.0, 2 * math.pi, 181):
        terms = dyn.theta_terms(float(theta))
        assert terms.closure_residual <= 1e-10
        rocker = offset + fourbar.joint_angle(terms.q, "rocker")
        worst = max(worst, abs(math.remainder(rocker - _freudenstein(float(theta)), 2 * math.pi)))
    assert worst <= 1e-9
