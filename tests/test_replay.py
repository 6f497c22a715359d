"""Recorded sessions (app/live/replay.py, ``exotwin replay``): rosbag2 MCAP written with rosbags.

The device data are the twin's own simulation (passive finger + crank friction, started at
rest), so measured and predicted must agree to the integration error; a recording whose
torque stream runs 20 ms ahead of the motion must show up as a 20 ms time shift.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from app.cli import main
from app.live.mirror import Mirror
from app.live.replay import (
    BagError,
    JointStateRecord,
    format_report,
    mirror_records,
    read_joint_states,
    replay_bag,
    session_from_trajectory,
    write_joint_states,
)
from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    Mechanism,
    RampHoldRelease,
    ReducedDynamics,
    simulate,
)

URDF = Path(__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"
PROFILE = RampHoldRelease(0.04, 0.4, 0.3, 0.4, start=0.1)


def patient_dynamics(mech: Mechanism) -> ReducedDynamics:
    passive = [
        DoubleExponentialPassive.from_published(
            "mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68, damping=0.005
        ),
        DoubleExponentialPassive.from_published(
            "pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31, damping=0.005
        ),
    ]
    return ReducedDynamics(mech, friction=CrankFriction(viscous=0.01), passive=passive)


def fresh_mirror() -> Mirror:
    mech = Mechanism.from_urdf(URDF)
    return Mirror(mech, patient_dynamics(mech))


@pytest.fixture(scope="module")
def session() -> list[JointStateRecord]:
    mech = Mechanism.from_urdf(URDF)
    dyn = patient_dynamics(mech)
    rest = simulate(dyn, lambda t: 0.0, 3.0, dt=1e-3, theta0=0.3)
    trajectory = simulate(dyn, PROFILE, 1.5, dt=1e-3, theta0=float(rest.crank_angle[-1]))
    assert trajectory.termination is None
    return session_from_trajectory(trajectory, start_stamp=1_700_000_000.0)


@pytest.fixture(scope="module")
def bag(session, tmp_path_factory) -> Path:
    return write_joint_states(tmp_path_factory.mktemp("bags") / "session", session)


def test_bag_round_trip_is_exact(bag, session):
    topic, records = read_joint_states(bag)
    assert topic == "/device/joint_states"
    assert records == session
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap"))
    # the .mcap file itself is accepted too
    _, again = read_joint_states(next(bag.glob("*.mcap")))
    assert again == session


def test_replay_matches_the_twin(bag, session):
    result = replay_bag(bag, fresh_mirror())
    report = result.report
    assert report.messages == report.accepted == len(session)
    assert report.rejected == {} and report.gaps == 0
    assert report.rate == pytest.approx(1000.0, rel=1e-6)
    assert report.duration == pytest.approx(1.5, abs=1e-6)
    assert report.crank_rmse < math.radians(0.05)  # zero-order hold vs the smooth profile
    assert report.time_shift == 0.0
    assert report.max_closure_residual <= 1e-9
    assert report.compared == len(session) and report.open_loop_compared == len(session)
    assert report.open_loop_rmse < math.radians(0.05) and report.prediction_note == ""
    assert report.peak_cuff_forces.keys() == {"loop1", "loop2", "loop3"}
    assert all(value > 0 for value in report.peak_cuff_forces.values())
    # the twin's torque for the measured θ̈ ≈ the recorded torque (finite-difference error)
    assert report.torque_error_rms < 0.05 * max(abs(r.efforts[0]) for r in session)
    # the same path as live: feeding the records straight into a mirror gives the same states
    direct = mirror_records(fresh_mirror(), session)
    assert len(direct) == len(result.states)
    for a, b in zip(direct, result.states, strict=True):
        np.testing.assert_array_equal(a.joint_positions, b.joint_positions)
        np.testing.assert_array_equal(a.cuff_forces, b.cuff_forces)
    text = format_report(report)
    assert "crank angle RMSE" in text and "1000.0 Hz" in text
    plot = result.to_dict(max_points=300)
    json.dumps(plot)  # JSON-ready
    assert 0 < len(plot["measured"]["time"]) <= 300 and len(plot["predicted"]["time"]) <= 300
    assert plot["measured"]["time"][0] == 0.0
    assert plot["measured"]["cuff_forces"].keys() == {"loop1", "loop2", "loop3"}
    assert plot["report"]["accepted"] == len(session)


def test_a_lagging_device_shows_as_a_time_shift(session, tmp_path):
    lag = 0.020
    base = session[0].stamp
    shifted = [
        JointStateRecord.crank(
            r.stamp, r.positions[0], r.velocities[0], PROFILE(r.stamp - base + lag)
        )
        for r in session
    ]
    report = replay_bag(write_joint_states(tmp_path / "lagging", shifted), fresh_mirror()).report
    assert report.time_shift == pytest.approx(lag, abs=1.5e-3)
    assert report.crank_rmse_shifted < report.open_loop_rmse / 5


def test_bad_messages_in_a_bag_are_counted(session, tmp_path):
    bad = list(session[:100])
    bad.insert(10, JointStateRecord.crank(session[10].stamp, math.nan, 0.0, 0.0))
    bad.insert(20, JointStateRecord.crank(session[5].stamp, 0.5, 0.0, 0.0))  # out of order
    bad.insert(30, JointStateRecord.crank(session[30].stamp + 1e-3, 9.0, 0.0, 0.0))  # range
    bad.insert(40, JointStateRecord(1, 0, ("mcp",), (0.1,), (0.0,), (0.0,)))  # no crank
    # the recorder's log time is the arrival order, whatever the header stamps say
    bad = [replace(r, log_time=session[0].log_time + i * 1000) for i, r in enumerate(bad)]
    report = replay_bag(write_joint_states(tmp_path / "bad", bad), fresh_mirror()).report
    assert report.accepted == 100
    assert report.rejected == {
        "non_finite": 1,
        "out_of_order": 1,
        "out_of_range": 1,
        "missing_joint": 1,
    }


def test_topic_choice(session, tmp_path):
    store = get_typestore(Stores.ROS2_JAZZY)
    path = tmp_path / "two_topics"
    other = write_joint_states(tmp_path / "single", session[:50])
    _, records = read_joint_states(other)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        a = writer.add_connection(
            "/device/joint_states", "sensor_msgs/msg/JointState", typestore=store
        )
        b = writer.add_connection(
            "/exotwin/joint_states", "sensor_msgs/msg/JointState", typestore=store
        )
        s = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__String as String

        for i, rec in enumerate(records):
            raw = _serialize(store, rec)
            writer.write(a, 1000 + i, raw)
            writer.write(b, 1000 + i, raw)
        writer.write(s, 5000, store.serialize_cdr(String(data="hi"), "std_msgs/msg/String"))
    with pytest.raises(BagError, match="2 JointState topics"):
        read_joint_states(path)
    topic, chosen = read_joint_states(path, "/device/joint_states")
    assert topic == "/device/joint_states"
    assert [replace(r, log_time=0) for r in chosen] == [replace(r, log_time=0) for r in records]
    with pytest.raises(BagError, match="not a JointState topic"):
        read_joint_states(path, "/chatter")


def _serialize(store, rec: JointStateRecord) -> memoryview:
    types = store.types
    msg = types["sensor_msgs/msg/JointState"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](
                sec=rec.stamp_sec, nanosec=rec.stamp_nanosec
            ),
            frame_id="",
        ),
        name=list(rec.names),
        position=np.asarray(rec.positions),
        velocity=np.asarray(rec.velocities),
        effort=np.asarray(rec.efforts),
    )
    return store.serialize_cdr(msg, "sensor_msgs/msg/JointState")


def test_cli_table_json_and_errors(bag, tmp_path, capsys):
    assert main(["replay", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "crank angle RMSE (measured vs twin, re-anchored every 0.5 s)" in out
    assert "messages / accepted" in out
    assert main(["replay", str(bag), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["accepted"] == report["messages"] == 1501
    assert report["max_closure_residual"] <= 1e-9
    assert main(["replay", str(tmp_path / "missing")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["replay", str(bag), "--topic", "/nope"]) == 2
    assert "/nope" in capsys.readouterr().err


def test_cli_replay_with_a_stored_patient(bag, tmp_path, capsys):
    from app.core.db import make_engine, run_migrations
    from patients import store
    from patients.model import PatientCreate

    url = f"sqlite:///{tmp_path / 'patients.db'}"
    run_migrations(url)
    engine = make_engine(url)
    profile = PatientCreate(code="MIRROR-01", side="right", hand_length_mm=170.0)
    store.create_patient(engine, profile, changed_by="test")
    engine.dispose()
    args = ["replay", str(bag), "--patient", "MIRROR-01", "--database-url", url, "--json"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["messages"] == 1501
    assert report["accepted"] + sum(report["rejected"].values()) == 1501
    assert report["accepted"] > 0 and report["max_closure_residual"] <= 1e-9
    assert main(["replay", str(bag), "--patient", "NOBODY", "--database-url", url]) == 2
    assert "NOBODY" in capsys.readouterr().err


def min_jerk_session(dyn: ReducedDynamics, seconds: float = 10.0, amplitude: float = 0.9):
    """Flex 0 → 0.9 rad and back in 4 s, then hold still at 0: torque = the twin's inverse
    dynamics of that motion (θ̈ is affine in the motor torque)."""
    t = np.arange(round(seconds * 1000) + 1) * 1e-3
    period = 2.0

    def shape(s):
        s = np.clip(s, 0.0, 1.0)
        return (
            10 * s**3 - 15 * s**4 + 6 * s**5,
            (30 * s**2 - 60 * s**3 + 30 * s**4),
            (60 * s - 180 * s**2 + 120 * s**3),
        )

    up, up_d, up_dd = shape(t / period)
    down, down_d, down_dd = shape((t - period) / period)
    first = t < period
    second = (t >= period) & (t < 2 * period)
    theta = amplitude * np.where(first, up, np.where(second, 1 - down, 0.0))
    theta_dot = amplitude / period * np.where(first, up_d, np.where(second, -down_d, 0.0))
    theta_ddot = amplitude / period**2 * np.where(first, up_dd, np.where(second, -down_dd, 0.0))
    records = []
    for time_, a, v, acc in zip(t, theta, theta_dot, theta_ddot, strict=True):
        a0 = dyn.acceleration(float(a), float(v), 0.0)
        a1 = dyn.acceleration(float(a), float(v), 1.0)
        torque = (acc - a0) / (a1 - a0)
        records.append(JointStateRecord.crank(1_700_000_000.0 + time_, a, v, torque))
    return records


def test_a_twin_generated_session_held_still_replays_within_a_tenth_of_a_degree(tmp_path):
    # the nominal device without a passive finger: holding still at θ = 0 is an unstable
    # equilibrium, so the open-loop prediction leaves it and reaches an end stop
    mech = Mechanism.from_urdf(URDF)
    records = min_jerk_session(ReducedDynamics(mech))
    fresh = Mechanism.from_urdf(URDF)
    result = replay_bag(
        write_joint_states(tmp_path / "held", records), Mirror(fresh, ReducedDynamics(fresh))
    )
    report = result.report
    assert report.accepted == len(records) == 10001
    assert report.compared == len(records)  # every sample, not a fragment
    assert report.crank_rmse <= math.radians(0.1)
    assert report.crank_max_error <= math.radians(0.5)
    assert report.horizons == 20
    # the open-loop prediction stops early and the report says so instead of an RMSE
    assert math.isnan(report.open_loop_rmse) and math.isnan(report.time_shift)
    assert report.open_loop_compared < len(records)
    assert "open-loop prediction from the first sample stopped" in report.prediction_note
    assert "end stop" in report.prediction_note
    text = format_report(report)
    (shift_row,) = [line for line in text.splitlines() if line.startswith("best time shift")]
    assert shift_row.split()[-1] == "n/a"  # no "0.000 ms" beside an n/a
    assert f"n/a: stopped after {report.open_loop_compared} of 10001 samples" in text
    # the plotted prediction is increasing in time and spans the session
    assert np.all(np.diff(result.predicted_time) > 0)
    assert result.predicted_time[-1] == pytest.approx(10.0, abs=2e-3)


def damaged_bags(session: list[JointStateRecord], root: Path) -> dict[str, Path]:
    """Every way a recording arrives broken: (name → bag path)."""
    root.mkdir(parents=True, exist_ok=True)
    good = write_joint_states(root / "good", session[:300])
    data = next(good.glob("*.mcap")).read_bytes()
    header_length = int.from_bytes(data[9:17], "little")
    out = {}
    for name, content in {
        "corrupt": data[:300] + bytes((b * 7 + 13) % 256 for b in data[300:900]) + data[900:],
        "truncated": data[: len(data) // 2],
        "header_only": data[: 8 + 9 + header_length],
        "magic_only": data[:8],
        "zero_bytes": b"",
    }.items():
        path = root / f"{name}.mcap"
        path.write_bytes(content)
        out[name] = path
    store = get_typestore(Stores.ROS2_JAZZY)
    path = root / "truncated_payload"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(
            "/device/joint_states", "sensor_msgs/msg/JointState", typestore=store
        )
        for i, rec in enumerate(session[:20]):
            raw = bytes(_serialize(store, rec))
            writer.write(connection, 1000 + i, raw[:30] if i == 7 else raw)
    out["truncated_payload"] = path
    path = root / "empty"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection("/device/joint_states", "sensor_msgs/msg/JointState", typestore=store)
    out["empty"] = path
    return out


_DAMAGE_WORDS = {
    "corrupt": ("damaged", "mcap recover"),
    "truncated": ("truncated", "mcap recover"),
    "header_only": ("ends after its header", "mcap recover"),
    "magic_only": ("ends after its header", "mcap recover"),
    "zero_bytes": ("empty (0 bytes)", "record the session again"),
    "truncated_payload": ("message 8", "truncated or corrupt payload", "ros2 bag reindex"),
    "empty": ("no messages on '/device/joint_states'", "ros2 bag info"),
}


def test_damaged_and_empty_bags_exit_2_with_one_line_and_no_traceback(session, tmp_path):
    import subprocess
    import sys

    bags = damaged_bags(session, tmp_path)
    assert bags.keys() == _DAMAGE_WORDS.keys()
    for name, path in bags.items():
        with pytest.raises(BagError) as caught:
            read_joint_states(path)
        message = str(caught.value)
        assert "\n" not in message
        for words in _DAMAGE_WORDS[name]:
            assert words in message, (name, message)
    # the command itself, as a user runs it: exit 2, one line on stderr, no traceback
    repo = Path(__file__).resolve().parents[1]
    for name in ("corrupt", "truncated_payload", "header_only", "empty"):
        result = subprocess.run(
            [sys.executable, "-m", "app.cli", "replay", str(bags[name])],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert result.returncode == 2, (name, result.stderr)
        assert "Traceback" not in result.stderr and result.stdout == ""
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("exotwin replay: "), result.stderr
        assert _DAMAGE_WORDS[name][0] in lines[0]


def test_a_held_torque_declares_its_changes_and_costs_a_few_substeps_per_sample():
    """Issue 13: a recorded torque changing at every sample is integrated in about two
    sub-steps per sample (it took ≈ 60 when the changes were undeclared jumps), and the
    angle is that of the exact zero-order hold within the integration tolerance."""
    from app.live.replay import HeldTorque

    t = np.arange(31) * 1e-3
    tau = 0.02 + 0.005 * np.sin(np.arange(31) / 3.0)
    tau[10] = tau[9]  # an unchanged sample: no kink
    held = HeldTorque(t, tau)
    assert [held(float(x)) for x in t] == tau.tolist()  # the recorded value at each sample
    assert held(0.0105) == tau[10] and held(-1.0) == tau[0] and held(1.0) == tau[-1]
    assert held(0.002 - 0.5e-9) == pytest.approx(0.5 * (tau[1] + tau[2]), abs=1e-12)
    assert len(held.breakpoints()) == 2 * 29 and 0.0095 not in held.breakpoints()
    np.testing.assert_allclose(held.sample(t + 4e-4), tau, atol=0)
    mech = Mechanism.from_urdf(URDF)
    dyn = patient_dynamics(mech)
    run = simulate(dyn, held, 0.03, dt=1e-3, theta0=0.4)
    assert run.substeps <= 4 * 30  # the two sides of each change (and the start)

    def jumping(now: float) -> float:  # the exact hold, changes undeclared
        return float(tau[min(max(int(np.searchsorted(t, now, side="right")) - 1, 0), 30)])

    exact = simulate(dyn, jumping, 0.03, dt=1e-3, theta0=0.4)
    assert exact.substeps > 5 * run.substeps, exact.substeps  # the undeclared jumps
    # within the tolerance (1e-8 rad per second simulated): the edges shift ½ Δτ · 1 ns each
    np.testing.assert_allclose(run.crank_angle, exact.crank_angle, rtol=0, atol=1e-10)
