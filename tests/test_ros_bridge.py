"""The ROS 2 bridge on real rclpy (the ``ros`` extra): live ramp, adversarial input, replay.

The test command installs the extra, so a missing rclpy is a failure here, never a skip.
Discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``)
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
    parse_joint_state,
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


# ------------------------------------------------------------------ a device that misbehaves
class DeviceEmulator:
    """A device that stamps each message with its own clock at the moment it publishes it.

    Under CPU contention it runs late and then catches up, publishing back to back with
    stamps microseconds apart — what the project's fixed-schedule stand-in never does. The
    crank follows θ(t) = 0.6 + 0.3 sin(πt) with the matching velocity, evaluated at the
    stamp, so every clean message is consistent with its neighbours whatever the lateness.
    """

    def __init__(self, node, topic: str, reliability: str):
        from app.live.ros_bridge import device_qos

        self.publisher = node.create_publisher(JointState, topic, device_qos(reliability, 1000))
        self.clean = 0
        self.faults: list[tuple[str, float]] = []  # (kind, device stamp it happened at)
        self.clock_offset = 0.0  # device clock = time.time() + offset

    @staticmethod
    def angle(t: float) -> float:
        return 0.6 + 0.3 * math.sin(math.pi * (t % 1000.0))

    @staticmethod
    def velocity(t: float) -> float:
        return 0.3 * math.pi * math.cos(math.pi * (t % 1000.0))

    def now(self) -> float:
        return time.time() + self.clock_offset

    def send(self, stamp: float, angle=None, velocity=None, names=("crank",)) -> None:
        angle = self.angle(stamp) if angle is None else angle
        velocity = self.velocity(stamp) if velocity is None else velocity
        n = len(names)
        self.publisher.publish(_msg(stamp, names, [angle] * n, [velocity] * n, [0.01] * n))

    def clean_for(self, seconds: float, rate: float = 1000.0) -> None:
        """Clean messages on a 1 kHz schedule, each stamped when actually published."""
        start = time.perf_counter()
        for k in range(round(seconds * rate)):
            delay = start + k / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.send(self.now())
            self.clean += 1

    def fault(self, kind: str, **fields) -> None:
        stamp = self.now()
        self.faults.append((kind, stamp))
        self.send(fields.pop("stamp", stamp), **fields)


@pytest.mark.parametrize("reliability", ["reliable", "best_effort"])
def test_a_real_device_under_load_with_every_fault_is_mirrored(context, reliability):
    mech = Mechanism.from_urdf(URDF)
    mirror = Mirror(mech, ReducedDynamics(mech))
    ns, device_topic = f"/emulated_{reliability}", f"/emulated_{reliability}_device/joint_states"
    bridge = MirrorBridge(
        mirror, BridgeConfig(device_topic=device_topic, namespace=ns), context=context
    )
    lines: list[str] = []
    mirror.set_log(lines.append)
    evaluated: list[float] = []
    mirror.subscribe(lambda state: evaluated.append(state.stamp))
    bridge.start()
    node = rclpy.create_node(f"emulated_{reliability}", context=context)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])  # a busy neighbour
    try:
        device = DeviceEmulator(node, device_topic, reliability)
        deadline = time.monotonic() + 10
        while device.publisher.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        device.clean_for(0.5)
        t = device.now()
        device.fault("future_stamp", stamp=t + 3600.0)  # one stamp an hour ahead
        device.clean_for(0.3)
        device.fault("non_finite", angle=math.nan)
        device.clean_for(0.01)
        device.fault("non_finite", velocity=math.inf)
        device.clean_for(0.2)
        device.fault("missing_joint", names=("mcp", "pip"))  # wrong names
        device.clean_for(0.2)
        t = device.now()
        device.fault("spike", angle=min(device.angle(t) + 1.0, 1.8))  # inside the range
        device.clean_for(0.3)
        t0 = device.now()  # a 10 kHz burst: 100 clean samples 0.1 ms apart, back to back
        for k in range(100):
            device.send(t0 + k * 1e-4)
        device.clean += 100
        time.sleep(0.011)
        device.clean_for(0.3)
        time.sleep(2.0)  # the device is silent for 2 s
        device.faults.append(("gap", device.now()))
        device.clean_for(0.4)
        device.clock_offset = 1000.0 - time.time()  # the device reboots: its clock restarts
        device.faults.append(("clock_reset", device.now()))
        device.clean_for(0.8)
        assert wait_until(lambda: mirror.counters().received >= device.clean + 5, 10)
        time.sleep(0.3)
    finally:
        busy.kill()
        busy.wait()
        node.destroy_node()
        bridge.close()

    c = mirror.counters()
    clean = device.clean
    assert c.received == clean + 5 and c.dropped == 0
    assert c.accepted >= 0.99 * clean, (c.accepted, clean, c.rejected)
    assert c.rejected == {
        "future_stamp": 1,
        "non_finite": 2,
        "missing_joint": 1,
        "spike": 1,
        "out_of_order": 2,  # the reset device's first two stamps, while confirming it
    }
    assert c.resyncs == 1 and c.gaps >= 1
    assert bridge.stats.internal_errors == 0
    # one log line per fault (the second non-finite is summarised later, rate-limited)
    for kind, words in {
        "future_stamp": "ahead of the device clock",
        "non_finite": "non_finite",
        "missing_joint": "missing_joint",
        "spike": "spike",
        "clock_reset": "re-anchored",
        "gap": "silent for",
    }.items():
        assert sum(words in line for line in lines) == 1, (kind, lines)
    # the mirror is back within 0.5 s of device time after each fault (outputs at 100 Hz)
    evaluated_ = np.array(evaluated)
    for kind, stamp in device.faults:
        after = evaluated_[(evaluated_ > stamp) & (evaluated_ <= stamp + 0.5)]
        assert after.size, f"no output within 0.5 s after the {kind} at {stamp:.3f} s"
    assert evaluated_[-1] > 1000.5  # mirroring on the rebooted device's clock


def test_an_incompatible_device_is_reported_and_nothing_spins(context):
    mech = Mechanism.from_urdf(URDF)
    mirror = Mirror(mech, ReducedDynamics(mech))
    ns, device_topic = "/qos_test", "/qos_test_device/joint_states"
    bridge = MirrorBridge(
        mirror,
        BridgeConfig(device_topic=device_topic, namespace=ns, device_reliability="reliable"),
        context=context,
    )
    bridge.start()
    node = rclpy.create_node("qos_device", context=context)
    try:
        DevicePlayer(node, device_topic, reliability="best_effort")  # never matches
        from rclpy.qos import DurabilityPolicy, QoSProfile

        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(JointState, f"{ns}/joint_states", lambda _: None, latched)
        assert wait_until(lambda: bridge.stats.qos_event_count >= 2, 10)
        events = bridge.status()["bridge"]["qos"]["events"]
        peers = {(e["peer"], e["policy"]) for e in events}
        assert ("device", "RELIABILITY") in peers and ("subscriber", "DURABILITY") in peers
        assert any("device_reliability:=best_effort" in e["text"] for e in events)
        # every wait blocks: the device thread wakes for its 0.1 s timeout only, not in a loop
        before = bridge._device_loop.wakeups
        time.sleep(1.0)
        assert bridge._device_loop.wakeups - before <= 30
    finally:
        node.destroy_node()
        bridge.close()
    assert mirror.counters().received == 0


def test_serialized_messages_in_and_out_match_rclpy():
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64

    from app.live.ros_bridge import (
        CdrError,
        _StampedCdr,
        float64_cdr,
        parse_joint_state,
    )

    msg = _msg(1_700_000_000.25, ["a", "crank", "ünï"], [0.1, 0.2, 0.3], [1.0, 2.0, 3.0], [])
    raw = serialize_message(msg)
    sec, nanosec, names, positions, velocities, efforts = parse_joint_state(raw)
    assert (sec, nanosec) == (msg.header.stamp.sec, msg.header.stamp.nanosec)
    assert names == ["a", "crank", "ünï"] and positions == (0.1, 0.2, 0.3)
    assert velocities == (1.0, 2.0, 3.0) and efforts == ()
    for cut in (3, 10, 20, len(raw) - 5):
        with pytest.raises(CdrError):
            parse_joint_state(raw[:cut])
    joints = ("crank", "mcp", "coupler1_joint")
    q, v = np.array([0.1, -0.2, 0.3]), np.array([1.5, 0.0, -2.5])
    out = deserialize_message(_StampedCdr("", joints, 3).joint_state(12, 345, q, v), JointState)
    assert (out.header.stamp.sec, out.header.stamp.nanosec, out.header.frame_id) == (12, 345, "")
    assert tuple(out.name) == joints and list(out.position) == list(q)
    assert list(out.velocity) == list(v) and len(out.effort) == 0
    for frame in ("fingertip", "loop1_b", "x"):
        w = deserialize_message(
            _StampedCdr(frame, None).wrench(7, 8, (1.0, 2.0, 3.0)), WrenchStamped
        )
        assert w.header.frame_id == frame and (w.header.stamp.sec, w.header.stamp.nanosec) == (7, 8)
        assert (w.wrench.force.x, w.wrench.force.y, w.wrench.force.z) == (1.0, 2.0, 3.0)
        assert (w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z) == (0.0, 0.0, 0.0)
    assert deserialize_message(float64_cdr(-0.125), Float64).data == -0.125


@pytest.mark.parametrize("frame_id", ["", "b", "base_link", "abcdefg"])
@pytest.mark.parametrize(
    "names", [["crank"], ["a", "crank"], ["crank", "mcp_joint", "x"], ["ü", "cr", "crank"]]
)
def test_the_fast_crank_reader_agrees_with_the_cdr_parser_or_declines(frame_id, names):
    from rclpy.serialization import serialize_message

    from app.live.ros_bridge import CdrError, _CrankLayout

    def raw(stamp: float, k: float, n: int | None = None, name_list=names) -> bytes:
        m = len(name_list) if n is None else n
        msg = _msg(
            stamp,
            name_list,
            [0.1 * i + k for i in range(len(name_list))],
            [1.0 + i - k for i in range(m)],
            [-0.5 * i + 2 * k for i in range(m)],
        )
        msg.header.frame_id = frame_id
        return serialize_message(msg)

    first = raw(1_700_000_000.5, 0.0)
    layout = _CrankLayout(first, "crank")
    # the CDR padding is not part of the layout (senders need not clear it)
    scrambled = bytearray(first)
    end = layout.segments[-1][0] + len(layout.segments[-1][1])  # after the position count
    padding = [
        k
        for k in range(12, end)
        if not any(start <= k < start + len(part) for start, part in layout.segments)
    ]
    for k in padding:
        scrambled[k] ^= 0x5A
    assert layout.read(bytes(scrambled)) == layout.read(first) is not None
    assert len(padding) == sum(-(len(n.encode()) + 1) % 4 for n in [frame_id, *names])
    index = names.index("crank")
    for k, stamp in enumerate((1_700_000_000.501, 1_700_000_001.0, 12.25)):
        message = raw(stamp, 0.01 * k)
        sec, nanosec, _, positions, velocities, efforts = parse_joint_state(message)
        expected = (sec, nanosec, positions[index], velocities[index], efforts[index])
        assert layout.read(message) == expected
    # any other layout is declined (and goes to the general parser)
    assert layout.read(raw(1.0, 0.0, n=0)) is None  # no velocities / efforts
    assert layout.read(raw(1.0, 0.0, name_list=[*names[:-1], names[-1] + "x"])) is None
    assert layout.read(raw(1.0, 0.0, name_list=[*names, "extra"])) is None
    message = raw(1.0, 0.0)
    assert layout.read(message[:-1]) is None
    assert layout.read(b"\x01" + message[1:]) is None  # big-endian encapsulation
    with pytest.raises(CdrError):
        _CrankLayout(raw(1.0, 0.0, n=0), "crank")
    with pytest.raises(CdrError):
        _CrankLayout(message, "other")


def test_a_mirror_that_falls_behind_drops_oldest_first_and_says_so(context):
    mech = Mechanism.from_urdf(URDF)
    mirror = Mirror(mech, ReducedDynamics(mech))
    ns, device_topic = "/behind_test", "/behind_test_device/joint_states"
    bridge = MirrorBridge(
        mirror,
        BridgeConfig(device_topic=device_topic, namespace=ns, device_depth=10),
        context=context,
    )
    lines: list[str] = []
    mirror.set_log(lines.append)
    bridge.start()
    node = rclpy.create_node("behind_device", context=context)
    try:
        player = DevicePlayer(node, device_topic)
        assert player.wait_for_subscribers(timeout=10)
        t = time.time()
        player.publish(_msg(t, ["crank"], [0.5], [0.0], [0.0]))
        assert wait_until(lambda: mirror.counters().accepted == 1, 5)
        bridge.stop_device_loop()  # the mirror stalls; the device goes on
        for k in range(1, 101):
            player.publish(_msg(t + k * 1e-3, ["crank"], [0.5], [0.0], [0.0]))
        time.sleep(0.3)
        bridge.start_device_loop()
        assert wait_until(lambda: mirror.counters().received >= 11, 5)
        time.sleep(0.2)
    finally:
        node.destroy_node()
        bridge.close()
    c = mirror.counters()
    assert c.received == 11 and c.accepted == 11  # the newest 10 survived, in order
    assert c.dropped == 90 and bridge.stats.sequence_drops == 90
    assert mirror.latest().stamp == pytest.approx(t + 0.1, abs=1e-6)
    dropped = [line for line in lines if "dropped" in line]
    assert len(dropped) == 1 and "90 device message(s) dropped, oldest first" in dropped[0]
    assert bridge.status()["mirror"]["dropped"] == 90
