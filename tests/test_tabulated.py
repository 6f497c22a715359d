"""The tabulated twin reproduces the direct model."""

from __future__ import annotations

import numpy as np
import pytest

from twin import (
    CrankFriction,
    ElasticObject,
    OutOfTable,
    ReducedDynamics,
    SpecError,
    healthy_index_passive,
)


@pytest.fixture(scope="module")
def loaded(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 3e-3, 0.05),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 2500.0, 2.0),
    )
    return dyn, dyn.tabulate()


def test_interpolated_acceleration_matches_the_direct_model(loaded):
    dyn, table = loaded
    rng = np.random.default_rng(5)
    low, high = table.theta_range
    for _ in range(40):
        theta, theta_dot, torque = (
            rng.uniform(low, high),
            rng.uniform(-5, 5),
            rng.uniform(-0.2, 0.4),
        )
        direct = dyn.acceleration(theta, theta_dot, torque)
        assert table.acceleration(theta, theta_dot, torque) == pytest.approx(
            direct, rel=1e-6, abs=1e-6
        )
        assert float(table.acceleration_array(theta, theta_dot, torque)) == pytest.approx(
            table.acceleration(theta, theta_dot, torque), rel=1e-12
        )


def test_interpolated_outputs_match_the_direct_model(loaded):
    dyn, table = loaded
    mech = dyn.mechanism
    for theta, theta_dot, torque in ((0.3, 1.0, 0.1), (1.05, -2.0, 0.3), (1.2, 0.5, 0.25)):
        state = dyn.evaluate(theta, theta_dot, torque)
        q = table.configuration(np.array([theta]))[0]
        assert np.abs(q - state.q).max() < 1e-9
        assert mech.closure_residual(q) < 1e-10
        assert np.abs(table.motion_direction(theta) - state.terms.motion_direction).max() < 1e-8
        force = table.fingertip_force(np.array([theta]), theta_dot)[0]
        assert np.abs(force - state.fingertip_force).max() < 1e-6 * max(1.0, np.abs(force).max())
        cuffs = table.cuff_forces(np.array([theta]), theta_dot, state.crank_acceleration, torque)[0]
        assert np.abs(cuffs - state.cuff_forces).max() < 1e-6 * max(1.0, np.abs(cuffs).max())


def test_outside_the_table_is_a_typed_error(loaded):
    _, table = loaded
    with pytest.raises(OutOfTable, match="outside the tabulated range"):
        table.acceleration(2.0, 0.0, 0.0)
    with pytest.raises(OutOfTable):
        table.rhs_channels(np.array([0.0, -1.0]))


def test_table_range_must_be_reachable(loaded):
    dyn, _ = loaded
    with pytest.raises(SpecError, match="reachable range"):
        dyn.tabulate(theta_range=(-1.0, 1.0))
    with pytest.raises(SpecError, match="at least 8"):
        dyn.tabulate(points=4)


def test_tabulating_a_range_that_ends_near_a_dead_point():
    from twin import DeviceGeometry, Mechanism

    # Buchholz proportions for a 185 mm hand: the range ends near a linkage dead point,
    # where the predictor must not carry the table onto another branch
    mech = Mechanism.from_device(DeviceGeometry.nominal().fitted(0.049, 0.026455, 0.017945))
    table = ReducedDynamics(mech).tabulate()
    assert table.theta_range == mech.reachable_range()
    assert table.closure_residual_max <= 1e-10
    q = table.configuration(table.grid)
    assert np.abs(q - mech.sample(table.grid)).max() < 1e-9
