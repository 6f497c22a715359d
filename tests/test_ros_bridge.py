"""The ROS 2 bridge on real rclpy (the ``ros`` extra): live ramp, adversarial input, replay.

The test command installs the extra, so a missing rclpy is a failure here, never a skip.
Discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, design.md §5)
and each run takes its own ROS domain, so parallel runs do not see each other.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["ROS_DOMAIN_ID"] = str(10 + os.getpid() % 90)

import numpy as np
import pinocchio as pin
import pytest
import rclpy
from rcl_interfaces.srv import GetParameters
from rclpy.context import Context
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from app.live.mirror import Mirror
from app.live.replay import JointStateRecord, replay_bag, write_joint_states
from app.live.ros_bridge import (
    DESCRIPTION_QOS,
    BridgeConfig,
    DevicePlayer,
    MirrorBridge,
    MirrorListener,
    Spinner,
    record_message,
    seconds_to_stamp,
)
from twin import Mechanism, ReducedDynamics

REPO = Path(__file__).resolve().parents[1]
URDF = REPO / "urdf" / "exo_finger.urdf"
LOOPS = ("loop1", "loop2", "loop3")

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def offline() -> tuple[Mechanism, ReducedDynamics]:
    mech = Mechanism.from_urdf(URDF)
    return mech, ReducedDynamics(mech)


def ramp_records(start_stamp: float, seconds: float = 2.0, rate: float = 1000.0):
    """A crank ramp θ: −0.3 → 1.5 rad at the device rate, with a slowly varying torque."""
    n = round(seconds * rate)
    start_ns = round(start_stamp * 1e9)
    period_ns = round(1e9 / rate)
    speed = 1.8 / seconds
    records = []
    for k in range(n):
        total = start_ns + k * period_ns
        records.append(
            JointStateRecord(
                stamp_sec=total // 1_000_000_000,
                stamp_nanosec=total % 1_000_000_000,
                names=("crank",),
                positions=(-0.3 + speed * k / rate,),
                velocities=(speed + 0.05 * math.sin(k / 50.0),),
                efforts=(0.01 + 0.005 * math.sin(k / 100.0),),
                log_time=total,
            )
        )
    return records


def local(mech: Mechanism, q: np.ndarray, frame: str, force: np.ndarray) -> np.ndarray:
    data = mech.model.createData()
    pin.framesForwardKinematics(mech.model, data, q)
    return data.oMf[mech.model.getFrameId(frame)].rotation.T @ force


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_live_ramp_at_1khz_is_closed_matches_offline_and_replays_the_same(
    context, offline, tmp_path
):
    mech, dyn = offline
    ns, device_topic = "/live_test", "/live_test_device/joint_states"
    bridge = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "mirror",
            "--urdf",
            str(URDF),
            "--namespace",
            ns,
            "--output-rate",
            "0",  # every accepted sample published (compared one by one below)
            "--ros-args",  # the device topic as a ROS parameter override
            "-p",
            f"device_topic:={device_topic}",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    node = rclpy.create_node("live_test_device", context=context)
    spinner = None
    try:
        player = DevicePlayer(node, device_topic)
        listener = MirrorListener(node, ns, LOOPS)
        spinner = Spinner(node)
        assert player.wait_for_subscribers(timeout=30), "bridge never subscribed"
        assert wait_until(lambda: listener.descriptions, 10), "no latched robot_description"
        assert listener.descriptions[0] == URDF.read_text()
        assert wait_until(lambda: node.count_publishers(f"{ns}/torque_error") >= 1, 10)

        # robot_description is also a parameter of the node
        client = node.create_client(GetParameters, f"{ns}/exotwin_mirror/get_parameters")
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(GetParameters.Request(names=["robot_description"]))
        assert wait_until(future.done, 10)
        assert future.result().values[0].string_value == URDF.read_text()

        time.sleep(0.3)  # the bridge re-checks its outputs' subscribers every 0.1 s
        records = ramp_records(time.time() + 0.05)
        n = len(records)
        player.play(records)
        arrived = listener.wait_for(n, timeout=30)
        assert arrived, (
            f"{len(listener.joint_states)}/{n} arrived; bridge: {listener.statuses[-1:]}"
        )
        assert wait_until(
            lambda: (
                min(len(listener.residuals), len(listener.torque_errors)) >= n
                and all(len(v) >= n for v in listener.cuffs.values())
                and len(listener.fingertip) >= n
            ),
            10,
        )
        assert wait_until(
            lambda: listener.statuses and listener.statuses[-1]["mirror"]["accepted"] >= n, 5
        )
    finally:
        if spinner is not None:
            spinner.stop()
        node.destroy_node()
        bridge.send_signal(signal.SIGINT)
        try:
            out, err = bridge.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            bridge.kill()
            out, err = bridge.communicate()
    assert bridge.returncode == 0, err[-2000:]
    final = json.loads(out.strip().splitlines()[-1])
    assert final["mirror"]["accepted"] == n and final["mirror"]["rejected_total"] == 0
    assert final["bridge"]["internal_errors"] == 0
    status = listener.statuses[-1]
    assert status["bridge"]["published"] == n

    # every full joint state: right stamp, every joint, closed, equal to the twin offline
    assert len(listener.joint_states) == n
    assert len(listener.residuals) == n and max(listener.residuals) <= 1e-9
    for rec, js, tip, *cuffs in zip(
        records, listener.joint_states, listener.fingertip, *listener.cuffs.values(), strict=True
    ):
        assert js.stamp == rec.stamp and tip.stamp == rec.stamp
        assert js.names == tuple(mech.joint_names)
        q = np.array(js.positions)
        assert mech.closure_residual(q) <= 1e-9
        theta, theta_dot, tau = rec.positions[0], rec.velocities[0], rec.efforts[0]
        q_offline = mech.close(theta)
        np.testing.assert_allclose(q, q_offline, atol=1e-9)
        np.testing.assert_allclose(
            js.velocities, mech.motion_direction(q_offline) * theta_dot, atol=1e-8
        )
        st = dyn.evaluate(theta, theta_dot, tau)
        assert tip.frame_id == "fingertip"
        np.testing.assert_allclose(
            tip.force, local(mech, q_offline, "fingertip", st.fingertip_force), atol=1e-9
        )
        for k, (loop, cuff) in enumerate(zip(mech.spec.loops, cuffs, strict=True)):
            assert cuff.frame_id == loop.frame_b and cuff.stamp == rec.stamp
            np.testing.assert_allclose(
                cuff.force,
                local(mech, q_offline, loop.frame_b, st.cuff_forces[k]),
                rtol=1e-6,
                atol=1e-9,
            )

    # the same messages recorded as a rosbag2 MCAP replay to the same result as live
    bag = write_joint_states(tmp_path / "live_session", records, topic=device_topic)
    fresh = Mechanism.from_urdf(URDF)
    replayed = replay_bag(bag, Mirror(fresh, ReducedDynamics(fresh)))
    assert replayed.report.accepted == n
    for js, cuffs, err, state in zip(
        listener.joint_states,
        zip(*listener.cuffs.values(), strict=True),
        listener.torque_errors,
        replayed.states,
        strict=True,
    ):
        np.testing.assert_allclose(js.positions, state.joint_positions, rtol=0, atol=1e-12)
        for cuff, force in zip(cuffs, state.cuff_forces_local, strict=True):
            np.testing.assert_allclose(cuff.force, force, rtol=1e-12, atol=1e-12)
        if math.isnan(state.torque_error):
            assert math.isnan(err)
        else:
            assert err == pytest.approx(state.torque_error, rel=1e-9, abs=1e-12)
    assert math.isnan(listener.torque_errors[0])
    assert all(math.isfinite(e) for e in listener.torque_errors[1:])


def _msg(stamp: float, names, positions, velocities, efforts) -> JointState:
    msg = JointState()
    msg.header.stamp = seconds_to_stamp(stamp) if stamp else msg.header.stamp
    msg.name = list(names)
    msg.position = [float(x) for x in positions]
    msg.velocity = [float(x) for x in velocities]
    msg.effort = [float(x) for x in efforts]
    return msg


def test_adversarial_messages_are_counted_rejected_and_survived(context):
    mech = Mechanism.from_urdf(URDF)
    mirror = Mirror(mech, ReducedDynamics(mech))
    ns, device_topic = "/adversarial_test", "/adversarial_test_device/joint_states"
    bridge = MirrorBridge(
        mirror,
        BridgeConfig(device_topic=device_topic, namespace=ns, output_rate=0.0),
        context=context,
    )
    bridge.start()
    node = rclpy.create_node("adversarial_device", context=context)
    spinner = None
    try:
        player = DevicePlayer(node, device_topic)
        listener = MirrorListener(node, ns, LOOPS)
        sensor_data = []  # robot_state_publisher subscribes best effort (SensorDataQoS)
        node.create_subscription(
            JointState, f"{ns}/joint_states", sensor_data.append, qos_profile_sensor_data
        )
        spinner = Spinner(node)
        assert player.wait_for_subscribers(timeout=10)
        assert wait_until(lambda: node.count_publishers(f"{ns}/joint_states") >= 1, 10)
        time.sleep(0.3)

        t = time.time()

        def good(stamp: float, angle: float = 0.5) -> JointState:
            return _msg(stamp, ["crank"], [angle], [0.1], [0.01])

        sequence = [
            (good(t), None),
            (_msg(t + 0.001, ["crank"], [math.nan], [0.1], [0.0]), "non_finite"),
            (_msg(t + 0.001, ["crank"], [0.5], [math.inf], [0.0]), "non_finite"),
            (_msg(t + 0.001, ["crank"], [0.5], [0.1], [-math.nan]), "non_finite"),
            (_msg(t + 0.001, ["mcp", "pip"], [0.5, 0.1], [0.1, 0.0], [0.0, 0.0]), "missing_joint"),
            (_msg(t + 0.001, ["crank"], [0.5], [], [0.0]), "missing_field"),
            (_msg(t + 0.001, ["crank"], [0.5], [0.1], []), "missing_field"),
            (_msg(t + 0.001, ["crank", "aux"], [0.5], [0.1, 0.0], [0.0, 0.0]), "malformed"),
            (_msg(t + 0.001, ["crank", "crank"], [0.5, 0.6], [0.1] * 2, [0.0] * 2), "malformed"),
            (_msg(t + 0.001, [f"j{i}" for i in range(300)], [0.0] * 300, [], []), "malformed"),
            (_msg(0.0, ["crank"], [0.5], [0.1], [0.0]), "missing_stamp"),
            (good(t + 0.001, angle=2.6), "out_of_range"),
            (good(t + 0.001, angle=-3.0), "out_of_range"),
            (_msg(t + 0.001, ["crank"], [0.5], [1e6], [0.0]), "out_of_range"),
            (_msg(t + 0.001, ["crank"], [0.5], [0.1], [500.0]), "out_of_range"),
            (good(t - 1.0), "out_of_order"),
            (good(t), "duplicate_stamp"),
            (good(t + 10e-6), None),  # 10 µs later is a clean sample, not a burst
            (good(t + 0.5, angle=0.6), None),  # after a 0.5 s gap: accepted, gap counted
        ]
        for msg, _ in sequence:
            player.publish(msg)
            time.sleep(0.002)
        # a flood: 200 clean messages 11 µs apart (a device catching up) -> all kept
        base = t + 0.6
        for k in range(200):
            player.publish(good(base + k * 11e-6, angle=0.6))
        # a device flushing its buffer: 300 valid samples 1 ms apart, back to back
        flush = [good(base + 0.01 + k * 1e-3, angle=0.6 + k * 1e-3) for k in range(300)]
        for msg in flush:
            player.publish(msg)
        player.publish(good(base + 0.5, angle=0.7))
        expected_accepted = 3 + 200 + 300 + 1
        assert listener.wait_for(expected_accepted, timeout=15)
        time.sleep(0.2)

        counters = mirror.counters()
        expected = {}
        for _, reason in sequence:
            if reason:
                expected[reason] = expected.get(reason, 0) + 1
        assert counters.rejected == expected
        assert counters.accepted == expected_accepted
        assert counters.received == len(sequence) + 200 + 300 + 1
        assert counters.gaps == 3  # before t + 0.5, before the flood, before the last one
        assert counters.dropped == 0 and counters.resyncs == 0
        assert bridge.stats.internal_errors == 0
        assert bridge.running
        assert len(listener.joint_states) == expected_accepted
        assert max(listener.residuals) <= 1e-9
        assert all(
            mech.closure_residual(np.array(js.positions)) <= 1e-9 for js in listener.joint_states
        )
        stamps = [js.stamp for js in listener.joint_states]
        assert stamps == sorted(stamps)
        assert len(sensor_data) > 0  # the best-effort (robot_state_publisher) QoS matched

        # a late joiner still gets the latched URDF (transient local, as from
        # robot_state_publisher)
        late = []
        node.create_subscription(String, f"{ns}/robot_description", late.append, DESCRIPTION_QOS)
        assert wait_until(lambda: late, 5) and late[0].data == mech.urdf_xml
    finally:
        if spinner is not None:
            spinner.stop()
        node.destroy_node()
        bridge.close()


def test_record_message_round_trip():
    rec = JointStateRecord(12, 345, ("crank", "x"), (0.1, 0.2), (0.3, 0.4), (0.5, 0.6))
    msg = record_message(rec)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 345)
    assert JointStateRecord.from_message(msg) == rec


def test_mirror_command_without_ros_says_how_to_install():
    code = (
        "import sys; sys.modules['rclpy'] = None\n"
        "from app.cli import main\n"
        "sys.exit(main(['mirror']))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert "pip install -e '.[ros]'" in result.stderr


def test_sigterm_stops_the_mirror_command_cleanly(context):
    ns = "/sigterm_test"
    bridge = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "mirror", "--namespace", ns],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    node = rclpy.create_node("sigterm_probe", context=context)
    try:
        descriptions = []
        node.create_subscription(
            String, f"{ns}/robot_description", descriptions.append, DESCRIPTION_QOS
        )
        spinner = Spinner(node)
        try:
            assert wait_until(lambda: descriptions, 30), "the bridge never came up"
        finally:
            spinner.stop()
        bridge.send_signal(signal.SIGTERM)
        out, err = bridge.communicate(timeout=15)
    finally:
        node.destroy_node()
        if bridge.poll() is None:
            bridge.kill()
            bridge.communicate()
    assert bridge.returncode == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["mirror"]["received"] == 0
