"""The vectorised batch twin reproduces the serial tabulated twin, sample by sample."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    ExponentialPassive,
    RampHoldRelease,
    ReducedDynamics,
    SpecError,
    simulate,
)
from twin.analysis.batch import BatchDynamics, BatchParameters, simulate_batch
from twin.analysis.inverse import rest_crank_angle

MCP = ("mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68)
PIP = ("pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31)
#: Off-grid breakpoints (0.5003 s) exercise the split steps.
PROFILE = RampHoldRelease(0.07, 0.5003, 1.0, 0.5, rest=0.3)
DURATION = 2.5


def _passive(scale: float = 1.0, shift_deg: float = 0.0) -> list:
    models = [
        DoubleExponentialPassive.from_published(
            j, A * scale, B, C * scale, D, E + shift_deg, F + shift_deg, 5e-3
        )
        for j, A, B, C, D, E, F in (MCP, PIP)
    ]
    # the paper's form at the DIP (shifts do not apply to it in the patient model, but the
    # batch supports them): k (e^{α(q−δ)} − 1)
    models.append(ExponentialPassive("dip", 2e-3 * scale, 1.5, 5e-3))
    return models


def _dynamics(mech, contact=None, friction=(1e-3, 3e-3), passive=None) -> ReducedDynamics:
    return ReducedDynamics(
        mech,
        friction=CrankFriction(*friction, 0.05),
        passive=passive if passive is not None else _passive(),
        contact=contact,
    )


@pytest.fixture(scope="module")
def free_table(nominal_mechanism):
    return _dynamics(nominal_mechanism).tabulate((-0.44, 1.84))


@pytest.fixture(scope="module")
def contact_table(nominal_mechanism):
    contact = ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 2500.0, 2.0)
    return _dynamics(nominal_mechanism, contact).tabulate((-0.44, 1.84))


def test_recovered_cubics_equal_the_table_interpolants(contact_table):
    batch = BatchDynamics(contact_table)
    theta = np.random.default_rng(3).uniform(*contact_table.theta_range, 200)
    channels = batch.channels(theta)
    rhs = contact_table.rhs_channels(theta)
    mech = contact_table.mechanism
    q_cols = [mech.model.joints[mech.model.getJointId(j)].idx_q for j in mech.human_joints]
    np.testing.assert_allclose(channels[:, :3], rhs[:, :3], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(
        channels[:, 3:6], contact_table.configuration(theta)[:, q_cols], atol=1e-11
    )
    B = contact_table.motion_direction(theta)[:, list(mech.human_joint_indices)]
    np.testing.assert_allclose(channels[:, 6:9], B, atol=1e-10)
    np.testing.assert_allclose(channels[:, 9:11], rhs[:, 5:7], atol=1e-12)


def test_acceleration_matches_the_serial_table(contact_table):
    batch = BatchDynamics(contact_table)
    rng = np.random.default_rng(4)
    theta = rng.uniform(*contact_table.theta_range, 100)
    theta_dot = rng.uniform(-4.0, 4.0, 100)
    params = BatchParameters.nominal(contact_table, 100)
    got = batch.acceleration(theta, theta_dot, 0.12, params)
    want = np.array(
        [contact_table.acceleration(a, b, 0.12) for a, b in zip(theta, theta_dot, strict=True)]
    )
    # the serial table interpolates the baked P(θ); the batch recomputes τ_i from q_i(θ)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6 * np.abs(want).max())


def test_identical_samples_equal_simulate_in_free_motion(free_table):
    serial = simulate(free_table, PROFILE, DURATION, theta0=0.8)
    run = simulate_batch(
        free_table, PROFILE, DURATION, BatchParameters.nominal(free_table, 3), theta0=0.8
    )
    assert serial.termination is None and np.all(np.isnan(run.end_stop_time))
    for s in range(3):
        np.testing.assert_allclose(run.crank_angle[:, s], serial.crank_angle, atol=1e-9)
        # simulate is error controlled now, the batch is fixed-step RK4: RK4's own error
        np.testing.assert_allclose(run.crank_velocity[:, s], serial.crank_velocity, atol=5e-6)
    steps = np.arange(0, len(serial.time), 97)
    out = run.outputs(steps)
    np.testing.assert_allclose(out["cuff_forces"][:, 1], serial.cuff_force_norms[steps], atol=1e-6)
    np.testing.assert_allclose(
        out["joint_angles"][:, 2, 0], serial.joint_angles["mcp"][steps], atol=1e-9
    )
    np.testing.assert_allclose(
        run.peak_speed, np.abs(serial.crank_velocity).max(), rtol=1e-8, atol=1e-10
    )


def test_identical_samples_equal_simulate_with_contact(contact_table):
    serial = simulate(contact_table, PROFILE, DURATION, theta0=0.8)
    run = simulate_batch(
        contact_table, PROFILE, DURATION, BatchParameters.nominal(contact_table, 2), theta0=0.8
    )
    assert serial.fingertip_force_norm.max() > 0.3  # the object is really pressed
    # the batch is fixed-step RK4 and does not split contact events per sample (O(Δt²)
    # locally at engagement), the serial run is error controlled: measured 3e-5 rad and
    # 0.6 % on the peak force with the geared nominal device; bounded here at 2x that
    np.testing.assert_allclose(run.crank_angle[:, 0], serial.crank_angle, atol=1e-4)
    assert run.peak_fingertip_force[0] == pytest.approx(
        serial.fingertip_force_norm.max(), rel=1.2e-2
    )


def test_per_sample_parameters_equal_a_twin_built_with_them(nominal_mechanism, free_table):
    """Each sample equals a serial run of a table whose models carry that sample's values."""
    cases = [
        (2.0, 10.0, (2e-3, 5e-3)),
        (1.3, -5.0, (0.0, 1e-3)),
    ]
    params = BatchParameters.nominal(free_table, len(cases))
    joints = list(free_table.mechanism.human_joints)
    scale = np.array([[c[0]] * 3 for c in cases])
    shift = np.array([[math.radians(c[1])] * 2 + [0.0] for c in cases])
    params = params.replace(
        joints,
        stiffness_scale=scale,
        rest_shift=shift,
        viscous=[c[2][0] for c in cases],
        coulomb=[c[2][1] for c in cases],
    )
    run = simulate_batch(free_table, PROFILE, DURATION, params, theta0=0.8)
    for s, (k, shift_deg, friction) in enumerate(cases):
        table = _dynamics(
            nominal_mechanism, friction=friction, passive=_passive(k, shift_deg)
        ).tabulate((-0.44, 1.84))
        serial = simulate(table, PROFILE, DURATION, theta0=0.8)
        assert serial.termination is None
        np.testing.assert_allclose(run.crank_angle[:, s], serial.crank_angle, atol=2e-7)
    assert np.abs(run.crank_angle[:, 0] - run.crank_angle[:, 1]).max() > 1e-2  # they matter


def test_contact_stiffness_per_sample(nominal_mechanism, contact_table):
    params = BatchParameters.nominal(contact_table, 2).replace(contact_stiffness=[2500.0, 5000.0])
    run = simulate_batch(contact_table, PROFILE, DURATION, params, theta0=0.8)
    stiff = ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 5000.0, 2.0)
    serial = simulate(
        _dynamics(nominal_mechanism, stiff).tabulate((-0.44, 1.84)), PROFILE, DURATION, theta0=0.8
    )
    np.testing.assert_allclose(run.crank_angle[:, 1], serial.crank_angle, atol=1.2e-4)
    assert run.peak_fingertip_force[1] > run.peak_fingertip_force[0]


def test_end_stop_freezes_the_sample_like_simulate_ends_the_run(free_table):
    strong = RampHoldRelease(0.3, 0.5, 1.0, 0.5)
    serial = simulate(free_table, strong, 2.0, theta0=0.8)
    assert serial.termination is not None
    params = BatchParameters.nominal(free_table, 2).replace(torque_scale=[1.0, 0.1])
    run = simulate_batch(free_table, strong, 2.0, params, theta0=0.8)
    n = len(serial.time)
    assert run.end_stop_time[0] == pytest.approx(serial.time[-1], abs=1e-12)
    np.testing.assert_allclose(run.crank_angle[:n, 0], serial.crank_angle, atol=1e-9)
    assert np.all(run.crank_angle[n:, 0] == run.crank_angle[n - 1, 0])  # frozen
    assert np.all(run.crank_velocity[n:, 0] == 0.0)
    assert np.isnan(run.end_stop_time[1])


def test_rest_angles_and_bad_arguments(free_table):
    batch = BatchDynamics(free_table)
    params = BatchParameters.nominal(free_table, 2).replace(stiffness_scale=[[1.0] * 3, [3.0] * 3])
    rest = batch.rest_angles(params)
    assert rest[0] == pytest.approx(rest_crank_angle(free_table), abs=1e-5)
    assert abs(batch.acceleration(rest, np.zeros(2), 0.0, params)).max() < 1e-6
    assert abs(rest[1] - rest[0]) > 1e-3  # a stiffer finger rests elsewhere
    with pytest.raises(SpecError, match="outside the table"):
        simulate_batch(free_table, PROFILE, 1.0, params, theta0=3.0)
    with pytest.raises(SpecError, match="unknown batch parameter"):
        params.replace(stiffnes=1.0)
    with pytest.raises(SpecError, match="finite"):
        params.replace(viscous=[math.nan, 0.0])
