"""The mirror core (app/live/mirror.py): validation, closed-chain reconstruction, torque error.

Real Pinocchio on the committed nominal device; the oracle is the twin called directly
(``mech.close`` + ``dyn.evaluate`` + the secant of ``dyn.acceleration``), never the mirror.
"""

from __future__ import annotations

import math
import threading
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from app.live.mirror import (
    DeviceSample,
    Mirror,
    MirrorConfig,
    RejectReason,
    sample_from_joint_state,
)
from twin import Mechanism, ReducedDynamics
from twin.contact import ElasticObject
from twin.friction import CrankFriction
from twin.passive import healthy_index_passive

URDF = Path(__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"


@pytest.fixture(scope="module")
def offline() -> tuple[Mechanism, ReducedDynamics]:
    """An independent twin instance: the oracle."""
    mech = Mechanism.from_urdf(URDF)
    return mech, ReducedDynamics(mech)


@pytest.fixture
def mirror() -> Mirror:
    mech = Mechanism.from_urdf(URDF)
    return Mirror(mech, ReducedDynamics(mech))


def ramp(n: int = 200, start: float = -0.3, stop: float = 1.6, t0: float = 50.0):
    """A crank ramp at 1 kHz with a slowly varying velocity and torque."""
    stamps = t0 + 1e-3 * np.arange(n)
    angles = np.linspace(start, stop, n)
    velocities = 1.5 + 0.5 * np.sin(np.linspace(0, 3, n))
    torques = 0.02 * np.cos(np.linspace(0, 4, n))
    return [
        DeviceSample(float(t), float(a), float(v), float(tau))
        for t, a, v, tau in zip(stamps, angles, velocities, torques, strict=True)
    ]


def local_force(mech: Mechanism, q: np.ndarray, frame: str, force: np.ndarray) -> np.ndarray:
    data = mech.model.createData()
    pin.framesForwardKinematics(mech.model, data, q)
    return data.oMf[mech.model.getFrameId(frame)].rotation.T @ force


def test_ramp_is_closed_and_matches_the_twin(mirror, offline):
    mech, dyn = offline
    samples = ramp()
    states = [mirror.feed(s) for s in samples]
    assert all(s is not None for s in states)
    assert mirror.counters().accepted == len(samples)
    assert mirror.counters().rejected_total == 0
    previous = None
    for sample, state in zip(samples, states, strict=True):
        # the published joint vector, rebuilt into q, closes the chain
        q_from_positions = np.array(
            [state.joint_positions[state.joint_names.index(n)] for n in mech.joint_names]
        )
        assert mech.closure_residual(q_from_positions) <= 1e-9
        assert state.closure_residual <= 1e-9
        q = mech.close(sample.crank_angle)
        np.testing.assert_allclose(state.joint_positions, q, atol=1e-9)
        st = dyn.evaluate(sample.crank_angle, sample.crank_velocity, sample.motor_torque)
        np.testing.assert_allclose(
            state.joint_velocities, mech.motion_direction(q) * sample.crank_velocity, atol=1e-8
        )
        np.testing.assert_allclose(state.cuff_forces, st.cuff_forces, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(state.fingertip_force, st.fingertip_force, atol=1e-9)
        for k, loop in enumerate(mech.spec.loops):
            np.testing.assert_allclose(
                state.cuff_forces_local[k],
                local_force(mech, q, loop.frame_b, st.cuff_forces[k]),
                rtol=1e-6,
                atol=1e-9,
            )
        # torque error: oracle is the secant of the twin's θ̈(τ), not the inertia formula
        if previous is None:
            assert math.isnan(state.torque_error)
        else:
            measured = (sample.crank_velocity - previous.crank_velocity) / (
                sample.stamp - previous.stamp
            )
            tau = sample.motor_torque
            a0 = dyn.acceleration(sample.crank_angle, sample.crank_velocity, tau)
            a1 = dyn.acceleration(sample.crank_angle, sample.crank_velocity, tau + 1.0)
            needed = tau + (measured - a0) / (a1 - a0)
            assert state.crank_acceleration == pytest.approx(measured, rel=1e-9)
            assert state.predicted_torque == pytest.approx(needed, rel=1e-6, abs=1e-9)
            assert state.torque_error == pytest.approx(needed - tau, rel=1e-6, abs=1e-9)
        previous = sample
    assert mirror.latest() is states[-1]
    assert set(states[-1].to_dict()["joints"]) == set(mech.joint_names)


def test_every_joint_is_in_the_state(mirror, offline):
    mech, _ = offline
    state = mirror.feed(DeviceSample(1.0, 0.4, 0.0, 0.0))
    assert state is not None
    assert state.joint_names == tuple(mech.joint_names)
    assert {"mcp", "pip", "dip", "crank", "coupler1_joint"} <= set(state.joint_names)
    assert state.loop_names == ("loop1", "loop2", "loop3")
    assert state.cuff_frames == ("loop1_b", "loop2_b", "loop3_b")
    assert state.fingertip_frame == "fingertip"


def _good(stamp: float, angle: float = 0.5) -> DeviceSample:
    return DeviceSample(stamp, angle, 0.1, 0.01)


@pytest.mark.parametrize(
    ("sample", "reason"),
    [
        (DeviceSample(10.002, math.nan, 0.1, 0.01), RejectReason.NON_FINITE),
        (DeviceSample(10.002, 0.5, math.inf, 0.01), RejectReason.NON_FINITE),
        (DeviceSample(10.002, 0.5, 0.1, -math.inf), RejectReason.NON_FINITE),
        (DeviceSample(math.nan, 0.5, 0.1, 0.01), RejectReason.NON_FINITE),
        (DeviceSample(10.002, 2.5, 0.1, 0.01), RejectReason.OUT_OF_RANGE),
        (DeviceSample(10.002, -1.0, 0.1, 0.01), RejectReason.OUT_OF_RANGE),
        (DeviceSample(10.002, 0.5, 80.0, 0.01), RejectReason.OUT_OF_RANGE),
        (DeviceSample(10.002, 0.5, 0.1, 20.0), RejectReason.OUT_OF_RANGE),
        (DeviceSample(9.0, 0.5, 0.1, 0.01), RejectReason.OUT_OF_ORDER),
        (DeviceSample(10.001, 0.5, 0.1, 0.01), RejectReason.DUPLICATE_STAMP),
        (DeviceSample(10.0015, 0.9, 0.1, 0.01), RejectReason.SPIKE),
        (DeviceSample(3610.0, 0.5, 0.1, 0.01), RejectReason.FUTURE_STAMP),
    ],
)
def test_bad_samples_are_rejected_and_never_reach_the_twin(mirror, sample, reason):
    first = mirror.feed(_good(10.001))
    assert first is not None
    assert mirror.feed(sample) is None
    counters = mirror.counters()
    assert counters.rejected == {reason.value: 1}
    assert mirror.last_rejection is not None and mirror.last_rejection.reason is reason
    assert mirror.latest() is first  # nothing of the bad sample leaked into the state
    after = mirror.feed(_good(10.003, 0.52))
    assert after is not None  # and the mirror goes on
    assert mirror.counters().accepted == 2


def test_out_of_range_names_the_range(mirror):
    assert mirror.feed(DeviceSample(1.0, 3.0, 0.0, 0.0)) is None
    lo, hi = mirror.mech.reachable_range()
    assert f"[{lo:.4f}, {hi:.4f}]" in str(mirror.last_rejection)


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ((["crank"], [0.5], [0.1], [0.0]), None),
        ((["mcp"], [0.5], [0.1], [0.0]), RejectReason.MISSING_JOINT),
        ((["crank"], [0.5], [], [0.0]), RejectReason.MISSING_FIELD),
        ((["crank"], [0.5], [0.1], []), RejectReason.MISSING_FIELD),
        ((["crank", "x"], [0.5], [0.1, 0.0], [0.0, 0.0]), RejectReason.MALFORMED),
        ((["crank", "x"], [0.5, 0.0], [0.1], [0.0, 0.0]), RejectReason.MALFORMED),
        ((["crank", "crank"], [0.5, 0.6], [0.1, 0.1], [0.0, 0.0]), RejectReason.MALFORMED),
        ((["x"] * 300, [0.0] * 300, [], []), RejectReason.MALFORMED),
        ((["crank"], [math.nan], [0.1], [0.0]), RejectReason.NON_FINITE),
        ((["crank"], ["0.5"], [0.1], [0.0]), None),
        ((["crank"], [object()], [0.1], [0.0]), RejectReason.MALFORMED),
    ],
)
def test_joint_state_fields(mirror, fields, reason):
    names, positions, velocities, efforts = fields
    state = mirror.feed_joint_state(5.0, names, positions, velocities, efforts)
    if reason is None:
        assert state is not None
        assert mirror.counters().accepted == 1
    else:
        assert state is None
        assert mirror.counters().rejected == {reason.value: 1}


def test_missing_stamp_and_other_crank_name(mirror):
    assert mirror.feed_joint_state(0.0, ["crank"], [0.5], [0.1], [0.0]) is None
    assert mirror.counters().rejected == {"missing_stamp": 1}
    state = mirror.feed_joint_state(
        1.0, ["motor", "aux"], [0.5, 9.0], [0.1, 0.0], [0.01, 0.0], crank_joint="motor"
    )
    assert state is not None and state.crank_angle == 0.5 and state.motor_torque == 0.01


def test_sample_extraction_picks_the_crank():
    sample = sample_from_joint_state(
        2.5, ["a", "crank"], [1.0, 0.25], [0.0, -0.5], [0.0, 0.03], "crank"
    )
    assert sample == DeviceSample(2.5, 0.25, -0.5, 0.03)


def test_gap_restarts_the_acceleration_estimate(mirror):
    assert mirror.feed(_good(1.000)) is not None
    second = mirror.feed(DeviceSample(1.001, 0.501, 0.2, 0.01))
    assert second is not None and second.crank_acceleration == pytest.approx(100.0)
    late = mirror.feed(DeviceSample(1.5, 0.6, 0.3, 0.01))
    assert late is not None and late.gap_before
    assert math.isnan(late.crank_acceleration) and math.isnan(late.torque_error)
    assert mirror.counters().gaps == 1
    assert mirror.counters().rejected_total == 0


def test_subscribers_get_states_and_rejections_and_cannot_break_it(mirror):
    got, rejected = [], []
    unsubscribe = mirror.subscribe(got.append, rejected.append)

    def broken(_state):
        raise RuntimeError("subscriber bug")

    mirror.subscribe(broken)
    assert mirror.feed(_good(1.0)) is not None
    assert mirror.feed(_good(0.5)) is None
    assert len(got) == 1 and got[0].stamp == 1.0
    assert len(rejected) == 1 and rejected[0].reason is RejectReason.OUT_OF_ORDER
    assert mirror.counters().callback_errors == 1
    unsubscribe()
    assert mirror.feed(_good(1.01)) is not None
    assert len(got) == 1


def test_latest_is_safe_to_read_while_feeding(mirror):
    samples = ramp(150)
    seen = []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            state = mirror.latest()
            if state is not None:
                seen.append(state.stamp)

    thread = threading.Thread(target=reader)
    thread.start()
    for s in samples:
        mirror.feed(s)
    stop.set()
    thread.join()
    assert mirror.counters().accepted == len(samples)
    assert seen == sorted(seen)


def test_reset_and_limits():
    mech = Mechanism.from_urdf(URDF)
    strict = Mirror(mech, ReducedDynamics(mech), MirrorConfig(max_torque=0.01))
    assert strict.feed(DeviceSample(1.0, 0.5, 0.0, 0.02)) is None
    assert strict.feed(DeviceSample(1.0, 0.5, 0.0, 0.005), sequence=7) is not None
    assert strict.feed(DeviceSample(1.0005, 0.5, 0.0, 0.005), sequence=7) is None
    # clean samples microseconds apart (a device catching up) are not a burst
    assert strict.feed(DeviceSample(1.00051, 0.5, 0.0, 0.005), sequence=8) is not None
    assert strict.counters().rejected == {"out_of_range": 1, "duplicate_message": 1}
    strict.reset()
    assert strict.latest() is None and strict.counters().received == 0
    assert strict.feed(DeviceSample(0.5, 0.5, 0.0, 0.0)) is not None  # history forgotten


def test_jumps_stay_on_the_assembly_branch(mirror, offline):
    mech, _ = offline
    lo, hi = mech.reachable_range()
    jumps = ((1.0, lo + 0.05), (1.5, hi - 0.05), (2.0, lo + 0.25), (2.001, lo + 0.251), (3.0, 1.2))
    for stamp, angle in jumps:
        state = mirror.feed(DeviceSample(stamp, angle, 0.0, 0.0))
        assert state is not None
        np.testing.assert_allclose(state.joint_positions, mech.close(angle), atol=1e-9)
    assert mirror.counters().gaps == 3


def test_two_feeders_are_serialised(mirror):
    samples = ramp(200)
    accepted = []
    mirror.subscribe(lambda state: accepted.append(state.stamp))
    threads = [
        threading.Thread(target=lambda part=part: [mirror.feed(s) for s in part])
        for part in (samples[0::2], samples[1::2])
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    counters = mirror.counters()
    assert counters.received == 200 and counters.accepted + counters.rejected_total == 200
    assert set(counters.rejected) <= {"out_of_order"}
    assert accepted == sorted(accepted) and len(accepted) == counters.accepted
    assert mirror.latest().closure_residual <= 1e-9


# --------------------------------------------------------------------- device clock faults
def stream(t0: float, n: int, theta0: float = 0.2, speed: float = 0.5, rate: float = 1000.0):
    """Clean samples of a crank moving at ``speed`` rad/s, stamped on the device's clock."""
    return [DeviceSample(t0 + k / rate, theta0 + speed * k / rate, speed, 0.01) for k in range(n)]


def logged_mirror() -> tuple[Mirror, list[str]]:
    mech = Mechanism.from_urdf(URDF)
    lines: list[str] = []
    return Mirror(mech, ReducedDynamics(mech), log=lines.append), lines


def test_one_future_stamp_is_rejected_logged_once_and_never_freezes_the_mirror():
    mirror, lines = logged_mirror()
    before, after = stream(100.0, 50), stream(100.05, 500, theta0=0.225)
    for s in before:
        assert mirror.feed(s) is not None
    assert mirror.feed(DeviceSample(3700.0, 0.3, 0.5, 0.01)) is None  # 1 h ahead
    accepted = [mirror.feed(s) is not None for s in after]
    assert all(accepted)  # the very next sample is mirrored again
    c = mirror.counters()
    assert c.rejected == {"future_stamp": 1} and c.resyncs == 0
    assert len(lines) == 1 and "future_stamp" in lines[0] and "ahead" in lines[0]


def test_a_first_sample_from_the_future_is_left_behind_within_a_few_messages():
    mirror, lines = logged_mirror()
    assert mirror.feed(DeviceSample(3700.0, 0.2, 0.5, 0.01)) is not None
    results = [mirror.feed(s) is not None for s in stream(100.0, 100)]
    assert results[:2] == [False, False] and all(results[2:])
    assert mirror.counters().resyncs == 1 and len(lines) == 1


def test_a_device_clock_reset_is_resynchronised_within_three_messages():
    mirror, lines = logged_mirror()
    for s in stream(1_700_000_000.0, 200):
        assert mirror.feed(s) is not None
    restarted = stream(1000.0, 300, theta0=0.3)  # the device rebooted: stamps from 1000 s
    results = [mirror.feed(s) for s in restarted]
    assert [r is not None for r in results[:3]] == [False, False, True]
    assert all(r is not None for r in results[3:])
    c = mirror.counters()
    assert c.resyncs == 1 and c.rejected == {"out_of_order": 2}
    assert results[2].gap_before and math.isnan(results[2].crank_acceleration)
    assert results[3].crank_acceleration == pytest.approx(0.0, abs=1e-6)
    assert len(lines) == 1 and "re-anchored" in lines[0] and "-1699999" in lines[0]


def test_a_small_reordering_never_moves_the_anchor():
    mirror, _ = logged_mirror()
    for s in stream(10.0, 20):
        mirror.feed(s)
    late = stream(9.99, 5)  # 10 ms late deliveries, consistent among themselves
    assert all(mirror.feed(s) is None for s in late)
    assert mirror.counters().resyncs == 0
    assert mirror.counters().rejected == {"out_of_order": 5}


def test_a_spike_has_its_own_counter_and_a_real_jump_is_followed():
    mirror, lines = logged_mirror()
    samples = stream(5.0, 100, theta0=0.6, speed=0.0)
    for s in samples[:50]:
        assert mirror.feed(s) is not None
    spike = DeviceSample(samples[50].stamp, 1.8, 0.0, 0.01)  # 0.6 → 1.8 rad in 1 ms
    assert mirror.feed(spike) is None
    assert all(mirror.feed(s) is not None for s in samples[51:])
    assert mirror.counters().rejected == {"spike": 1}
    assert len(lines) == 1 and "spike" in lines[0] and "speed limit" in lines[0]
    # a re-zeroed encoder (every sample after it jumped) is followed after three samples
    moved = stream(5.1, 50, theta0=1.2, speed=0.0)
    results = [mirror.feed(s) is not None for s in moved]
    assert results[:3] == [False, False, True] and all(results[3:])
    assert mirror.counters().resyncs == 1


def test_clean_samples_microseconds_apart_are_kept_and_duplicates_are_not():
    mirror, _ = logged_mirror()
    # a device that ran late and catches up: stamps taken at publish time, 20 µs apart
    t = 50.0 + np.cumsum(np.r_[1e-3, np.full(20, 2e-5), np.full(30, 1e-3)])
    for k, stamp in enumerate(t):
        assert mirror.feed(DeviceSample(float(stamp), 0.3, 0.0, 0.0), sequence=k) is not None
    assert mirror.feed(DeviceSample(float(t[-1]), 0.3, 0.0, 0.0), sequence=99) is None
    assert mirror.feed(DeviceSample(float(t[-1]) + 1e-3, 0.3, 0.0, 0.0), sequence=50) is None
    assert mirror.counters().rejected == {"duplicate_stamp": 1, "duplicate_message": 1}


def test_a_two_second_gap_is_accepted_at_once_and_rejections_are_rate_limited():
    mirror, lines = logged_mirror()
    for s in stream(20.0, 10):
        mirror.feed(s)
    resumed = mirror.feed(DeviceSample(22.01, 0.21, 0.5, 0.01))
    assert resumed is not None and resumed.gap_before and mirror.counters().gaps == 1
    for k in range(100):
        mirror.feed(DeviceSample(22.02 + k * 1e-3, math.nan, 0.0, 0.0))
    assert mirror.counters().rejected == {"non_finite": 100}
    assert len(lines) == 2 and "silent for 2.001 s" in lines[0]
    assert "non_finite" in lines[1]  # 99 more are summarised in the next line of the kind


def test_admit_then_evaluate_at_the_output_rate_matches_feed():
    samples = ramp(100)
    a, _ = logged_mirror()
    b, _ = logged_mirror()
    full = [a.feed(s) for s in samples]
    got = []
    for k, s in enumerate(samples):
        assert b.admit_joint_state(
            s.stamp, ["crank"], [s.crank_angle], [s.crank_velocity], [s.motor_torque]
        )
        if k % 10 == 9:
            got.append(b.evaluate_latest())
    assert b.evaluate_latest() is None  # nothing new
    assert b.counters().accepted == 100 and len(got) == 10
    for state, ref in zip(got, full[9::10], strict=True):
        np.testing.assert_allclose(state.joint_positions, ref.joint_positions, atol=1e-9)
        assert state.torque_error == pytest.approx(ref.torque_error, rel=1e-9, abs=1e-12)


def test_a_device_without_velocity_is_held_to_the_speed_limit_only():
    mirror, _ = logged_mirror()
    # 100 Hz, 3 rad/s, velocity reported as 0 (no sensor): 0.03 rad steps are kept
    for k in range(50):
        assert mirror.feed(DeviceSample(1.0 + k * 0.01, 0.2 + 0.03 * k, 0.0, 0.0)) is not None
    # a step beyond 20 rad/s · 10 ms + 0.05 rad is still a spike
    assert mirror.feed(DeviceSample(1.5, 1.67 - 0.37, 0.0, 0.0)) is None
    # with a reported velocity, a jump it does not explain is a spike
    assert mirror.feed(DeviceSample(1.51, 1.68, 0.5, 0.0)) is not None
    assert mirror.feed(DeviceSample(1.511, 1.62, 0.5, 0.0)) is None
    assert mirror.counters().rejected == {"spike": 2}


def _fault_session() -> list[tuple[DeviceSample, int]]:
    """Clean 1 kHz samples with every kind of fault mixed in (sequence numbers attached)."""
    rows = [
        DeviceSample(s.stamp, s.crank_angle, s.crank_velocity, s.motor_torque)
        for s in stream(100.0, 40)
    ]
    rows += [
        DeviceSample(3700.0, 0.3, 0.5, 0.01),  # future stamp
        DeviceSample(100.040, math.nan, 0.5, 0.01),  # NaN
        DeviceSample(100.040, 0.22, math.inf, 0.01),  # inf velocity
        DeviceSample(100.040, 0.22, 0.5, 99.0),  # torque beyond the limit
        DeviceSample(100.040, 9.0, 0.5, 0.01),  # angle beyond the reachable range
        DeviceSample(100.039, 0.2195, 0.5, 0.01),  # duplicate stamp
        DeviceSample(100.030, 0.215, 0.5, 0.01),  # late delivery
        DeviceSample(100.040, 1.5, 0.5, 0.01),  # spike
        DeviceSample(0.0, 0.22, 0.5, 0.01),  # no stamp
    ]
    rows += stream(100.040, 30, theta0=0.22)
    rows += stream(102.5, 20, theta0=0.24)  # a 2.4 s gap
    rows += stream(10.0, 30, theta0=0.25)  # a clock reset
    rows += stream(10.03, 20, theta0=0.9, speed=0.0)  # a re-zeroed encoder
    sequenced = [(s, k + 1) for k, s in enumerate(rows)]
    first = sequenced[19][0]  # the same message number again, 0.5 ms later
    sequenced.insert(20, (DeviceSample(first.stamp + 5e-4, *astuple(first)[1:]), 20))
    return sequenced


def test_the_fast_admission_path_decides_exactly_like_the_general_one():
    general, general_lines = logged_mirror()
    fast, fast_lines = logged_mirror()
    for sample, sequence in _fault_session():
        a = general.admit_joint_state(
            sample.stamp,
            ["crank"],
            [sample.crank_angle],
            [sample.crank_velocity],
            [sample.motor_torque],
            sequence=sequence,
        )
        b = fast.admit_crank(
            sample.stamp, sample.crank_angle, sample.crank_velocity, sample.motor_torque, sequence
        )
        assert a == b, (sample, sequence)
        if a:
            x, y = general.evaluate_latest(), fast.evaluate_latest()
            assert (x.stamp, x.gap_before) == (y.stamp, y.gap_before)
            np.testing.assert_array_equal(x.joint_positions, y.joint_positions)
            assert x.torque_error == y.torque_error or (
                math.isnan(x.torque_error) and math.isnan(y.torque_error)
            )
    assert general.counters() == fast.counters()
    c = fast.counters()
    assert c.resyncs == 2 and c.gaps == 1 and c.accepted > 130
    assert set(c.rejected) >= {
        "future_stamp",
        "non_finite",
        "out_of_range",
        "duplicate_stamp",
        "duplicate_message",
        "out_of_order",
        "spike",
        "missing_stamp",
    }
    assert [line.split(":")[0] for line in general_lines] == [
        line.split(":")[0] for line in fast_lines
    ]


def loaded_twin() -> tuple[Mechanism, ReducedDynamics]:
    """The nominal device with every load the per-output fast path handles: crank friction,
    passive MCP/PIP, and an elastic object the fingertip presses into on part of the range."""
    mech = Mechanism.from_urdf(URDF)
    dyn = ReducedDynamics(
        mech,
        friction=CrankFriction(viscous=2e-3, coulomb=5e-3),
        passive=healthy_index_passive(),
        contact=ElasticObject(),
    )
    return mech, dyn


def test_the_per_output_fast_path_equals_the_full_evaluation():
    """The mirror's per-output evaluation (one continued compiled closure, the outputs from
    the θ-terms) equals Mechanism.close + ReducedDynamics.evaluate on an independent twin,
    and ReducedDynamics.outputs_from_terms equals state_from_terms at random states."""
    mech, dyn = loaded_twin()
    mirror = Mirror(mech, dyn)
    assert mirror._outputs is not None  # the fast path is the one under test
    compiled = [0]
    continued = dyn.outputs_continued

    def counting(*args):
        result = continued(*args)
        compiled[0] += result[3] is not None  # multipliers and rotations from the stage
        return result

    mirror._outputs = counting
    oracle_mech, oracle_dyn = loaded_twin()
    rng = np.random.default_rng(13)
    lo, hi = mirror.reachable
    # a smooth random crank motion at 1 kHz, evaluated at 100 Hz as the bridge does
    t = 1e-3 * np.arange(3000)
    phase = rng.uniform(0, 2 * math.pi, 3)
    mid, half = 0.5 * (lo + hi), 0.45 * (hi - lo)
    angle = mid + half * (
        0.6 * np.sin(1.1 * t + phase[0])
        + 0.3 * np.sin(2.3 * t + phase[1])
        + 0.1 * np.sin(5.0 * t + phase[2])
    )
    velocity = half * (
        0.66 * np.cos(1.1 * t + phase[0])
        + 0.69 * np.cos(2.3 * t + phase[1])
        + 0.5 * np.cos(5.0 * t + phase[2])
    )
    torque = rng.uniform(-0.05, 0.05, len(t))
    contact_seen = 0
    compared = 0
    for k in range(len(t)):
        assert mirror.admit_crank(50.0 + t[k], angle[k], velocity[k], torque[k])
        if k % 10 != 9:
            continue
        state = mirror.evaluate_latest()
        assert state is not None
        # the pose is the closure's (both solves end below the closure tolerance, 1e-10 m)
        q = oracle_mech.close(angle[k])
        np.testing.assert_allclose(state.q, q, rtol=0, atol=1e-10)
        # every output is the full evaluation at that pose (the contact force, k·δ with
        # k = 2000 N/m, would otherwise carry the two solves' 1e-12 m difference)
        q = state.q.copy()
        terms = oracle_dyn.theta_terms(angle[k], q_guess=q)
        full = oracle_dyn.state_from_terms(terms, velocity[k], torque[k])
        np.testing.assert_allclose(terms.q, q, rtol=0, atol=1e-14)
        np.testing.assert_allclose(state.joint_positions, q, rtol=0, atol=1e-10)
        np.testing.assert_allclose(
            state.joint_velocities, full.joint_velocities, rtol=1e-10, atol=1e-10
        )
        np.testing.assert_allclose(state.cuff_forces, full.cuff_forces, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(
            state.fingertip_force, full.fingertip_force, rtol=1e-10, atol=1e-10
        )
        for j, loop in enumerate(oracle_mech.spec.loops):
            np.testing.assert_allclose(
                state.cuff_forces_local[j],
                local_force(oracle_mech, q, loop.frame_b, full.cuff_forces[j]),
                rtol=1e-10,
                atol=1e-10,
            )
        np.testing.assert_allclose(
            state.fingertip_force_local,
            local_force(oracle_mech, q, "fingertip", full.fingertip_force),
            rtol=1e-10,
            atol=1e-10,
        )
        assert state.model_acceleration == pytest.approx(full.crank_acceleration, rel=1e-10)
        assert state.effective_inertia == pytest.approx(full.effective_inertia, rel=1e-10)
        assert state.closure_residual <= 1e-10
        contact_seen += bool(np.any(full.fingertip_force))
        compared += 1
    assert compared == 300 and mirror.counters().rejected_total == 0
    assert compiled[0] >= compared - 1  # all but the first output (closed from scratch)
    assert 0 < contact_seen < compared  # both contact regimes were compared
    # the outputs alone, at random states on random θ-terms of the same twin
    for theta in rng.uniform(lo + 0.02, hi - 0.02, 50):
        terms = oracle_dyn.theta_terms(theta, q_guess=oracle_mech.close(theta))
        theta_dot, tau = rng.uniform(-5, 5), rng.uniform(-0.1, 0.1)
        full = oracle_dyn.state_from_terms(terms, theta_dot, tau)
        acc, tip, cuffs = oracle_dyn.outputs_from_terms(terms, theta_dot, tau)
        assert acc == pytest.approx(full.crank_acceleration, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(tip, full.fingertip_force, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cuffs, full.cuff_forces, rtol=1e-10, atol=1e-10)


def test_the_compiled_multipliers_and_rotations_are_the_python_ones():
    """exo_chain_multipliers (NativeChain.multipliers) right after a compiled θ-terms
    evaluation: λ as Mechanism.loop_multipliers, rotations as Pinocchio's frame placements."""
    mech, dyn = loaded_twin()
    if dyn._native is None:
        pytest.fail(f"the compiled stage is required here: {dyn.native_status}")
    data = mech.model.createData()
    frames = [mech.model.frames[b].name for _, b in mech.loop_frame_ids] + [mech.contact_frame]
    rng = np.random.default_rng(7)
    lo, hi = mech.reachable_range()
    for theta in rng.uniform(lo + 0.02, hi - 0.02, 20):
        terms = dyn.theta_terms_continued(theta, mech.close(theta))
        force = rng.normal(size=mech.model.nv)
        force -= (
            terms.motion_direction
            * (terms.motion_direction @ force)
            / (terms.motion_direction @ terms.motion_direction)
        )  # in the range of Aᵀ (Bᵀ f = 0)
        assert abs(float(terms.motion_direction @ force)) < 1e-12
        multipliers, rotations = dyn._native.multipliers(force)
        np.testing.assert_allclose(
            multipliers,
            mech.loop_multipliers(terms.constraint_jacobian, force),
            rtol=1e-10,
            atol=1e-12,
        )
        pin.framesForwardKinematics(mech.model, data, terms.q)
        for rotation, frame in zip(rotations, frames, strict=True):
            expected = data.oMf[mech.model.getFrameId(frame)].rotation
            np.testing.assert_allclose(rotation, expected, rtol=0, atol=1e-13)
