"""Subclassed load laws are honoured in every mode, or refused in words (issue 16 item 4).

A user may subclass the contact, passive or friction law. Each simulation mode either
evaluates that law (same trajectory as the direct model) or raises a typed error: never the
built-in law in its place. Each custom law here is far from its built-in parent, so a mode
that silently substitutes the parent's law fails the trajectory comparison by a wide margin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import (
    CrankFriction,
    ElasticObject,
    ExponentialPassive,
    RampHoldRelease,
    ReducedDynamics,
    SpecError,
    simulate,
)
from twin.analysis.batch import BatchDynamics

CONTACT_ANGLE = 0.8  # crank angle [rad] at which the fingertip meets the object
PROFILE = RampHoldRelease(0.25, ramp_up=0.3, hold=0.3, ramp_down=0.2, rest=0.2)
DURATION = 1.0  # s


class HertzObject(ElasticObject):
    """F = k_h δ^{3/2} (1 + c δ̇ / k) clipped at 0: a Hertz-like law, 30× stiffer at 1 mm."""

    def force_magnitude(self, depth, depth_rate):
        depth_arr = np.asarray(depth, dtype=float)
        rate = np.asarray(depth_rate, dtype=float)
        positive = np.maximum(depth_arr, 0.0)
        force = 30.0 * self.stiffness / math.sqrt(1e-3) * positive**1.5
        force = np.maximum(force * (1.0 + self.damping / self.stiffness * rate), 0.0)
        force = np.where(depth_arr > 0.0, force, 0.0)
        return float(force) if force.ndim == 0 else force


class QuadraticPassive(ExponentialPassive):
    """τ = 3 k q² sign(q) + d q̇: a separable law unlike k (e^{αq} − 1)."""

    def torque(self, angle, angular_velocity):
        q = np.asarray(angle, dtype=float)
        value = 3.0 * self.stiffness * q * np.abs(q) + self.damping * np.asarray(angular_velocity)
        return float(value) if value.ndim == 0 else value


class CubicDampedPassive(ExponentialPassive):
    """τ = k q + d q̇³: damping not linear in q̇, which a table cannot bake."""

    def torque(self, angle, angular_velocity):
        return self.stiffness * np.asarray(angle) + self.damping * np.asarray(angular_velocity) ** 3


class CubicFriction(CrankFriction):
    """τ = 0.03 θ̇³ (no viscous, no Coulomb parameters: the built-in law would give 0)."""

    def torque(self, crank_velocity):
        value = 0.03 * np.asarray(crank_velocity, dtype=float) ** 3
        return float(value) if value.ndim == 0 else value


def _custom_contact(mechanism) -> HertzObject:
    base = ElasticObject.touching_at(mechanism, CONTACT_ANGLE, 0.015, 2000.0, 2.0)
    return HertzObject(base.center, base.radius, base.stiffness, base.damping)


@pytest.fixture(scope="module")
def custom(nominal_mechanism):
    """Direct model and table with all three custom laws (Python θ-terms stage)."""
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CubicFriction(),
        passive=[QuadraticPassive("mcp", 0.05, 1.0, 0.01), QuadraticPassive("pip", 0.03, 1.0)],
        contact=_custom_contact(nominal_mechanism),
        native=False,
    )
    return dyn, dyn.tabulate()


@pytest.fixture(scope="module")
def builtin(nominal_mechanism):
    """The built-in parents of the custom laws (what a silent substitution would compute)."""
    base = _custom_contact(nominal_mechanism)
    return ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(),
        passive=[ExponentialPassive("mcp", 0.05, 1.0, 0.01), ExponentialPassive("pip", 0.03, 1.0)],
        contact=ElasticObject(base.center, base.radius, base.stiffness, base.damping),
        native=False,
    )


def _oracle_acceleration(dyn, theta, theta_dot, torque):
    """θ̈ from the θ-only terms and the custom formulas written out here (not the models)."""
    terms = dyn.theta_terms(theta)
    load = 0.03 * theta_dot**3
    for slot, k, d in ((0, 0.05, 0.01), (1, 0.03, 0.0)):
        q, b = terms.human_angles[slot], terms.human_directions[slot]
        load += b * (3.0 * k * q * abs(q) + d * b * theta_dot)
    depth, gradient = dyn.contact.penetration(terms.fingertip_position)
    slope = float(gradient @ terms.fingertip_lever)
    if depth > 0.0:
        force = 30.0 * 2000.0 / math.sqrt(1e-3) * depth**1.5
        force = max(force * (1.0 + 2.0 / 2000.0 * slope * theta_dot), 0.0)
        load += force * slope
    projection = terms.velocity_coefficient * theta_dot**2 + terms.gravity_torque
    return (torque - load - projection) / terms.effective_inertia


@pytest.mark.parametrize("theta", [0.5, 0.79, 0.82, 0.85])
@pytest.mark.parametrize("theta_dot", [-1.5, 0.0, 2.0])
def test_every_path_evaluates_the_custom_laws(custom, theta, theta_dot):
    dyn, table = custom
    expected = _oracle_acceleration(dyn, theta, theta_dot, 0.1)
    scale = max(1.0, abs(expected))
    assert dyn.acceleration(theta, theta_dot, 0.1) == pytest.approx(expected, abs=1e-9 * scale)
    assert dyn.evaluate(theta, theta_dot, 0.1).crank_acceleration == pytest.approx(
        expected, abs=1e-9 * scale
    )
    assert table.acceleration(theta, theta_dot, 0.1) == pytest.approx(expected, abs=1e-6 * scale)
    array = table.acceleration_array(np.array([theta]), np.array([theta_dot]), 0.1)
    assert float(array[0]) == pytest.approx(expected, abs=1e-6 * scale)


def test_the_custom_laws_are_far_from_their_built_in_parents(custom, builtin):
    """Guard of the test itself: a silent substitution would be visible (> 10 % in θ̈)."""
    dyn, _ = custom
    for theta, theta_dot in ((0.82, 0.0), (0.5, 2.0)):
        mine = dyn.acceleration(theta, theta_dot, 0.1)
        parent = builtin.acceleration(theta, theta_dot, 0.1)
        assert abs(mine - parent) > 0.1 * abs(parent)


def test_direct_and_tabulated_runs_give_the_same_trajectory(custom, builtin):
    dyn, table = custom
    direct = simulate(dyn, PROFILE, DURATION)
    tabulated = simulate(table, PROFILE, DURATION)
    parent = simulate(builtin.tabulate(), PROFILE, DURATION)
    assert direct.crank_angle.max() > CONTACT_ANGLE  # the run does press into the object
    assert len(tabulated.crank_angle) == len(direct.crank_angle)
    assert np.abs(tabulated.crank_angle - direct.crank_angle).max() < 1e-5
    assert np.abs(tabulated.crank_velocity - direct.crank_velocity).max() < 1e-3
    # the built-in laws give a visibly different run (what the old table computed)
    assert abs(parent.crank_angle.max() - direct.crank_angle.max()) > 5e-3
    # the vectorised path agrees with the scalar one along the whole run
    torque = np.array([PROFILE(float(t)) for t in direct.time])
    array = table.acceleration_array(direct.crank_angle, direct.crank_velocity, torque)
    scalar = np.array(
        [
            dyn.acceleration(float(a), float(v), float(m))
            for a, v, m in zip(direct.crank_angle, direct.crank_velocity, torque, strict=True)
        ]
    )
    assert np.abs(array - scalar).max() < 1e-5 * max(1.0, np.abs(scalar).max())


def test_compiled_stage_honours_the_custom_laws_too(nominal_mechanism, custom):
    """The same custom model with the compiled θ-terms stage (when built) gives the same θ̈."""
    python_dyn, _ = custom
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=python_dyn.friction,
        passive=python_dyn.passive,
        contact=python_dyn.contact,
        native=True,  # a missing build is a failure, not a skip
    )
    table = dyn.tabulate()
    for theta, theta_dot in ((0.81, 0.5), (0.83, -1.0)):
        expected = _oracle_acceleration(python_dyn, theta, theta_dot, 0.1)
        scale = max(1.0, abs(expected))
        assert dyn.acceleration(theta, theta_dot, 0.1) == pytest.approx(expected, abs=1e-8 * scale)
        assert table.acceleration(theta, theta_dot, 0.1) == pytest.approx(
            expected, abs=1e-6 * scale
        )


def test_a_law_the_table_cannot_bake_is_refused(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism, passive=[CubicDampedPassive("mcp", 0.05, 1.0, 0.01)], native=False
    )
    with pytest.raises(SpecError, match=r"CubicDampedPassive.*'mcp'.*direct model"):
        dyn.tabulate(points=65)
    # the direct model does honour it: τ = k q + d q̇³
    terms = dyn.theta_terms(0.7)
    q, b = terms.human_angles[0], terms.human_directions[0]
    load = b * (0.05 * q + 0.01 * (b * 1.5) ** 3)
    projection = terms.velocity_coefficient * 1.5**2 + terms.gravity_torque
    assert dyn.acceleration(0.7, 1.5, 0.1) == pytest.approx(
        (0.1 - load - projection) / terms.effective_inertia, rel=1e-10
    )


@pytest.mark.parametrize("law", ["contact", "passive", "friction"])
def test_the_batch_integrator_refuses_a_custom_law(nominal_mechanism, law):
    """The batch evaluates built-in laws from per-sample parameters: a custom one is refused."""
    kwargs = {
        "contact": {"contact": _custom_contact(nominal_mechanism)},
        "passive": {"passive": [QuadraticPassive("mcp", 0.05, 1.0, 0.01)]},
        "friction": {"friction": CubicFriction()},
    }[law]
    table = ReducedDynamics(nominal_mechanism, native=False, **kwargs).tabulate(points=65)
    with pytest.raises(SpecError, match=f"built-in {law} law.*simulate"):
        BatchDynamics(table)
