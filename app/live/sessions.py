"""Live sessions in the service: one mirror source per server, read at display rate.

A *live session* is a :class:`app.live.mirror.Mirror` of one patient's fitted device (its own
``Mechanism`` / ``ReducedDynamics``: Pinocchio data are not shared with the planner) fed by
one *source* in a background thread:

* :class:`ReplaySource` — a recorded rosbag2 session played at real time (``speed`` × real
  time) through :meth:`~app.live.mirror.Mirror.feed_joint_state`, the live bridge's path, so a
  clinic can rehearse without the device;
* :class:`RosSource` — the ROS 2 bridge (:class:`app.live.ros_bridge.MirrorBridge`) on the device's
  ``sensor_msgs/JointState`` topic; needs the ``ros`` extra (:func:`ros_available`).

Readers (the server-sent-events feed, the 3D view) never queue device-rate states: they
take :meth:`LiveSession.latest` at their own display rate, so a slow reader only skips
states. :class:`LiveManager` enforces one session per server and stops it on shutdown.

Units: SI inside; :meth:`LiveSession.payload` speaks the API's units (deg, deg/s, N, N·m,
s, m for the closure residual, ms for latencies).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from app.live.mirror import Mirror, MirrorState
from app.live.replay import JointStateRecord

__all__ = [
    "DEG",
    "LiveBusy",
    "LiveError",
    "LiveManager",
    "LiveSession",
    "Overlay",
    "ReplaySource",
    "RosSource",
    "RosUnavailable",
    "ros_available",
]

DEG = 180.0 / math.pi
"""Degrees per radian."""

_LAG_WINDOW = 5000
"""Samples kept for the lag percentiles."""


class LiveError(RuntimeError):
    """A live session cannot be started or run."""


class LiveBusy(LiveError):
    """Another live session is running (one per server)."""


class RosUnavailable(LiveError):
    """The ``ros`` extra (rclpy + messages) cannot be imported in this Python."""


def ros_available(import_it: bool = False) -> tuple[bool, str | None]:
    """Whether the ROS bridge can run in this process.

    Args:
        import_it: Actually import :mod:`app.live.ros_bridge` (loads rclpy: do it off the event
            loop); otherwise only check that ``rclpy`` is installed.

    Returns:
        ``(available, reason)``; ``reason`` says why not (``None`` when available).
    """
    if importlib.util.find_spec("rclpy") is None:
        return False, "the ros extra is not installed (pip install -e '.[ros]'): no rclpy"
    if import_it:
        try:
            importlib.import_module("app.live.ros_bridge")
        except Exception as error:  # ImportError, OSError from missing shared libraries
            return False, f"the ROS bridge cannot be loaded: {error!r}"
    return True, None


def _pct(values: Sequence[float], p: float) -> float | None:
    return float(np.percentile(np.asarray(values), p)) if len(values) else None


@dataclass(frozen=True)
class Overlay:
    """The planned (simulated) trajectory drawn under the measured one (API units).

    Attributes:
        simulation_id: Stored simulation id.
        plan_id: Its plan.
        series: ``time_s`` [s], ``crank_angle_deg``, ``joint_angles_deg`` {joint: [deg]},
            ``fingertip_force_n`` [N], ``cuff_force_n`` {cuff: [N]}, ``motor_torque_nm``.
    """

    simulation_id: int
    plan_id: int
    series: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy."""
        return {"simulation_id": self.simulation_id, "plan_id": self.plan_id, **self.series}


class Source(Protocol):
    """What feeds a live session's mirror (see :class:`ReplaySource`, :class:`RosSource`)."""

    kind: str

    def start(self, mirror: Mirror) -> None: ...

    def stop(self, timeout: float = 5.0) -> None: ...

    @property
    def running(self) -> bool: ...

    def due(self) -> float | None: ...

    def info(self) -> dict[str, Any]: ...


class ReplaySource:
    """Plays recorded device messages at real time into the mirror (a background thread).

    Message ``k`` is fed when ``(stamp_k − stamp_0) / speed`` seconds have passed since the
    start; when the thread falls behind it feeds the overdue messages back to back (none is
    skipped: the mirror sees exactly what the live bridge would have).

    Args:
        records: Device messages in bag order.
        topic: Their topic (for display).
        speed: Playback speed (1 = real time).
        crank_joint: Crank name in the messages (default: the mechanism's independent joint).
        cleanup: A folder removed when the source stops (the uploaded bag).
    """

    kind = "replay"

    def __init__(
        self,
        records: Sequence[JointStateRecord],
        topic: str,
        speed: float = 1.0,
        crank_joint: str | None = None,
        cleanup: Path | None = None,
    ) -> None:
        if not records:
            raise LiveError("no device messages to replay")
        self.records = list(records)
        self.topic = topic
        self.speed = float(speed)
        #: ``(bag path, name)`` to keep as a session record (``record=true``), and what
        #: was kept (set when the session is built; see ``app.api.routes.mirror``).
        self.record_bag: tuple[Path, str] | None = None
        self.kept: dict[str, Any] | None = None
        self.crank_joint = crank_joint
        self.cleanup = cleanup
        ns = np.array([r.stamp_sec * 1_000_000_000 + r.stamp_nanosec for r in self.records])
        self._offsets = (ns - ns.min()) * 1e-9 / self.speed  # wall seconds after start
        self.duration_s = float((ns.max() - ns.min()) * 1e-9)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = 0.0
        self._due: float | None = None
        self.fed = 0
        self.finished = False
        self.behind: deque[float] = deque(maxlen=_LAG_WINDOW)

    def start(self, mirror: Mirror) -> None:
        """Start playing into ``mirror``."""
        self._started = time.perf_counter()
        self._thread = threading.Thread(
            target=self._run, args=(mirror,), name="exotwin-live-replay", daemon=True
        )
        self._thread.start()

    def _run(self, mirror: Mirror) -> None:
        offsets, records = self._offsets, self.records
        try:
            for k, rec in enumerate(records):
                due = self._started + float(offsets[k])
                wait = due - time.perf_counter()
                if wait > 0 and self._stop.wait(wait):
                    return
                if self._stop.is_set():
                    return
                self._due = due
                mirror.feed_joint_state(
                    rec.stamp,
                    rec.names,
                    rec.positions,
                    rec.velocities,
                    rec.efforts,
                    self.crank_joint,
                )
                self.fed = k + 1
                self.behind.append(time.perf_counter() - due)
            self.finished = True
        finally:
            if self.cleanup is not None:
                shutil.rmtree(self.cleanup, ignore_errors=True)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop playing and wait for the thread [s]; remove the uploaded bag."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self.cleanup is not None:
            shutil.rmtree(self.cleanup, ignore_errors=True)

    @property
    def running(self) -> bool:
        """Whether the playback thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def due(self) -> float | None:
        """``perf_counter`` time at which the message being fed was due [s]."""
        return self._due

    def info(self) -> dict[str, Any]:
        """Progress and timing (ms: how far behind real time each message was fed)."""
        behind = list(self.behind)
        p50, p95 = _pct(behind, 50), _pct(behind, 95)
        return {
            "topic": self.topic,
            "speed": self.speed,
            "messages": len(self.records),
            "fed": self.fed,
            "finished": self.finished,
            "duration_s": self.duration_s,
            "elapsed_s": time.perf_counter() - self._started if self._started else 0.0,
            "behind_ms_p50": None if p50 is None else p50 * 1e3,
            "behind_ms_p95": None if p95 is None else p95 * 1e3,
        }


class RosSource:
    """The ROS 2 bridge as a live source (its own rclpy context, background threads).

    Args:
        device_topic: The device's ``sensor_msgs/JointState`` topic.
        crank_joint: Crank name in the device's message (default: the independent joint).
        reliability: ``"best_effort"`` or ``"reliable"`` device subscription.
        namespace: Namespace of the bridge's outputs (``joint_states``, wrenches, …).
        domain_id: ROS domain (default: ``ROS_DOMAIN_ID`` / 0).
        recorder: A :class:`app.live.recorder.LiveRecorder` that receives the accepted
            device messages (``None``: the session is not recorded); closed on :meth:`stop`,
            its summary then in :attr:`recording` (an empty file is removed).
    """

    kind = "ros"

    def __init__(
        self,
        device_topic: str = "/device/joint_states",
        crank_joint: str | None = None,
        reliability: str = "best_effort",
        namespace: str = "/exotwin",
        domain_id: int | None = None,
        recorder: Any = None,
    ) -> None:
        self.device_topic = device_topic
        self.recorder = recorder
        self.recording: Any = None  # the recorder's RecordingSummary once stopped
        self.recording_error: str | None = None
        self.crank_joint = crank_joint
        self.reliability = reliability
        self.namespace = namespace
        self.domain_id = domain_id
        self._bridge: Any = None
        self._context: Any = None
        self._info_cache: tuple[float, dict[str, Any]] | None = None

    def start(self, mirror: Mirror) -> None:
        """Create the rclpy context and the bridge node, start its threads.

        Raises:
            RosUnavailable: rclpy or the message packages cannot be imported.
        """
        ok, reason = ros_available(import_it=True)
        if not ok:
            raise RosUnavailable(reason or "ROS unavailable")
        import rclpy
        from rclpy.context import Context

        from app.live.ros_bridge import BridgeConfig, MirrorBridge

        context = Context()
        kwargs: dict[str, Any] = {"args": ["exotwin-serve"], "context": context}
        if self.domain_id is not None:
            kwargs["domain_id"] = self.domain_id
        rclpy.init(**kwargs)
        try:
            bridge = MirrorBridge(
                mirror,
                BridgeConfig(
                    device_topic=self.device_topic,
                    crank_joint=self.crank_joint,
                    device_reliability=self.reliability,
                    namespace=self.namespace,
                ),
                context=context,
            )
            bridge.recorder = self.recorder
            bridge.start()
        except Exception:
            rclpy.shutdown(context=context)
            raise
        self._context, self._bridge = context, bridge

    def stop(self, timeout: float = 5.0) -> None:
        """Close the bridge (threads joined, nodes destroyed) and shut its context down."""
        bridge, context = self._bridge, self._context
        self._bridge = self._context = None
        if bridge is not None:
            bridge.close(timeout)
        if context is not None and context.ok():
            import rclpy

            rclpy.shutdown(context=context)
        self._info_cache = None
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            try:
                summary = recorder.close()
            except OSError as error:  # the session stands; the stop answer says why
                self.recording_error = str(error)
            else:
                if summary.messages == 0:
                    summary.path.unlink(missing_ok=True)
                self.recording = summary

    @property
    def running(self) -> bool:
        """Whether the bridge's device thread is alive."""
        return self._bridge is not None and bool(self._bridge.running)

    def due(self) -> float | None:
        """Unknown for a live device (its stamps are on the device clock)."""
        return None

    def info(self) -> dict[str, Any]:
        """Topic settings and the bridge's own statistics (lag, processing, drops; ms).

        The statistics are recomputed at most every 0.5 s (percentiles over windows of up
        to 100 000 samples), however many readers ask.
        """
        now = time.monotonic()
        cached = self._info_cache
        if cached is not None and now - cached[0] < 0.5:
            return cached[1]
        out: dict[str, Any] = {
            "device_topic": self.device_topic,
            "namespace": self.namespace,
            "reliability": self.reliability,
        }
        bridge = self._bridge
        if bridge is not None:
            status = bridge.status()
            out["bridge"] = status["bridge"]
            if "recording" in status:
                out["recording"] = status["recording"]
            self._info_cache = (now, out)
        elif self.recording is not None:
            out["recording"] = self.recording.to_dict()
        if self.recording_error:
            out["recording_error"] = self.recording_error
        return out


@dataclass
class LiveSession:
    """One patient's mirror and its source.

    Attributes:
        id: Session number (per server, from 1).
        patient_id: Patient id.
        patient_version: Patient version whose fitted device is mirrored.
        label: Caption (patient code, source).
        mirror: The session's own mirror.
        source: What feeds it.
        overlay: Planned trajectory to draw under the measured one (or ``None``).
        cuff_labels: Label per loop (the phalanx the cuff presses on).
        human_joints: The finger's joints (MCP, PIP, DIP names).
        started_at: Wall-clock start [s since the epoch].
        stopped: Whether :meth:`stop` ran.
        on_stop: Called once with the session after its source stopped (e.g. to make the
            session record of its recording); what it returns is kept in :attr:`record`.
        record: What ``on_stop`` returned (``{"recorded": False, "reason": …}`` if it raised).
    """

    id: int
    patient_id: str
    patient_version: int
    label: str
    mirror: Mirror
    source: Any
    overlay: Overlay | None
    cuff_labels: list[str]
    human_joints: tuple[str, ...]
    started_at: float = field(default_factory=time.time)
    stopped: bool = False
    on_stop: Callable[[LiveSession], dict[str, Any] | None] | None = None
    record: dict[str, Any] | None = None
    _latest: tuple[MirrorState, float, float | None] | None = None
    _first_stamp: float | None = None
    _unsubscribe: Callable[[], None] | None = None

    def start(self) -> None:
        """Subscribe to the mirror and start the source."""
        self._unsubscribe = self.mirror.subscribe(self._on_state)
        try:
            self.source.start(self.mirror)
        except Exception:
            self._unsubscribe()
            raise

    def _on_state(self, state: MirrorState) -> None:
        # runs in the source's thread at the device rate: one tuple assignment, no queue
        if self._first_stamp is None:
            self._first_stamp = state.stamp
        self._latest = (state, time.perf_counter(), self.source.due())

    def latest(self) -> tuple[MirrorState, float, float | None] | None:
        """``(state, accepted_at, due_at)`` of the newest accepted sample (perf_counter s)."""
        return self._latest

    @property
    def running(self) -> bool:
        """Whether the source is still feeding."""
        return not self.stopped and self.source.running

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the source and unsubscribe (idempotent); then :attr:`on_stop`, once."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self.source.stop(timeout)
        first = not self.stopped
        self.stopped = True
        if first and self.on_stop is not None:
            try:
                self.record = self.on_stop(self)
            except Exception as error:  # the stop itself must succeed
                self.record = {
                    "recorded": False,
                    "reason": f"{type(error).__name__}: {error}"[:500],
                }

    def info(self) -> dict[str, Any]:
        """Session description, mirror counters (rejections by reason) and source timing."""
        return {
            "id": self.id,
            "kind": self.source.kind,
            "patient_id": self.patient_id,
            "patient_version": self.patient_version,
            "label": self.label,
            "running": self.running,
            "stopped": self.stopped,
            "started_at": self.started_at,
            "simulation_id": self.overlay.simulation_id if self.overlay else None,
            "joints": list(self.mirror.joint_names),
            "human_joints": list(self.human_joints),
            "cuff_labels": list(self.cuff_labels),
            "counters": self.mirror.counters().to_dict(),
            "source": self.source.info(),
            "record": self.record,
        }

    def payload(self, state: MirrorState, accepted_at: float, due_at: float | None) -> dict:
        """One state for the feed, in API units.

        Returns:
            ``seq`` (accepted samples so far), ``t_s`` (from the first accepted sample),
            ``stamp_s``, crank angle [deg], velocity [deg/s], motor torque and torque error
            [N·m], ``joints_deg`` (every joint of the closed chain), ``fingertip_force_n``
            (world axes, [x, y, z]) and its norm, ``cuff_force_n`` {cuff: norm [N]},
            ``closure_residual_m``, ``age_ms`` (accepted → sent) and, for a replay,
            ``behind_ms`` (due → accepted).
        """
        now = time.perf_counter()
        tip = state.fingertip_force
        err = state.torque_error
        positions = state.joint_positions
        return {
            "session": self.id,
            "seq": self.mirror.counters().accepted,
            "t_s": state.stamp - (self._first_stamp or state.stamp),
            "stamp_s": state.stamp,
            "crank_angle_deg": state.crank_angle * DEG,
            "crank_velocity_deg_s": state.crank_velocity * DEG,
            "motor_torque_nm": state.motor_torque,
            "torque_error_nm": float(err) if math.isfinite(err) else None,
            "joints_deg": {
                name: float(positions[i]) * DEG for i, name in enumerate(state.joint_names)
            },
            "fingertip_force_n": [float(x) for x in tip],
            "fingertip_force_norm_n": float(np.linalg.norm(tip)),
            "cuff_force_n": {
                label: float(np.linalg.norm(force))
                for label, force in zip(self.cuff_labels, state.cuff_forces, strict=False)
            },
            "closure_residual_m": state.closure_residual,
            "age_ms": (now - accepted_at) * 1e3,
            "behind_ms": None if due_at is None else (accepted_at - due_at) * 1e3,
        }


class LiveManager:
    """At most one live session per server; the 3D view follows it.

    Args:
        viewer: The app's :class:`app.viewer.Viewer` (or ``None``).
    """

    def __init__(self, viewer: Any = None) -> None:
        self.viewer = viewer
        self._lock = threading.Lock()
        self._session: LiveSession | None = None
        self._starting = False
        self._next_id = 1
        self.closed = False

    def current(self) -> LiveSession | None:
        """The current (running or finished, not yet stopped) session."""
        return self._session

    def reserve(self) -> int:
        """Claim the server's live slot before the (slow) mirror is built.

        A finished session (its source ended) is stopped and replaced.

        Returns:
            The id the new session will carry.

        Raises:
            LiveBusy: A session is running or being started.
        """
        with self._lock:
            if self.closed:
                raise LiveError("the server is shutting down")
            current = self._session
            if self._starting or (current is not None and current.running):
                what = (
                    "being started"
                    if self._starting or current is None
                    else f"running (session {current.id})"
                )
                raise LiveBusy(f"a live session is {what}; stop it first (POST .../stop)")
            self._starting = True
            self._session = None
            session_id = self._next_id
            self._next_id += 1
        if current is not None:
            current.stop()
        return session_id

    def release(self) -> None:
        """Give the slot back after a failed start."""
        with self._lock:
            self._starting = False

    def activate(self, session: LiveSession) -> None:
        """Start ``session`` in the reserved slot and show it in the 3D view.

        Raises:
            Exception: Whatever the source raised (the slot is released).
        """
        try:
            session.start()
        except Exception:
            self.release()
            raise
        with self._lock:
            self._session = session
            self._starting = False
        if self.viewer is not None and getattr(self.viewer, "running", False):
            from app.viewer import LiveFeed

            mech = session.mirror.mech

            def latest() -> tuple[float, np.ndarray, np.ndarray] | None:
                entry = session.latest()
                if entry is None:
                    return None
                state = entry[0]
                return state.stamp, state.q, state.fingertip_force

            self.viewer.show_live(
                LiveFeed(
                    label=session.label,
                    model=mech.model,
                    human_joints=tuple(mech.human_joints),
                    fingertip_frame=mech.contact_frame,
                    latest=latest,
                )
            )

    def stop(self) -> dict[str, Any] | None:
        """Stop the current session (if any) and leave live mode in the 3D view.

        Returns:
            The stopped session's final :meth:`LiveSession.info`, or ``None``.
        """
        with self._lock:
            session, self._session = self._session, None
        if self.viewer is not None and hasattr(self.viewer, "clear_live"):
            self.viewer.clear_live()
        if session is None:
            return None
        session.stop()
        return session.info()

    def begin_shutdown(self) -> None:
        """Refuse new sessions and end the feeds (they watch :attr:`closed`); the session
        itself is stopped by :meth:`close`."""
        self.closed = True

    def close(self) -> None:
        """Stop everything (app shutdown); later starts are refused."""
        self.closed = True
        self.stop()
