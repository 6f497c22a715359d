"""The batch twin reproduces the serial tabulated twin, sample by sample.

Each sample runs the serial run's error-controlled loop (compiled, or the Python loop for
profiles without knots) on the table a serial twin with that sample's models builds, so a
sample equals the serial run of the same inputs to round-off.
"""

from __future__ import annotations

import math
from pathlib import Path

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
from twin.exceptions import StartsInContact, ToleranceNotMet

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
    assert run.compiled
    for s in range(3):  # the same loop on the same table: equal to round-off
        np.testing.assert_allclose(run.crank_angle[:, s], serial.crank_angle, atol=1e-12)
        np.testing.assert_allclose(run.crank_velocity[:, s], serial.crank_velocity, atol=1e-10)
    steps = np.arange(0, len(serial.time), 97)
    out = run.outputs(steps)
    np.testing.assert_allclose(out["cuff_forces"][:, 1], serial.cuff_force_norms[steps], atol=1e-6)
    np.testing.assert_allclose(
        out["joint_angles"][:, 2, 0], serial.joint_angles["mcp"][steps], atol=1e-9
    )
    np.testing.assert_allclose(run.peak_speed, serial.peak_crank_speed, rtol=1e-10)
    assert np.all(run.max_local_error > 0.0)
    assert run.max_local_error[0] == pytest.approx(serial.max_local_error, rel=1e-6)


def test_identical_samples_equal_simulate_with_contact(contact_table):
    serial = simulate(contact_table, PROFILE, DURATION, theta0=0.8)
    run = simulate_batch(
        contact_table, PROFILE, DURATION, BatchParameters.nominal(contact_table, 2), theta0=0.8
    )
    assert serial.fingertip_force_norm.max() > 0.3  # the object is really pressed
    # contact onset and release located per sample, as the serial run does
    np.testing.assert_allclose(run.crank_angle[:, 0], serial.crank_angle, atol=1e-11)
    # θ̇ within the integration tolerance (1e-8 rad/s per second): where the crank sticks in
    # the object (θ̇ ≈ 1e-10 rad/s, Coulomb friction's tanh at its steepest) the batch's
    # recovered passive cubics and the serial table's baked P(θ) differ at round-off, and
    # that round-off moves θ̇ by ~1e-9 rad/s, while θ agrees to 3e-12 rad
    np.testing.assert_allclose(run.crank_velocity[:, 0], serial.crank_velocity, atol=1e-8)
    # the peak over the sub-steps (the serial run's), from the tabulated depth channel
    assert run.peak_fingertip_force[0] == pytest.approx(serial.peak_fingertip_force, rel=1e-7)
    assert run.peak_speed[0] == pytest.approx(serial.peak_crank_speed, rel=1e-10)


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
        np.testing.assert_allclose(run.crank_angle[:, s], serial.crank_angle, atol=1e-11)
        np.testing.assert_allclose(run.crank_velocity[:, s], serial.crank_velocity, atol=1e-9)
    assert np.abs(run.crank_angle[:, 0] - run.crank_angle[:, 1]).max() > 1e-2  # they matter


def test_contact_stiffness_per_sample(nominal_mechanism, contact_table):
    params = BatchParameters.nominal(contact_table, 2).replace(contact_stiffness=[2500.0, 5000.0])
    run = simulate_batch(contact_table, PROFILE, DURATION, params, theta0=0.8)
    stiff = ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 5000.0, 2.0)
    serial = simulate(
        _dynamics(nominal_mechanism, stiff).tabulate((-0.44, 1.84)), PROFILE, DURATION, theta0=0.8
    )
    np.testing.assert_allclose(run.crank_angle[:, 1], serial.crank_angle, atol=1e-11)
    assert run.peak_fingertip_force[1] == pytest.approx(serial.peak_fingertip_force, rel=1e-7)
    assert run.peak_fingertip_force[1] > run.peak_fingertip_force[0]


def test_end_stop_freezes_the_sample_like_simulate_ends_the_run(free_table):
    strong = RampHoldRelease(0.3, 0.5, 1.0, 0.5)
    serial = simulate(free_table, strong, 2.0, theta0=0.8)
    assert serial.termination is not None
    params = BatchParameters.nominal(free_table, 2).replace(torque_scale=[1.0, 0.1])
    run = simulate_batch(free_table, strong, 2.0, params, theta0=0.8)
    n = len(serial.time)
    assert run.end_stop_time[0] == pytest.approx(serial.end_stop_time, abs=1e-12)
    np.testing.assert_allclose(run.crank_angle[:n, 0], serial.crank_angle, atol=1e-12)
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


class _KnotlessProfile:
    """PROFILE as a plain callable with breakpoints (no knots): the Python loop runs it."""

    def __init__(self, profile, scale: float = 1.0):
        self.profile, self.scale = profile, scale

    def __call__(self, time: float) -> float:
        return self.scale * self.profile(time)

    def breakpoints(self):
        return self.profile.breakpoints()


def test_the_python_loop_runs_what_the_compiled_loop_cannot_and_agrees(
    nominal_mechanism, contact_table
):
    params = BatchParameters.nominal(contact_table, 2).replace(
        contact_stiffness=[2500.0, 4000.0], torque_scale=[1.0, 0.8], viscous=[1e-3, 3e-3]
    )
    compiled = simulate_batch(contact_table, PROFILE, DURATION, params, theta0=0.8)
    python = simulate_batch(contact_table, _KnotlessProfile(PROFILE), DURATION, params, theta0=0.8)
    assert compiled.compiled and not python.compiled
    np.testing.assert_allclose(python.crank_angle, compiled.crank_angle, atol=1e-11)
    np.testing.assert_allclose(python.crank_velocity, compiled.crank_velocity, atol=1e-9)
    np.testing.assert_allclose(
        python.peak_fingertip_force, compiled.peak_fingertip_force, rtol=1e-8
    )
    np.testing.assert_allclose(python.peak_speed, compiled.peak_speed, rtol=1e-10)
    # sample 1 is the serial run of a twin with its k, b and the scaled profile
    stiff = ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 4000.0, 2.0)
    table = _dynamics(nominal_mechanism, stiff, friction=(3e-3, 3e-3)).tabulate((-0.44, 1.84))
    scaled = RampHoldRelease(0.07 * 0.8, 0.5003, 1.0, 0.5, rest=0.3)
    serial = simulate(table, scaled, DURATION, theta0=0.8)
    assert serial.termination is None
    np.testing.assert_allclose(compiled.crank_angle[:, 1], serial.crank_angle, atol=1e-10)
    assert compiled.peak_fingertip_force[1] == pytest.approx(serial.peak_fingertip_force, rel=1e-7)


def test_a_sample_that_cannot_meet_the_tolerance_is_named(free_table):
    params = BatchParameters.nominal(free_table, 2)
    with pytest.raises(ToleranceNotMet, match="batch sample 0: more than 50 right-hand-side"):
        simulate_batch(free_table, PROFILE, DURATION, params, theta0=0.8, max_evaluations=50)
    with pytest.raises(ToleranceNotMet, match="batch sample 0: more than 50 right-hand-side"):
        knotless = _KnotlessProfile(PROFILE)
        simulate_batch(free_table, knotless, DURATION, params, theta0=0.8, max_evaluations=50)
    with pytest.raises(SpecError, match="tolerance"):
        simulate_batch(free_table, PROFILE, DURATION, params, theta0=0.8, tolerance=0.0)


def test_a_tighter_tolerance_changes_the_batch_like_the_serial_run(free_table):
    params = BatchParameters.nominal(free_table, 1)
    loose = simulate_batch(free_table, PROFILE, DURATION, params, theta0=0.8, tolerance=1e-5)
    serial = simulate(free_table, PROFILE, DURATION, theta0=0.8, tolerance=1e-5)
    np.testing.assert_allclose(loose.crank_angle[:, 0], serial.crank_angle, atol=1e-12)
    tight = simulate_batch(free_table, PROFILE, DURATION, params, theta0=0.8)
    assert loose.evaluations[0] < tight.evaluations[0]


def test_a_start_inside_the_object_is_refused_and_uncertainty_starts_at_the_contact(
    contact_table,
):
    from twin.analysis.inverse import PlanLimits
    from twin.analysis.uncertainty import run_uncertainty

    batch = BatchDynamics(contact_table)
    params = BatchParameters.nominal(contact_table, 2)
    with pytest.raises(StartsInContact):
        simulate_batch(contact_table, PROFILE, 0.5, params, theta0=1.2, dynamics=batch)
    start = batch.contact_start(np.array([0.8, 1.2]))
    assert start[0] == 0.8
    depth = batch.channels(start)[:, batch._slices["depth"]]
    assert depth[1] <= 0.0 and 0.9 < start[1] < 1.2
    assert batch.channels(np.array([start[1] + 1e-12]))[0, batch._slices["depth"]] > 0.0
    # samples resting inside the object (a large rest shift) start at its surface
    shifted = params.replace(rest_shift=[[0.0] * 3, [math.radians(60.0)] * 3])
    limits = PlanLimits(50.0, 50.0, 50.0, {})
    result = run_uncertainty(contact_table, PROFILE, shifted, limits, DURATION, dynamics=batch)
    assert result.extra["started_at_contact"] == 1


# ------------------------------------------------------------------ rotating cranks
CONTINUOUS = Path(__file__).resolve().parent / "urdf" / "continuous_crank.urdf"


def test_a_fully_rotating_crank_batch_wraps_theta_over_five_turns():
    from twin import Mechanism

    mech = Mechanism.from_urdf(CONTINUOUS)
    dyn = ReducedDynamics(mech, gravity=(0.0, 0.0, -9.81), friction=CrankFriction(1e-6, 0, 0.05))
    table = dyn.tabulate(points=2049)
    assert table.periodic
    profile = RampHoldRelease(2e-3, 0.1, 0.2, 0.1)
    params = BatchParameters.nominal(table, 2).replace(torque_scale=[1.0, 0.5])
    run = simulate_batch(table, profile, 0.4, params, theta_dot0=90.0)
    serial = simulate(table, profile, 0.4, theta_dot0=90.0)
    assert run.compiled and serial.termination is None
    assert np.all(np.isnan(run.end_stop_time))  # no end stop after one turn
    assert run.crank_angle[-1, 0] > 5 * 2.0 * math.pi
    np.testing.assert_allclose(run.crank_angle[:, 0], serial.crank_angle, atol=1e-10)
    np.testing.assert_allclose(run.crank_velocity[:, 0], serial.crank_velocity, atol=1e-8)
    # and the direct model over the same turns (the table's interpolation error)
    direct = simulate(dyn, profile, 0.4, theta_dot0=90.0, mode="direct")
    scale = np.abs(direct.crank_angle).max()
    assert np.abs(run.crank_angle[:, 0] - direct.crank_angle).max() <= 1e-6 * scale
    assert run.crank_angle[-1, 1] < run.crank_angle[-1, 0]


def test_urdf_joint_damping_and_friction_in_the_batch_equal_the_serial_run():
    from test_actuator import SPEC, damped_fourbar

    from twin import ClosureSpec, Mechanism

    mech = Mechanism.from_strings(damped_fourbar((3e-4, 2e-4, 5e-4), (1e-3, 5e-4, 2e-3)), SPEC)
    assert isinstance(SPEC, ClosureSpec)
    dyn = ReducedDynamics(mech, gravity=(0.0, -9.81, 0.0), friction=CrankFriction(epsilon=0.1))
    table = dyn.tabulate(points=1025)
    assert table._friction_channels and table.periodic
    profile = RampHoldRelease(0.02, 0.1, 0.3, 0.1)
    params = BatchParameters.nominal(table, 1)
    run = simulate_batch(table, profile, 0.8, params, theta_dot0=20.0)
    serial = simulate(table, profile, 0.8, theta_dot0=20.0)
    np.testing.assert_allclose(run.crank_angle[:, 0], serial.crank_angle, atol=1e-11)
    # the dissipation matters: without the URDF <dynamics> the run differs
    bare = ReducedDynamics(
        Mechanism.from_strings(damped_fourbar((0, 0, 0)), SPEC),
        gravity=(0.0, -9.81, 0.0),
        friction=CrankFriction(epsilon=0.1),
    ).tabulate(points=1025)
    free = simulate_batch(bare, profile, 0.8, BatchParameters.nominal(bare, 1), theta_dot0=20.0)
    assert np.abs(free.crank_angle[:, 0] - run.crank_angle[:, 0]).max() > 1e-2


def test_a_cancellable_batch_runs_in_blocks_equal_to_one_call_and_stops_when_asked(
    contact_table,
):
    from twin.analysis.batch import CANCEL_BLOCK
    from twin.exceptions import Cancelled

    samples = CANCEL_BLOCK + 7  # two blocks, the second partial
    rng = np.random.default_rng(5)
    params = BatchParameters.nominal(contact_table, samples).replace(
        stiffness_scale=rng.uniform(0.6, 1.6, (samples, 3)),
        viscous=rng.uniform(5e-4, 2e-3, samples),
        contact_stiffness=rng.uniform(1500.0, 3500.0, samples),
    )
    batch = BatchDynamics(contact_table)
    theta0 = batch.contact_start(batch.rest_angles(params))
    one = simulate_batch(contact_table, PROFILE, 1.2, params, theta0=theta0, dynamics=batch)
    asked = []
    blocks = simulate_batch(
        contact_table,
        PROFILE,
        1.2,
        params,
        theta0=theta0,
        dynamics=batch,
        cancelled=lambda: asked.append(1) and False,
    )
    assert len(asked) == 2 and blocks.compiled and one.compiled
    for name in ("crank_angle", "crank_velocity", "peak_speed", "peak_fingertip_force"):
        np.testing.assert_array_equal(getattr(blocks, name), getattr(one, name))
    np.testing.assert_array_equal(blocks.end_stop_time, one.end_stop_time)
    np.testing.assert_array_equal(blocks.evaluations, one.evaluations)
    # asked true before the second block: stops there, saying how far it got
    answers = iter([False, True])
    with pytest.raises(Cancelled) as stopped:
        simulate_batch(
            contact_table,
            PROFILE,
            1.2,
            params,
            theta0=theta0,
            dynamics=batch,
            cancelled=lambda: next(answers),
        )
    assert (stopped.value.done, stopped.value.total) == (CANCEL_BLOCK, samples)
    assert f"after {CANCEL_BLOCK} of {samples} samples" in str(stopped.value)


def test_the_threads_of_the_compiled_batch_give_the_same_result_as_one(contact_table):
    # every sample runs alone on its thread's copy of the table (its own P, D cells), taken
    # in whatever order the threads get to it: the result does not depend on the threads
    samples = 23
    rng = np.random.default_rng(8)
    params = BatchParameters.nominal(contact_table, samples).replace(
        stiffness_scale=rng.uniform(0.6, 1.6, (samples, 3)),
        rest_shift=rng.uniform(-0.1, 0.1, (samples, 3)),
        coulomb=rng.uniform(1e-3, 5e-3, samples),
        contact_stiffness=rng.uniform(1500.0, 3500.0, samples),
    )
    batch = BatchDynamics(contact_table)
    theta0 = batch.contact_start(batch.rest_angles(params))
    runs = [
        simulate_batch(
            contact_table, PROFILE, 1.2, params, theta0=theta0, dynamics=batch, workers=workers
        )
        for workers in (1, 2, 5)
    ]
    assert all(run.compiled for run in runs)
    assert runs[0].peak_fingertip_force.max() > 0.0  # the contact is reached
    for run in runs[1:]:
        for name in (
            "crank_angle",
            "crank_velocity",
            "peak_speed",
            "peak_fingertip_force",
            "evaluations",
            "max_local_error",
            "joint_min",
            "joint_max",
        ):
            np.testing.assert_array_equal(getattr(run, name), getattr(runs[0], name))
    # and each sample is still the serial run of its inputs
    k = 3
    one = simulate_batch(
        contact_table, PROFILE, 1.2, params.take([k]), theta0=theta0[k], dynamics=batch
    )
    np.testing.assert_array_equal(one.crank_angle[:, 0], runs[2].crank_angle[:, k])


def test_the_batch_threads_default_to_the_cores_and_can_be_set(monkeypatch):
    from twin.analysis.batch import _workers, default_workers

    monkeypatch.delenv("EXOTWIN_BATCH_WORKERS", raising=False)
    assert default_workers() >= 1
    monkeypatch.setenv("EXOTWIN_BATCH_WORKERS", "3")
    assert default_workers() == 3
    assert _workers(None, 500) == 3
    assert _workers(None, 5) == 1  # at most one thread per 4 samples
    assert _workers(2, 500) == 2
    monkeypatch.setenv("EXOTWIN_BATCH_WORKERS", "many")
    with pytest.raises(SpecError, match="EXOTWIN_BATCH_WORKERS"):
        default_workers()
    for bad in (0, -1, 1.5, True):
        with pytest.raises(SpecError, match="workers"):
            _workers(bad, 500)


def test_outputs_and_rest_angles_on_threads_equal_one_thread(contact_table):
    samples = 40
    rng = np.random.default_rng(9)
    params = BatchParameters.nominal(contact_table, samples).replace(
        stiffness_scale=rng.uniform(0.6, 1.6, (samples, 3)),
        contact_stiffness=rng.uniform(1500.0, 3500.0, samples),
    )
    batch = BatchDynamics(contact_table)
    rest = [batch.rest_angles(params, workers=w) for w in (1, 3)]
    np.testing.assert_array_equal(rest[0], rest[1])
    run = simulate_batch(
        contact_table, PROFILE, 1.2, params, theta0=batch.contact_start(rest[0]), dynamics=batch
    )
    rows = np.arange(0, len(run.time), 3)  # several blocks of rows
    one, many = run.outputs(rows, workers=1), run.outputs(rows, workers=3)
    assert one["fingertip_force"].max() > 0.0
    for name in one:
        np.testing.assert_array_equal(many[name], one[name])


def test_range_extremes_equal_the_slices_they_stand_for():
    from twin.analysis.batch import _range_extremes

    rng = np.random.default_rng(4)
    for points in (1, 2, 3, 8, 9, 257):
        nodes = rng.normal(size=(points, 3))
        a, b = rng.integers(-1, points + 1, (2, 300))
        first = np.clip(np.minimum(a, b), 0, points)
        last = np.clip(np.maximum(a, b), -1, points - 1)
        first[::5], last[::5] = 2, 1  # empty ranges
        big, small = _range_extremes(nodes, first, last)
        for s in range(300):
            window = nodes[first[s] : last[s] + 1]
            if len(window):
                np.testing.assert_array_equal(big[s], window.min(axis=0))
                np.testing.assert_array_equal(small[s], window.max(axis=0))
            else:
                assert np.all(big[s] == np.inf) and np.all(small[s] == -np.inf)


def test_the_rhs_of_many_rows_equals_each_row_bit_for_bit(contact_table):
    # outputs() and rest_angles() evaluate every row × sample at once
    samples = 9
    rng = np.random.default_rng(11)
    params = BatchParameters.nominal(contact_table, samples).replace(
        stiffness_scale=rng.uniform(0.5, 2.0, (samples, 3)),
        rest_shift=rng.normal(0.0, 0.1, (samples, 3)),
        coulomb=rng.uniform(1e-3, 5e-3, samples),
    )
    rhs = BatchDynamics(contact_table).make_rhs(params)
    low, high = contact_table.theta_range
    theta = rng.uniform(low, high, (6, samples))
    theta_dot = rng.normal(0.0, 2.0, (6, samples))
    torque = rng.normal(0.0, 0.05, (6, 1))
    acc, force, q = rhs(theta, theta_dot, torque)
    assert acc.shape == force.shape == (6, samples) and q.shape == (6, samples, 3)
    assert np.any(force > 0.0)  # some rows inside the object
    for row in range(6):
        one = rhs(theta[row], theta_dot[row], float(torque[row, 0]))
        np.testing.assert_array_equal(acc[row], one[0])
        np.testing.assert_array_equal(force[row], one[1])
        np.testing.assert_array_equal(q[row], one[2])
