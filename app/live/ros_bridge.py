"""ROS 2 bridge of the live mirror — the only module of exotwin that imports rclpy.

A node (default name ``exotwin_mirror`` in namespace ``/exotwin``) subscribes to the device's
``sensor_msgs/JointState`` (crank position θ [rad], velocity θ̇ [rad/s], effort = commanded
motor torque τ [N·m]), validates every message with :class:`app.live.mirror.Mirror` at the
device rate and publishes, at the output rate (``output_rate``, default 100 Hz; 0 = every
accepted sample), the newest accepted sample's reconstruction with the device's header stamp:

===============================  ==========================  ==================================
topic (relative to namespace)    type                        content
===============================  ==========================  ==================================
``joint_states``                 sensor_msgs/JointState      every joint of the closed chain
                                                             (passive loop joints included):
                                                             position [rad], velocity [rad/s]
``fingertip_wrench``             geometry_msgs/WrenchStamped fingertip force [N] in the contact
                                                             frame (torque 0: a point force)
``cuff_wrench/<loop>``           geometry_msgs/WrenchStamped loop-closure (cuff) force [N] in
                                                             the loop's ``frame_b``
``closure_residual``             std_msgs/Float64            largest loop gap [m]
``torque_error``                 std_msgs/Float64            twin torque for the measured θ̈
                                                             minus commanded τ [N·m]; NaN on the
                                                             first sample and after a gap
``robot_description``            std_msgs/String             the URDF (transient local, latched)
``mirror_status``                std_msgs/String             JSON counters and lag, 1 Hz
                                                             (transient local)
===============================  ==========================  ==================================

QoS: outputs are RELIABLE / VOLATILE / KEEP_LAST 1000 (matches both robot_state_publisher's
best-effort ``SensorDataQoS`` joint-state subscription and reliable subscribers; the depth
lets a slow reliable reader such as a recorder fall 1 s behind at 1 kHz without loss);
``robot_description`` is RELIABLE / TRANSIENT_LOCAL / depth 1 like robot_state_publisher's
own; the device subscription is sensor-data QoS by default (BEST_EFFORT / VOLATILE: it
matches reliable and best-effort devices alike), KEEP_LAST 1000 so bursts are absorbed; when
the queue overflows anyway DDS drops the oldest messages, and the bridge counts them from the
publisher's sequence numbers (``dropped`` in ``mirror_status``, one rate-limited log line).
Incompatible-QoS events (e.g. ``device_reliability=reliable`` against a best-effort device,
or a subscriber asking more than an output offers) are taken from rclpy's event handlers,
logged once per new incompatible peer and reported in ``mirror_status`` (``qos``) and on the
web page's live panel.

The node also offers the URDF as its read-only ``robot_description`` parameter. Malformed
messages are counted by reason (see :class:`app.live.mirror.RejectReason`); no exception in a
callback stops the node. Outputs nobody subscribes to are not serialised (checked every
0.1 s).

Threads: the device subscription sits on a helper node (``<name>_input``) that no executor
spins; one thread waits on it — and on its QoS event handlers — alone, takes every queued
message (a batch), validates each and evaluates/publishes the newest at the output rate — the
input that crosses an output deadline is published right after it is taken, no timer
(:class:`_DeviceLoop`; rclpy's executor rebuilds its wait set on every wake-up). Every wait
blocks: an untaken QoS event keeps a DDS wait set triggered, which is why the handlers are in
the loop's wait set. The main node (parameters, status timer, output QoS events) spins in an
ordinary ``SingleThreadedExecutor``.

Setup: the ``ros-jazzy-*`` wheels from PyPI (``pip install -e '.[ros]'``). Their bootstrap
(``ros_wheels_bootstrapper.pth``) sets ``LD_LIBRARY_PATH`` and re-executes the interpreter
once at start-up, so a plain ``import rclpy`` works in the venv's Python without sourcing a
ROS setup file. Set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` to keep discovery on this
machine.
"""

from __future__ import annotations

import contextlib
import json
import signal
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.context import Context
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_policy_name_from_kind,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from app.live.mirror import Mirror, MirrorState

__all__ = [
    "DESCRIPTION_QOS",
    "OUTPUT_QOS",
    "BridgeConfig",
    "BridgeStats",
    "CdrError",
    "DevicePlayer",
    "MirrorBridge",
    "MirrorListener",
    "ReceivedJointState",
    "ReceivedWrench",
    "Spinner",
    "device_qos",
    "float64_cdr",
    "joint_state_message",
    "parse_joint_state",
    "record_message",
    "run_bridge",
    "seconds_to_stamp",
    "stamp_to_seconds",
    "wrench_message",
]

_WAIT_TIMEOUT_NS = 100_000_000
"""Longest wait of the device loop before it re-checks for shutdown [ns]."""

_SUBSCRIBER_REFRESH = 0.1
"""How often the bridge re-checks which outputs have subscribers [s]."""

OUTPUT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""QoS of the mirrored outputs."""

DESCRIPTION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""QoS of ``robot_description`` and ``mirror_status`` (latched, as robot_state_publisher)."""


def _name_os_thread(name: str) -> None:
    """Give the calling thread an OS-visible name (``/proc``, ``top -H``; Linux, ≤ 15 bytes).

    Python 3.11 names threads only for itself; the benchmark attributes CPU time per thread
    through ``/proc/PID/task/*/comm``. Best effort: nothing happens elsewhere.
    """
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME


def _warning_sink(logger: Any) -> Any:
    """A cheap WARN sink for ``logger`` (an rclpy node logger).

    ``RcutilsLogger.warning`` looks its caller up through :mod:`inspect` and the file
    system (``realpath`` of every frame): tens of ms on a loaded machine, inside the device
    thread. The mirror's lines are rate-limited already and name their own cause, so this
    hands them to rcutils directly (same output, same severity filter, no caller lookup).
    """
    from rclpy.logging import LoggingSeverity

    name, severity = logger.name, LoggingSeverity.WARN

    def sink(text: str) -> None:
        if _rclpy.rclpy_logging_logger_is_enabled_for(name, severity):
            _rclpy.rclpy_logging_rcutils_log(severity, name, text, "mirror", __file__, 0)

    return sink


def device_qos(reliability: str = "best_effort", depth: int = 1000) -> QoSProfile:
    """QoS of the device subscription.

    Args:
        reliability: ``"best_effort"`` (matches every publisher) or ``"reliable"``.
        depth: KEEP_LAST history depth [messages].

    Returns:
        The profile.

    Raises:
        ValueError: Unknown reliability or depth < 1.
    """
    policies = {
        "best_effort": ReliabilityPolicy.BEST_EFFORT,
        "reliable": ReliabilityPolicy.RELIABLE,
    }
    if reliability not in policies:
        raise ValueError(f"device reliability {reliability!r}; allowed: {sorted(policies)}")
    if depth < 1:
        raise ValueError(f"device queue depth {depth}; must be ≥ 1")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=policies[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


_U32 = struct.Struct("<I")
_HEAD = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, frame_id length


class CdrError(ValueError):
    """A serialized JointState that is not little-endian plain CDR, or truncated."""


def parse_joint_state(
    raw: bytes | bytearray | memoryview,
) -> tuple[int, int, list[str], Any, Any, Any]:
    """Read a serialized ``sensor_msgs/JointState`` (plain CDR, as Fast DDS sends it).

    About ten times cheaper than rclpy's deserialisation into a message object (no
    ``JointState``/``Header``/``Time`` objects per message); the bridge takes raw messages
    and falls back to rclpy for anything this does not read.

    Args:
        raw: The serialized message, encapsulation header included.

    Returns:
        ``(sec, nanosec, names, positions, velocities, efforts)``; the arrays are read-only
        ``float`` sequences (memoryview casts of the payload when aligned, else tuples).

    Raises:
        CdrError: Not little-endian plain CDR (XCDR1), or shorter than its own lengths.
    """
    if len(raw) < 16 or raw[0] != 0 or raw[1] != 1:
        raise CdrError("not little-endian plain CDR")
    view = memoryview(raw)[4:]
    end = len(view)
    try:
        sec, nanosec, length = _HEAD.unpack_from(view, 0)
        offset = 12 + length
        offset = (offset + 3) & ~3
        (count,) = _U32.unpack_from(view, offset)
        offset += 4
        if count > end:
            raise CdrError("name count beyond the message")
        names = []
        for _ in range(count):
            offset = (offset + 3) & ~3
            (length,) = _U32.unpack_from(view, offset)
            offset += 4
            if length == 0 or offset + length > end:
                raise CdrError("name beyond the message")
            names.append(bytes(view[offset : offset + length - 1]).decode())
            offset += length
        arrays = []
        for _ in range(3):
            offset = (offset + 3) & ~3
            (count,) = _U32.unpack_from(view, offset)
            offset += 4
            if count:
                offset = (offset + 7) & ~7
            stop = offset + 8 * count
            if stop > end:
                raise CdrError("array beyond the message")
            arrays.append(struct.unpack_from(f"<{count}d", view, offset) if count else ())
            offset = stop
    except struct.error as error:
        raise CdrError(f"truncated: {error}") from None
    except UnicodeDecodeError as error:
        raise CdrError(f"joint name is not UTF-8: {error}") from None
    return sec, nanosec, names, arrays[0], arrays[1], arrays[2]


class _CrankLayout:
    """Where the crank's numbers sit in a device's serialized ``JointState``.

    A device sends the same frame_id and joint names in every message, so everything up to
    the position values is the same bytes each time (but for the CDR padding, which senders
    need not clear) and every number the mirror needs is at a fixed offset. :meth:`read`
    checks that a message has that length and those bytes and reads stamp, θ, θ̇ and τ with
    one precompiled :class:`struct.Struct` call — no names decoded, no arrays or message
    objects made. Anything else (another layout, a malformed message) returns ``None`` and
    takes the general parser.

    Args:
        raw: A well-formed serialized JointState (see :func:`parse_joint_state`).
        crank: The crank's joint name.

    Raises:
        CdrError: ``raw`` is malformed or has no position, velocity and effort for
            ``crank``.
    """

    __slots__ = ("count", "segments", "size", "struct")

    def __init__(self, raw: bytes, crank: str):
        _, _, names, positions, velocities, efforts = parse_joint_state(raw)
        count = len(names)
        if crank not in names or not len(positions) == len(velocities) == len(efforts) == count:
            raise CdrError("no position, velocity and effort for the crank")
        index = names.index(crank)
        fixed: list[tuple[int, int]] = []  # [start, stop) in ``raw`` of bytes that must match
        # offsets below are in ``view`` (the payload after the 4-byte encapsulation header)
        view = memoryview(raw)[4:]

        def keep(start: int, stop: int) -> None:  # bytes [start, stop) of view must match
            start, stop = start + 4, stop + 4
            if fixed and fixed[-1][1] == start:
                fixed[-1] = (fixed[-1][0], stop)
            else:
                fixed.append((start, stop))

        (length,) = _U32.unpack_from(view, 8)
        keep(8, 12 + length)  # frame_id: length and characters
        offset = (12 + length + 3) & ~3
        keep(offset, offset + 4)  # name count
        offset += 4
        for _ in range(count):
            offset = (offset + 3) & ~3
            (length,) = _U32.unpack_from(view, offset)
            keep(offset, offset + 4 + length)  # name: length and characters
            offset += 4 + length
        counts, values = [], []
        for _ in range(3):  # positions, velocities, efforts (each: count, pad, doubles)
            offset = (offset + 3) & ~3
            counts.append(offset)
            offset = ((offset + 4) + 7) & ~7
            values.append(offset + 8 * index)
            offset += 8 * count
        keep(counts[0], counts[0] + 4)  # position count
        fields = [(4, "i"), (8, "I"), (values[0] + 4, "d"), (counts[1] + 4, "I")]
        fields += [(values[1] + 4, "d"), (counts[2] + 4, "I"), (values[2] + 4, "d")]
        fmt, at = "<", 0
        for start, code in fields:
            fmt += f"{start - at}x{code}" if start > at else code
            at = start + struct.calcsize("<" + code)
        self.segments = tuple((start, bytes(raw[start:stop])) for start, stop in fixed)
        self.size = len(raw)
        self.count = count
        self.struct = struct.Struct(fmt)

    def read(self, raw: bytes) -> tuple[int, int, float, float, float] | None:
        """``(sec, nanosec, θ, θ̇, τ)`` if ``raw`` has this layout, else ``None``."""
        if len(raw) != self.size or raw[1] != 1 or raw[0] != 0:
            return None
        for start, part in self.segments:
            if not raw.startswith(part, start):
                return None
        sec, nanosec, angle, n_velocity, velocity, n_effort, effort = self.struct.unpack_from(raw)
        if n_velocity != self.count or n_effort != self.count:
            return None
        return sec, nanosec, angle, velocity, effort


_ENCAPSULATION = b"\x00\x01\x00\x00"  # little-endian plain CDR
_STAMP = struct.Struct("<iI")
_WRENCH = struct.Struct("<6d")
_DOUBLE = struct.Struct("<d")


def _cdr_pad(buf: bytearray, size: int) -> None:
    buf.extend(b"\0" * (-(len(buf) - 4) % size))


def _cdr_string(buf: bytearray, text: str) -> None:
    _cdr_pad(buf, 4)
    data = text.encode() + b"\0"
    buf.extend(_U32.pack(len(data)) + data)


class _StampedCdr:
    """Serialized messages with a header: everything but the stamp and the numbers is fixed.

    ``JointState`` with fixed names and ``WrenchStamped`` with a fixed ``frame_id`` are
    written by concatenating pre-serialized parts (plain CDR, as rclpy would serialize them;
    ``tests/test_ros_bridge.py`` deserializes them back), so an output costs no message objects.
    """

    def __init__(self, frame_id: str, names: tuple[str, ...] | None, n_values: int = 0):
        buf = bytearray(_ENCAPSULATION) + bytearray(8)
        _cdr_string(buf, frame_id)
        if names is None:  # WrenchStamped: force and torque, 6 doubles
            _cdr_pad(buf, 8)
            self.parts: tuple[bytes, ...] = (bytes(buf[12:]),)
            return

        _cdr_pad(buf, 4)
        buf.extend(_U32.pack(len(names)))
        for name in names:
            _cdr_string(buf, name)
        parts = []
        start = 12
        for _ in range(2):  # position, velocity
            _cdr_pad(buf, 4)
            buf.extend(_U32.pack(n_values))
            if n_values:
                _cdr_pad(buf, 8)
            parts.append(bytes(buf[start:]))
            buf.extend(bytes(8 * n_values))
            start = len(buf)
        _cdr_pad(buf, 4)
        buf.extend(_U32.pack(0))  # effort: empty
        parts.append(bytes(buf[start:]))
        self.parts = tuple(parts)

    def joint_state(self, sec: int, nanosec: int, positions: Any, velocities: Any) -> bytes:
        """Serialized JointState (positions, velocities: float64 arrays of ``n_values``)."""
        head, middle, tail = self.parts
        return b"".join(
            (
                _ENCAPSULATION,
                _STAMP.pack(sec, nanosec),
                head,
                positions.tobytes(),
                middle,
                velocities.tobytes(),
                tail,
            )
        )

    def wrench(self, sec: int, nanosec: int, force: Any) -> bytes:
        """Serialized WrenchStamped with force (x, y, z) [N] and zero torque."""
        return b"".join(
            (
                _ENCAPSULATION,
                _STAMP.pack(sec, nanosec),
                self.parts[0],
                _WRENCH.pack(float(force[0]), float(force[1]), float(force[2]), 0.0, 0.0, 0.0),
            )
        )


def float64_cdr(value: float) -> bytes:
    """Serialized ``std_msgs/Float64``."""
    return _ENCAPSULATION + _DOUBLE.pack(value)


def stamp_to_seconds(stamp: Any) -> float:
    """``builtin_interfaces/Time`` → seconds (float; ~0.2 µs resolution at epoch times)."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> TimeMsg:
    """Seconds → ``builtin_interfaces/Time`` (rounded to the nanosecond)."""
    total = round(seconds * 1e9)
    return TimeMsg(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)


def joint_state_message(state: MirrorState, stamp: TimeMsg | None = None) -> JointState:
    """The full closed-chain ``sensor_msgs/JointState`` of a mirror state.

    Args:
        state: Mirror state.
        stamp: Header stamp (default: ``state.stamp``).

    Returns:
        Message with every joint's position [rad] and velocity [rad/s]; effort left empty.
    """
    msg = JointState()
    msg.header.stamp = stamp if stamp is not None else seconds_to_stamp(state.stamp)
    msg.name = list(state.joint_names)
    msg.position = state.joint_positions.tolist()
    msg.velocity = state.joint_velocities.tolist()
    return msg


def wrench_message(force: np.ndarray, frame_id: str, stamp: TimeMsg) -> WrenchStamped:
    """A point force as ``geometry_msgs/WrenchStamped`` (torque zero about the frame origin).

    Args:
        force: Force [N], shape (3,), in ``frame_id``'s axes.
        frame_id: TF frame of the application point.
        stamp: Header stamp.

    Returns:
        The message.
    """
    msg = WrenchStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(x) for x in force)
    return msg


@dataclass(frozen=True)
class BridgeConfig:
    """Settings of the bridge node (each also a ROS parameter of the node).

    Attributes:
        device_topic: The device's ``sensor_msgs/JointState`` topic.
        crank_joint: Name of the crank in the device's message (default: the mechanism's
            independent joint).
        device_reliability: ``"best_effort"`` or ``"reliable"`` device subscription.
        device_depth: Device subscription queue depth [messages].
        node_name: Node name.
        namespace: Node namespace; every output topic is relative to it.
        frame_prefix: Prefix of the wrench ``frame_id`` values (as robot_state_publisher's
            ``frame_prefix``).
        status_period: Period of ``mirror_status`` [s].
        output_rate: Rate of the outputs [Hz] (the newest accepted sample is evaluated and
            published; 0 = every accepted sample, at the device rate).
    """

    device_topic: str = "/device/joint_states"
    crank_joint: str | None = None
    device_reliability: str = "best_effort"
    device_depth: int = 1000
    node_name: str = "exotwin_mirror"
    namespace: str = "/exotwin"
    frame_prefix: str = ""
    status_period: float = 1.0
    output_rate: float = 100.0


@dataclass
class BridgeStats:
    """What the bridge measured about itself.

    Attributes:
        messages: Device messages taken from the subscription.
        published: Accepted samples whose outputs were published.
        internal_errors: Exceptions caught in the callback outside the mirror's validation.
        sequence_drops: Messages missing in the publisher's sequence numbers (assumes one
            device publisher; a restart or a second publisher resets the count base): lost
            in transport or dropped oldest-first by a full device queue.
        batches: Wake-ups of the device thread that took at least one message.
        max_batch: Most messages taken in one wake-up (a backlog being worked off).
        qos_events: Incompatible-QoS (and incompatible-type) events, newest last (≤ 20).
        processing: Receive → outputs published [s], per published sample (last 100 000).
        transport: DDS source timestamp → reception [s], per message (last 100 000).
        lag: Header stamp → outputs published, by the wall clock [s], per published sample
            (last 100 000); meaningful when the device stamps with this machine's clock
            (same host, or PTP/NTP-synchronised).
        pipeline: The device's DDS write (source timestamp) → outputs published [s], per
            published sample: the lag the mirror adds, without the device's own lateness in
            publishing (same clock caveat).
    """

    messages: int = 0
    published: int = 0
    internal_errors: int = 0
    sequence_drops: int = 0
    batches: int = 0
    max_batch: int = 0
    qos_events: list[dict[str, Any]] = field(default_factory=list)
    qos_event_count: int = 0
    processing: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    transport: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    lag: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    pipeline: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))

    def summary(self) -> dict[str, Any]:
        """Counts and p50/p95 of the latencies [ms]."""

        def pct(values: deque[float], p: float) -> float | None:
            return float(np.percentile(np.asarray(values), p) * 1e3) if values else None

        return {
            "messages": self.messages,
            "published": self.published,
            "internal_errors": self.internal_errors,
            "sequence_drops": self.sequence_drops,
            "batches": self.batches,
            "max_batch": self.max_batch,
            "qos": {"incompatible": self.qos_event_count, "events": list(self.qos_events)},
            "processing_ms_p50": pct(self.processing, 50),
            "processing_ms_p95": pct(self.processing, 95),
            "transport_ms_p50": pct(self.transport, 50),
            "transport_ms_p95": pct(self.transport, 95),
            "lag_ms_p50": pct(self.lag, 50),
            "lag_ms_p95": pct(self.lag, 95),
            "lag_ms_max": float(max(self.lag) * 1e3) if self.lag else None,
            "pipeline_ms_p50": pct(self.pipeline, 50),
            "pipeline_ms_p95": pct(self.pipeline, 95),
            "pipeline_ms_max": float(max(self.pipeline) * 1e3) if self.pipeline else None,
        }


class MirrorBridge:
    """The ROS 2 node around a :class:`~app.live.mirror.Mirror`.

    Embedded use (e.g. in the service process)::

        bridge = MirrorBridge(mirror, BridgeConfig(device_topic="/exo/joint_states"),
                              context=ctx)
        bridge.start()           # device thread + executor thread
        ...                      # mirror.latest() / mirror.subscribe(...) meanwhile
        bridge.close()

    Args:
        mirror: The mirror (its mechanism provides the URDF and the frame names).
        config: Topic and QoS settings.
        context: rclpy context (default: the global one; must be initialised).
        parameter_overrides: Passed to the node (e.g. from ``--ros-args``).
    """

    def __init__(
        self,
        mirror: Mirror,
        config: BridgeConfig | None = None,
        *,
        context: Context | None = None,
        parameter_overrides: list[Any] | None = None,
    ):
        self.mirror = mirror
        cfg = config or BridgeConfig()
        self.stats = BridgeStats()
        self._cpu_start = time.process_time()
        self._cpu_first: float | None = None
        self._cpu_last: tuple[float, int] | None = None
        self._stats_lock = threading.Lock()
        self._last_sequence: int | None = None
        self.node = Node(
            cfg.node_name,
            namespace=cfg.namespace,
            context=context,
            parameter_overrides=parameter_overrides or [],
        )
        node = self.node
        device_topic = node.declare_parameter("device_topic", cfg.device_topic).value
        crank = node.declare_parameter(
            "crank_joint", cfg.crank_joint or mirror.mech.independent_joint
        ).value
        reliability = node.declare_parameter("device_reliability", cfg.device_reliability).value
        depth = node.declare_parameter("device_depth", cfg.device_depth).value
        prefix = node.declare_parameter("frame_prefix", cfg.frame_prefix).value
        output_rate = float(node.declare_parameter("output_rate", float(cfg.output_rate)).value)
        if not (output_rate >= 0.0 and output_rate < float("inf")):
            raise ValueError(f"output_rate {output_rate} Hz; must be ≥ 0 (0 = every sample)")
        urdf_xml = mirror.mech.urdf_xml
        node.declare_parameter(
            "robot_description",
            urdf_xml,
            ParameterDescriptor(description="URDF of the mirrored mechanism", read_only=True),
        )
        self.config = BridgeConfig(
            device_topic=str(device_topic),
            crank_joint=str(crank),
            device_reliability=str(reliability),
            device_depth=int(depth),
            node_name=cfg.node_name,
            namespace=cfg.namespace,
            frame_prefix=str(prefix),
            status_period=cfg.status_period,
            output_rate=output_rate,
        )
        self._output_period = 1.0 / output_rate if output_rate > 0 else 0.0
        self._next_output = 0.0
        self._crank = str(crank)
        log = node.get_logger()
        mirror.set_log(_warning_sink(log))
        self._tip_frame = prefix + (mirror.fingertip_frame or "")
        self._cuff_frames = [prefix + f for f in mirror.cuff_frames]

        def publisher(kind: Any, topic: str, qos: QoSProfile) -> Any:
            events = PublisherEventCallbacks(
                incompatible_qos=lambda event: self._on_qos_event("subscriber", topic, event),
                incompatible_type=lambda event: self._on_type_event("subscriber", topic),
            )
            return node.create_publisher(kind, topic, qos, event_callbacks=events)

        self.joint_pub = publisher(JointState, "joint_states", OUTPUT_QOS)
        self.tip_pub = publisher(WrenchStamped, "fingertip_wrench", OUTPUT_QOS)
        self.cuff_pubs = [
            publisher(WrenchStamped, f"cuff_wrench/{name}", OUTPUT_QOS)
            for name in mirror.loop_names
        ]
        self.residual_pub = publisher(Float64, "closure_residual", OUTPUT_QOS)
        self.torque_pub = publisher(Float64, "torque_error", OUTPUT_QOS)
        self.description_pub = publisher(String, "robot_description", DESCRIPTION_QOS)
        self.status_pub = publisher(String, "mirror_status", DESCRIPTION_QOS)
        self.description_pub.publish(String(data=urdf_xml))
        self._joint_cdr = _StampedCdr("", tuple(mirror.joint_names), len(mirror.joint_names))
        self._wrench_cdr = [
            _StampedCdr(frame, None) for frame in (self._tip_frame, *self._cuff_frames)
        ]
        self._output_pubs = (
            self.joint_pub,
            self.tip_pub,
            *self.cuff_pubs,
            self.residual_pub,
            self.torque_pub,
        )
        self._listened_cache: tuple[bool, ...] = ()
        self._listened_until = 0.0
        # The device subscription lives on a node that no executor spins: a dedicated thread
        # waits on it alone and takes every queued message (see _DeviceLoop).
        self.input_node = Node(
            f"{cfg.node_name}_input", namespace=cfg.namespace, context=node.context
        )
        device = self.config.device_topic
        self.subscription = self.input_node.create_subscription(
            JointState,
            device,
            # rclpy's hint omits the (msg, MessageInfo) form it dispatches on by signature
            self._on_device,  # type: ignore[arg-type]
            device_qos(self.config.device_reliability, self.config.device_depth),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=lambda event: self._on_qos_event("device", device, event),
                incompatible_type=lambda event: self._on_type_event("device", device),
            ),
        )
        self._admitted_stamp: tuple[int, int] | None = None
        self._admitted_source: int | None = None  # DDS source timestamp [ns]
        self._layout: _CrankLayout | None = None
        self.recorder: Any = None  # app.live.recorder.LiveRecorder, set before start()
        self._recorded: list[Any] = []  # this batch's accepted raw messages, for the recorder
        self._device_loop: _DeviceLoop | None = None
        self._status_timer = node.create_timer(cfg.status_period, self.publish_status)
        self._executor: SingleThreadedExecutor | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ callbacks
    def _on_qos_event(self, peer: str, topic: str, event: Any) -> None:
        """An incompatible-QoS event (rclpy event handler): log it, keep it for the status."""
        try:
            policy = qos_policy_name_from_kind(event.last_policy_kind)
        except Exception:
            policy = str(getattr(event, "last_policy_kind", "?"))
        total = int(getattr(event, "total_count", 0))
        if peer == "device":
            ours = self.config.device_reliability
            text = (
                f"a device publisher on {topic} offers QoS incompatible with this subscription "
                f"(policy {policy}; subscription {ours}): none of its messages arrive. "
                "Use device_reliability:=best_effort (the default, matches any device)"
            )
        else:
            text = (
                f"a subscriber of {self.node.get_namespace().rstrip('/')}/{topic} requests QoS "
                f"this output does not offer (policy {policy}): it receives nothing. Outputs "
                "are RELIABLE / VOLATILE; subscribe with those or weaker (best effort)"
            )
        with self._stats_lock:
            self.stats.qos_event_count += 1
            self.stats.qos_events.append(
                {"peer": peer, "topic": topic, "policy": policy, "total": total, "text": text}
            )
            del self.stats.qos_events[:-20]
        self.node.get_logger().error(f"incompatible QoS: {text}")

    def _on_type_event(self, peer: str, topic: str) -> None:
        text = f"a {peer} on {topic} uses another message type: nothing is exchanged with it"
        with self._stats_lock:
            self.stats.qos_event_count += 1
            self.stats.qos_events.append(
                {"peer": peer, "topic": topic, "policy": "TYPE", "total": 1, "text": text}
            )
            del self.stats.qos_events[:-20]
        self.node.get_logger().error(f"incompatible type: {text}")

    def _on_device(self, msg: Any, info: Any) -> None:
        """One device message (serialized or a ``JointState``): counted and validated (the
        twin runs in :meth:`_output`).

        The per-message path: a message with the device's usual layout is read with one
        precompiled struct call (:class:`_CrankLayout`) and validated inline
        (:meth:`Mirror.admit_crank`); the first message, and any other layout, takes the
        general parser (and teaches the fast path the layout once it is accepted).
        """
        try:
            sequence = self._count_transport(info)
            layout = self._layout
            if layout is not None and type(msg) is bytes:
                crank = layout.read(msg)
                if crank is not None:
                    sec, nanosec, angle, velocity, effort = crank
                    if self.mirror.admit_crank(
                        sec + nanosec * 1e-9, angle, velocity, effort, sequence
                    ):
                        if self.recorder is not None:
                            self._recorded.append(msg)
                        self._admitted_stamp = (sec, nanosec)
                        self._admitted_source = info.get("source_timestamp")
                        if self._output_period == 0.0:
                            self._output(time.perf_counter())
                    return
            raw = msg if isinstance(msg, bytes | bytearray | memoryview) else None
            if raw is not None:
                try:
                    sec, nanosec, names, positions, velocities, efforts = parse_joint_state(msg)
                except CdrError:
                    from rclpy.serialization import deserialize_message

                    msg = deserialize_message(bytes(msg), JointState)
            if not isinstance(msg, bytes | bytearray | memoryview):
                stamp = msg.header.stamp
                sec, nanosec = stamp.sec, stamp.nanosec
                names, positions = msg.name, msg.position
                velocities, efforts = msg.velocity, msg.effort
            admitted = self.mirror.admit_joint_state(
                sec + nanosec * 1e-9,
                names,
                positions,
                velocities,
                efforts,
                self._crank,
                sequence,
            )
            if admitted:
                if self.recorder is not None:
                    self._recorded.append(msg)
                self._admitted_stamp = (sec, nanosec)
                self._admitted_source = (
                    info.get("source_timestamp") if isinstance(info, dict) else None
                )
                if raw is not None:
                    with contextlib.suppress(CdrError):  # learn the device's layout
                        self._layout = _CrankLayout(bytes(raw), self._crank)
                if self._output_period == 0.0:
                    self._output(time.perf_counter())
        except Exception as error:  # the node must survive anything a message can cause
            with self._stats_lock:
                self.stats.internal_errors += 1
            self.node.get_logger().error(
                f"device message dropped: {error!r}", throttle_duration_sec=1.0
            )

    def _output_due(self, now: float) -> tuple[float, bool]:
        """Seconds until the next output deadline (negative when overdue), and whether an
        accepted sample waits for its outputs."""
        return self._next_output - now, self._admitted_stamp is not None

    def _output(self, received: float) -> None:
        """Evaluate the newest accepted sample and publish its outputs."""
        admitted, self._admitted_stamp = self._admitted_stamp, None
        if admitted is None:
            return
        try:
            state = self.mirror.evaluate_latest()
            if state is None:
                return
            self._publish(state, TimeMsg(sec=admitted[0], nanosec=admitted[1]))
            done = time.perf_counter()
            if self._output_period:
                # the next deadline on the same grid; after a silence a new grid from now
                upcoming = self._next_output + self._output_period
                self._next_output = upcoming if upcoming > done else done + self._output_period
            with self._stats_lock:
                self.stats.published += 1
                self.stats.processing.append(done - received)
                now = time.time()
                self.stats.lag.append(now - state.stamp)
                if self._admitted_source:
                    self.stats.pipeline.append(now - self._admitted_source * 1e-9)
        except Exception as error:
            with self._stats_lock:
                self.stats.internal_errors += 1
            self.node.get_logger().error(
                f"outputs not published: {error!r}", throttle_duration_sec=1.0
            )

    def _batch_done(self, taken: int) -> None:
        """Bookkeeping after a wake-up's messages were taken (and the recorder's hand-over)."""
        if self._recorded:  # one hand-over per batch; submit never blocks
            self.recorder.submit(self._recorded)
            self._recorded = []
        with self._stats_lock:
            self.stats.batches += 1
            if taken > self.stats.max_batch:
                self.stats.max_batch = taken

    def _count_transport(self, info: Any) -> int | None:
        with self._stats_lock:
            self.stats.messages += 1
            if self.stats.messages == 1:
                self._cpu_first = time.process_time()
            if not isinstance(info, dict):
                return None
            source = info.get("source_timestamp")
            arrival = info.get("received_timestamp")
            if source and arrival:
                self.stats.transport.append((arrival - source) * 1e-9)
            seq = info.get("publication_sequence_number")
            if not isinstance(seq, int) or seq <= 0 or seq >= 2**63:
                return None  # the RMW does not report sequence numbers
            last = self._last_sequence
            self._last_sequence = seq
            lost = seq - last - 1 if last is not None and seq > last + 1 else 0
            if lost:
                self.stats.sequence_drops += lost
        if lost:
            self.mirror.count_dropped(
                lost, f"publisher sequence {last} → {seq}: device queue overflow or transport loss"
            )
        return seq

    def _listened(self) -> tuple[bool, ...]:
        """Which outputs have a matched subscription (re-checked every 0.1 s)."""
        now = time.monotonic()
        if now >= self._listened_until:
            self._listened_cache = tuple(
                pub.get_subscription_count() > 0 for pub in self._output_pubs
            )
            self._listened_until = now + _SUBSCRIBER_REFRESH
        return self._listened_cache

    def _publish(self, state: MirrorState, stamp: TimeMsg) -> None:
        # Outputs nobody subscribes to are not serialised (a reader that matches starts
        # getting them within 0.1 s). Every output is published pre-serialized (_StampedCdr:
        # fixed parts built once), so no message objects are made per output.
        joint_on, *wrench_on, residual_on, torque_on = self._listened()
        sec, nanosec = stamp.sec, stamp.nanosec
        if joint_on:
            positions = np.ascontiguousarray(state.joint_positions, dtype="<f8")
            velocities = np.ascontiguousarray(state.joint_velocities, dtype="<f8")
            self.joint_pub.publish(self._joint_cdr.joint_state(sec, nanosec, positions, velocities))
        for on, pub, cdr, force in zip(
            wrench_on,
            (self.tip_pub, *self.cuff_pubs),
            self._wrench_cdr,
            (state.fingertip_force_local, *state.cuff_forces_local),
            strict=False,
        ):
            if on:
                pub.publish(cdr.wrench(sec, nanosec, force))
        if residual_on:
            self.residual_pub.publish(float64_cdr(float(state.closure_residual)))
        if torque_on:
            self.torque_pub.publish(float64_cdr(float(state.torque_error)))

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """Mirror counters plus the bridge's own statistics (JSON-ready).

        ``bridge.cpu_ms_per_message`` is the process CPU time (all threads, DDS included)
        since the node was created, per device message; ``cpu_ms_per_message_active`` the
        same from the first device message to the last status tick that saw new ones
        (idle start-up and tail excluded): what one sample costs, whatever the machine's load.
        """
        with self._stats_lock:
            bridge = self.stats.summary()
        cpu = time.process_time() - self._cpu_start
        bridge["cpu_seconds"] = cpu
        bridge["cpu_ms_per_message"] = (
            cpu * 1e3 / bridge["messages"] if bridge["messages"] else None
        )
        # the same while messages flow: first message → the last status tick with new ones
        first, last = self._cpu_first, self._cpu_last
        bridge["cpu_ms_per_message_active"] = (
            (last[0] - first) * 1e3 / (last[1] - 1)
            if first is not None and last is not None and last[1] > 1
            else None
        )
        bridge["output_rate_hz"] = self.config.output_rate
        bridge["device_reliability"] = self.config.device_reliability
        out = {"mirror": self.mirror.counters().to_dict(), "bridge": bridge}
        if self.recorder is not None:
            out["recording"] = self.recorder.status()
        return out

    def _sample_cpu(self) -> None:
        """Note the process CPU time while messages flow (status timer; cheap there)."""
        messages = self.stats.messages
        if messages and (self._cpu_last is None or messages > self._cpu_last[1]):
            self._cpu_last = (time.process_time(), messages)

    def publish_status(self) -> None:
        """Publish :meth:`status` as JSON on ``mirror_status``."""
        self._sample_cpu()
        try:
            self.status_pub.publish(String(data=json.dumps(self.status(), allow_nan=False)))
        except Exception as error:
            self.node.get_logger().warning(f"status not published: {error!r}")

    # ------------------------------------------------------------------ lifecycle
    def start_device_loop(self) -> None:
        """Start taking device messages (the thread that runs the mirror)."""
        if self._device_loop is None:
            self._device_loop = _DeviceLoop(
                self.node.context,
                self.subscription,
                self._on_device,
                self._batch_done,
                self._output_due,
                self._output,
                self._output_period,
            )
            self._device_loop.start()

    def stop_device_loop(self, timeout: float = 5.0) -> None:
        """Stop taking device messages and wait for the thread [s]."""
        if self._device_loop is not None:
            self._device_loop.stop(timeout)
            self._device_loop = None

    @property
    def running(self) -> bool:
        """Whether the device thread is alive."""
        return self._device_loop is not None and self._device_loop.thread.is_alive()

    def start(self) -> None:
        """Run in background threads (device loop + an executor for the status timer and
        the parameter services), for embedding in a larger process."""
        if self._thread is not None:
            return
        self.start_device_loop()
        executor = SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        self._executor = executor

        def spin() -> None:
            with contextlib.suppress(ExternalShutdownException):
                executor.spin()

        self._thread = threading.Thread(target=spin, name="exotwin-mirror", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the threads (if started) and destroy the nodes.

        Args:
            timeout: How long to wait for each thread [s].
        """
        self.stop_device_loop(timeout)
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=timeout)
        if self._thread is not None:
            self._thread.join(timeout)
        self._executor = None
        self._thread = None
        self.input_node.destroy_node()
        self.node.destroy_node()


class _DeviceLoop:
    """Waits on the device subscription (and its QoS events) alone; takes every queued message.

    rclpy's Python executors rebuild their wait set for every wake-up (a few hundred µs of
    CPU); at a 1 kHz device rate that is a large share of a core. This loop keeps one wait
    set with the subscription, its QoS event handlers and a wake-up guard condition; after
    each wake it takes events and then messages until the queue is empty (one batch, worked
    off at the mirror's own speed). Every wait blocks — on a message, an event, the wake-up
    or the next output deadline — never a poll: a QoS event left untaken would keep the DDS
    wait set triggered (a busy loop).

    Output schedule (``batch_period`` > 0, the output period): no timer. After a batch the
    thread sleeps until the next output deadline (the messages arriving meanwhile queue up:
    one wake-up per output instead of one per message), takes that backlog (validated, not
    published), then waits for the next message: the input that crosses the deadline is
    published right after it is taken, so an output's sample is never older than the
    mirror's own processing (a timer would add up to one device period). When no message
    follows within ``grace`` (a device slower than expected, or silent) the newest accepted
    sample is published anyway. Two wake-ups per output.

    Args:
        context: rclpy context.
        subscription: The device subscription (serialized messages are taken).
        handler: ``handler(message, info)`` for each message taken.
        batch_done: ``batch_done(taken)`` after each wake-up that took messages.
        output_due: ``output_due(now)`` → (seconds to the next output deadline, negative
            when overdue; whether an accepted sample awaits output).
        output: ``output(received)`` evaluates and publishes the newest accepted sample
            (``received``: ``perf_counter`` time its batch was taken).
        batch_period: Output period [s] (0: the handler publishes every sample itself).
    """

    def __init__(
        self,
        context: Context,
        subscription: Any,
        handler: Any,
        batch_done: Any = None,
        output_due: Any = None,
        output: Any = None,
        batch_period: float = 0.0,
    ):
        self._batch_period = batch_period if output_due is not None and output else 0.0
        self.grace = min(0.5 * batch_period, 0.005)
        self.raw = True  # serialized messages: the handler parses them (parse_joint_state)
        self._context = context
        self._subscription = subscription
        self._handler = handler
        self._batch_done = batch_done
        self._output_due = output_due
        self._output = output
        self._events = list(getattr(subscription, "event_handlers", ()))
        self._wake = GuardCondition(None, None, context)
        self._stop = threading.Event()
        self.wakeups = 0
        self.thread = threading.Thread(target=self._run, name="exotwin-device", daemon=True)

    def start(self) -> None:
        """Start the thread."""
        self.thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to stop, wake it and wait for it [s]."""
        self._stop.set()
        with contextlib.suppress(Exception):
            self._wake.trigger()
        self.thread.join(timeout)
        with contextlib.suppress(Exception):
            self._wake.destroy()

    def _timeout_ns(self) -> int:
        """How long the next wait may block [ns]: until a message, or ``grace`` past an
        output deadline (then the newest accepted sample is published without a fresh one)."""
        if not self._batch_period:
            return _WAIT_TIMEOUT_NS
        due, pending = self._output_due(time.perf_counter())
        if not pending:
            return _WAIT_TIMEOUT_NS
        return max(1, min(_WAIT_TIMEOUT_NS, int((due + self.grace) * 1e9)))

    def _take_events(self, wait_set: Any) -> None:
        for event in self._events:
            if event.is_ready(wait_set):
                data = event.take_data()
                if data:
                    with contextlib.suppress(Exception):  # the callbacks log their own
                        event.callback(data)

    def _take_all(self, handle: Any, msg_type: Any) -> int:
        """Take and handle every queued message; return how many."""
        taken = 0
        take, handler, raw, stop = handle.take_message, self._handler, self.raw, self._stop
        while not stop.is_set():
            message = take(msg_type, raw)
            if message is None:
                break
            handler(*message)
            taken += 1
        if taken and self._batch_done is not None:
            self._batch_done(taken)
        return taken

    def _run(self) -> None:
        _name_os_thread("exotwin-device")
        context, handle = self._context, self._subscription.handle
        msg_type = self._subscription.msg_type
        wait_set = None
        events = self._events
        period, output_due, clock = self._batch_period, self._output_due, time.perf_counter
        while not self._stop.is_set() and context.ok():
            try:
                # the handles stay in use for the whole run (a destroy meanwhile waits for the
                # loop to leave), so a wake-up costs the wait set's refill only
                with contextlib.ExitStack() as stack:
                    context_handle = context.handle
                    if context_handle is None:  # not initialised or shut down: as not ok()
                        return
                    stack.enter_context(context_handle)
                    stack.enter_context(handle)
                    stack.enter_context(self._wake.handle)
                    for event in events:
                        stack.enter_context(event)
                    if wait_set is None:
                        wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, len(events), context_handle)
                    while not self._stop.is_set() and context.ok():
                        wait_set.clear_entities()
                        wait_set.add_subscription(handle)
                        wait_set.add_guard_condition(self._wake.handle)
                        for event in events:
                            event.add_to_wait_set(wait_set)
                        wait_set.wait(self._timeout_ns())
                        self.wakeups += 1
                        if events:
                            self._take_events(wait_set)
                        received = clock()
                        self._take_all(handle, msg_type)
                        if not period:
                            continue
                        due, pending = output_due(clock())
                        if pending and due <= 0.0:
                            # the input that crossed the deadline (or none within the grace)
                            self._output(received)
                            due, pending = output_due(clock())
                        if due > 0.0:
                            # sleep until the next deadline (blocking; stop() wakes it), then
                            # take the backlog that queued meanwhile: validated now; the next
                            # arrival is the one published
                            if self._stop.wait(due):
                                return
                            self._take_all(handle, msg_type)
            except InvalidHandle:
                return  # node destroyed
            except Exception:
                if not context.ok() or self._stop.is_set():
                    return
                time.sleep(0.01)  # anything else: keep going (the handler logs its own)


def run_bridge(mirror: Mirror, config: BridgeConfig, ros_args: list[str] | None = None) -> int:
    """Run the bridge in the foreground until Ctrl-C / SIGTERM / ROS shutdown.

    Args:
        mirror: The mirror to run.
        config: Bridge settings.
        ros_args: Extra command-line arguments for rclpy (e.g. ``["--ros-args", "-r",
            "__ns:=/left"]``).

    Returns:
        Process exit code (0).
    """
    # SIGTERM is taken from the very start: the bridge announces itself (latched
    # robot_description) while it is being built, and a supervisor may stop it at once.
    stop_requested = threading.Event()
    spinning = False

    def terminate(_signum: int, _frame: Any) -> None:
        stop_requested.set()
        if spinning:
            raise KeyboardInterrupt  # SIGTERM ends the run like Ctrl-C (counters still printed)

    previous = signal.signal(signal.SIGTERM, terminate)
    context = Context()
    rclpy.init(args=["exotwin-mirror", *(ros_args or [])], context=context)
    bridge = MirrorBridge(mirror, config, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(bridge.node)
    log = bridge.node.get_logger()
    cfg = bridge.config
    log.info(
        f"mirroring {cfg.device_topic} (crank joint {cfg.crank_joint!r}) into "
        f"{bridge.node.get_namespace()}/joint_states"
    )

    bridge.start_device_loop()
    try:
        spinning = True
        if not stop_requested.is_set():
            executor.spin()  # SIGINT: rclpy's handler shuts the context down
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        bridge.stop_device_loop()
        status = bridge.status()
        bridge.input_node.destroy_node()
        bridge.node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
        print(json.dumps(status, allow_nan=False), flush=True)
    return 0


# ---------------------------------------------------------------------------------------------
# Tools around the bridge: a device player (tests, benchmarks, demos) and an output listener.


def record_message(record: Any, stamp: TimeMsg | None = None) -> JointState:
    """A ``sensor_msgs/JointState`` from an :class:`app.live.replay.JointStateRecord`.

    Args:
        record: The record (stamp, names, positions, velocities, efforts).
        stamp: Override the header stamp (e.g. the wall clock when re-stamping).

    Returns:
        The message.
    """
    msg = JointState()
    msg.header.stamp = (
        stamp
        if stamp is not None
        else TimeMsg(sec=int(record.stamp_sec), nanosec=int(record.stamp_nanosec))
    )
    msg.name = list(record.names)
    msg.position = [float(x) for x in record.positions]
    msg.velocity = [float(x) for x in record.velocities]
    msg.effort = [float(x) for x in record.efforts]
    return msg


class Spinner:
    """Spin nodes in a background thread with their own executor.

    Args:
        nodes: Nodes to spin (all in one context).
    """

    def __init__(self, *nodes: Node):
        self.executor = SingleThreadedExecutor(context=nodes[0].context)
        for node in nodes:
            self.executor.add_node(node)
        self.thread = threading.Thread(target=self._spin, name="exotwin-spinner", daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException):
            self.executor.spin()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop spinning and wait for the thread [s]."""
        self.executor.shutdown(timeout_sec=timeout)
        self.thread.join(timeout)


class DevicePlayer:
    """Publishes device ``JointState`` messages paced by their stamps (a stand-in device).

    Args:
        node: The node that owns the publisher.
        topic: Device topic.
        reliability: Publisher reliability (``"reliable"`` or ``"best_effort"``).
        depth: Publisher history depth [messages].
    """

    def __init__(
        self,
        node: Node,
        topic: str = "/device/joint_states",
        reliability: str = "reliable",
        depth: int = 1000,
    ):
        self.node = node
        self.publisher = node.create_publisher(JointState, topic, device_qos(reliability, depth))
        self.publish_times: list[float] = []

    def wait_for_subscribers(self, count: int = 1, timeout: float = 10.0) -> bool:
        """Wait until ``count`` subscriptions matched [s]; return whether they did."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.publisher.get_subscription_count() >= count:
                return True
            time.sleep(0.01)
        return False

    def publish(self, msg: JointState) -> None:
        """Publish one message now (adversarial or hand-made messages)."""
        self.publisher.publish(msg)

    def play(self, records: Any, speed: float = 1.0) -> list[float]:
        """Publish records at the pace of their stamps (blocking).

        The first record goes out immediately (at its stamp, if that lies less than 10 s in
        the future and ``speed`` is 1); record k when the clock has advanced by
        ``(stamp_k − stamp_0) / speed``. The wall time of each publish (``time.time()``,
        seconds) is appended to :attr:`publish_times` and returned.

        Args:
            records: :class:`app.live.replay.JointStateRecord` sequence.
            speed: Playback speed factor (> 0).

        Returns:
            Publish wall times [s], one per record.
        """
        if speed <= 0:
            raise ValueError(f"playback speed {speed}; must be > 0")
        records = list(records)
        if not records:
            return []
        messages = [record_message(r) for r in records]
        stamp0 = records[0].stamp
        ahead = stamp0 - time.time()
        if speed == 1.0 and 0.0 < ahead < 10.0:
            time.sleep(ahead)  # stamps in the near future: publish each at its stamp
        start = time.perf_counter()
        wall_offset = time.time() - start
        times = []
        for record, msg in zip(records, messages, strict=True):
            due = start + (record.stamp - stamp0) / speed
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.publisher.publish(msg)
            times.append(time.perf_counter() + wall_offset)
        self.publish_times.extend(times)
        return times


@dataclass
class ReceivedJointState:
    """A full joint state as received by :class:`MirrorListener`.

    Attributes:
        arrival: Wall time of reception [s].
        stamp: Header stamp [s].
        names: Joint names.
        positions: Positions [rad].
        velocities: Velocities [rad/s].
    """

    arrival: float
    stamp: float
    names: tuple[str, ...]
    positions: tuple[float, ...]
    velocities: tuple[float, ...]


@dataclass
class ReceivedWrench:
    """A wrench as received by :class:`MirrorListener`.

    Attributes:
        arrival: Wall time of reception [s].
        stamp: Header stamp [s].
        frame_id: TF frame.
        force: Force (x, y, z) [N].
    """

    arrival: float
    stamp: float
    frame_id: str
    force: tuple[float, float, float]


class MirrorListener:
    """Subscribes to every output of a bridge (for tests, benchmarks and monitoring).

    Args:
        node: Node that owns the subscriptions.
        namespace: The bridge's namespace.
        loop_names: The loops whose cuff wrenches to follow.
        depth: Reliable KEEP_LAST depth of each subscription [messages] (deep, so that a
            busy listener does not lose samples).
    """

    def __init__(
        self, node: Node, namespace: str = "/exotwin", loop_names: Any = (), depth: int = 5000
    ):
        ns = namespace.rstrip("/")
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=depth,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        self.node = node
        self.lock = threading.Lock()
        self.joint_states: list[ReceivedJointState] = []
        self.fingertip: list[ReceivedWrench] = []
        self.cuffs: dict[str, list[ReceivedWrench]] = {name: [] for name in loop_names}
        self.residuals: list[float] = []
        self.torque_errors: list[float] = []
        self.descriptions: list[str] = []
        self.statuses: list[dict[str, Any]] = []
        node.create_subscription(JointState, f"{ns}/joint_states", self._on_joint, qos)
        node.create_subscription(
            WrenchStamped, f"{ns}/fingertip_wrench", self._wrench(self.fingertip), qos
        )
        for name, store in self.cuffs.items():
            node.create_subscription(
                WrenchStamped, f"{ns}/cuff_wrench/{name}", self._wrench(store), qos
            )
        node.create_subscription(
            Float64, f"{ns}/closure_residual", self._float(self.residuals), qos
        )
        node.create_subscription(
            Float64, f"{ns}/torque_error", self._float(self.torque_errors), qos
        )
        node.create_subscription(
            String, f"{ns}/robot_description", self._on_description, DESCRIPTION_QOS
        )
        node.create_subscription(String, f"{ns}/mirror_status", self._on_status, DESCRIPTION_QOS)

    def _on_joint(self, msg: JointState) -> None:
        arrival = time.time()
        item = ReceivedJointState(
            arrival,
            stamp_to_seconds(msg.header.stamp),
            tuple(msg.name),
            tuple(msg.position),
            tuple(msg.velocity),
        )
        with self.lock:
            self.joint_states.append(item)

    def _wrench(self, store: list[ReceivedWrench]) -> Any:
        def callback(msg: WrenchStamped) -> None:
            f = msg.wrench.force
            item = ReceivedWrench(
                time.time(),
                stamp_to_seconds(msg.header.stamp),
                msg.header.frame_id,
                (f.x, f.y, f.z),
            )
            with self.lock:
                store.append(item)

        return callback

    def _float(self, store: list[float]) -> Any:
        def callback(msg: Float64) -> None:
            with self.lock:
                store.append(msg.data)

        return callback

    def _on_description(self, msg: String) -> None:
        with self.lock:
            self.descriptions.append(msg.data)

    def _on_status(self, msg: String) -> None:
        with self.lock:
            self.statuses.append(json.loads(msg.data))

    def wait_for(self, count: int, timeout: float = 10.0) -> bool:
        """Wait until ``count`` joint states arrived [s]; return whether they did."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.joint_states) >= count:
                    return True
            time.sleep(0.01)
        return False
