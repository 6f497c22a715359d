"""Live mirror core: device samples in, the whole closed chain and its forces out.

The exoskeleton reports only its crank: angle θ [rad], velocity θ̇ [rad/s] and the commanded
motor torque τ [N·m]. For every such sample the mirror

1. validates it (finite, inside the mechanism's reachable crank range and the plausibility
   limits, consistent with the device clock and with the previous accepted sample) and
   rejects bad ones with a counted :class:`RejectReason` — a rejected sample never reaches
   the twin — and a rate-limited log line;
2. closes the chain warm-started on the previous accepted pose (``mech.close(θ,
   q_guess=last_q)``; with :class:`twin.ReducedDynamics` the same solve runs once, compiled,
   inside ``dyn.theta_terms_continued(θ, last_q)``: the second-order predictor from the
   previous output's solution, else ``dyn.theta_terms(θ, q_guess=last_q)``);
3. evaluates the reduced dynamics at (θ, θ̇, τ) (``dyn.evaluate``; with
   :class:`twin.ReducedDynamics` ``dyn.outputs_continued``: the same numbers from those
   θ-terms without a ``State``, the multipliers and frame rotations from one compiled
   call): fingertip force, one force per loop closure (the cuff forces, from the loop
   multipliers λ) and the closure residual;
4. estimates θ̈ from consecutive velocities (backward difference) and compares the torque the
   twin needs for that measured acceleration with the commanded motor torque.

It keeps counters and the latest :class:`MirrorState` for the app's live feed
(:meth:`Mirror.latest`, :meth:`Mirror.subscribe`). This module is pure Python: the ROS 2
side lives in :mod:`app.live.ros_bridge`, the rosbag2 side in :mod:`app.live.replay`; both feed
the mirror
through :meth:`Mirror.feed_joint_state`, so live and replayed sessions share one code path.

Time handling (what a real device needs): the order check is anchored to the last accepted
sample, and that anchor only moves by consensus. A sample that breaks continuity with it — a
stamp more than ``max_clock_jump`` ahead (a future stamp), more than ``clock_step`` behind (a
clock reset), or a crank jump the reported velocity and the linkage's speed limit cannot
explain (a spike) — is rejected with its own reason and held as a candidate; when
``resync_after`` consecutive candidates agree with each other (increasing stamps, no spike
between them) the device clock (or the crank) really moved: the mirror re-anchors on them,
counts a ``resyncs`` and logs one line. When the next sample agrees with the old anchor
instead, the candidates were one-off faults: one log line says what was ignored. Duplicates
are found by stamp equality and by the publisher's message sequence number, never by
spacing (a device that publishes late and catches up sends clean samples microseconds
apart).

Cost: :meth:`Mirror.feed` validates and evaluates every sample (replay, tests). The live
bridge separates the two — :meth:`Mirror.admit_joint_state` validates (a few µs) and
:meth:`Mirror.evaluate_latest` runs the twin on the newest admitted sample at the output
rate — so the device rate and the output rate are independent.

Units: SI throughout (s, rad, rad/s, rad/s², N·m, N, m).
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from twin import ClosureFailed, TwinError

if TYPE_CHECKING:
    from twin import Mechanism, ReducedDynamics

__all__ = [
    "DeviceSample",
    "Mirror",
    "MirrorConfig",
    "MirrorCounters",
    "MirrorState",
    "RejectReason",
    "SampleError",
    "sample_from_joint_state",
]


class RejectReason(StrEnum):
    """Why a device sample was not fed to the twin (the counter keys)."""

    MALFORMED = "malformed"
    """The message's arrays are inconsistent (lengths, types, duplicate or too many names)."""
    MISSING_JOINT = "missing_joint"
    """The crank joint is not among the message's joint names."""
    MISSING_FIELD = "missing_field"
    """The crank has no velocity or no effort (motor torque) entry."""
    MISSING_STAMP = "missing_stamp"
    """The header stamp is zero (never set by the device)."""
    NON_FINITE = "non_finite"
    """NaN or ±inf in the stamp, angle, velocity or torque."""
    OUT_OF_RANGE = "out_of_range"
    """Angle outside the reachable crank range, or velocity/torque beyond the limits."""
    OUT_OF_ORDER = "out_of_order"
    """Stamp earlier than the last accepted sample (late delivery, or a clock reset that is
    not yet confirmed)."""
    FUTURE_STAMP = "future_stamp"
    """Stamp more than ``MirrorConfig.max_clock_jump`` ahead of the last accepted sample."""
    DUPLICATE_STAMP = "duplicate_stamp"
    """Stamp equal to the last accepted sample."""
    DUPLICATE_MESSAGE = "duplicate_message"
    """Same publisher sequence number as the last accepted message (delivered twice)."""
    SPIKE = "spike"
    """Crank jump that neither the reported velocity nor the linkage's speed limit explains."""
    CLOSURE_FAILED = "closure_failed"
    """The twin could not close the chain at this angle (``twin.ClosureFailed``)."""
    TWIN_ERROR = "twin_error"
    """Any other error of the twin while evaluating the sample."""


class SampleError(ValueError):
    """A device sample failed validation.

    Attributes:
        reason: The counted reason.
        detail: Human-readable detail (values and allowed ranges).
    """

    def __init__(self, reason: RejectReason, detail: str):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason.value}: {detail}")


@dataclass(frozen=True)
class DeviceSample:
    """One crank measurement of the device.

    Attributes:
        stamp: Measurement time [s] (the device's clock, e.g. the ROS header stamp).
        crank_angle: Crank angle θ [rad].
        crank_velocity: Crank velocity θ̇ [rad/s].
        motor_torque: Commanded motor torque τ [N·m].
    """

    stamp: float
    crank_angle: float
    crank_velocity: float
    motor_torque: float


@dataclass(frozen=True)
class MirrorConfig:
    """Validation limits of the mirror.

    Attributes:
        angle_margin: Tolerance beyond ``mech.reachable_range()`` [rad] before an angle is
            rejected as out of range.
        max_velocity: Plausibility limit |θ̇| [rad/s].
        max_torque: Plausibility limit |τ| [N·m].
        max_gap: Stamp spacing [s] above which a gap is counted; the acceleration estimate
            restarts after a gap (the sample itself is accepted).
        max_joints: Largest accepted number of joint names in one message.
        max_clock_jump: Largest forward stamp step [s] accepted at once (a longer pause of
            the device is accepted after ``resync_after`` agreeing samples).
        clock_step: Backward stamp step [s] beyond which a sample may start a clock reset
            (smaller steps are late deliveries: rejected, never re-anchored on).
        resync_after: Consecutive mutually consistent samples that move the anchor.
        spike_tolerance: Largest |Δθ − ½(θ̇₀ + θ̇₁)·Δt| [rad] between consecutive samples
            closer than ``max_gap`` (not checked when both report θ̇ = 0: a device without a
            velocity sensor), and the slack on the linkage's speed limit.
        speed_limit: Largest crank speed [rad/s] a jump may imply (default: the URDF's
            crank velocity limit, else ``max_velocity``).
        log_interval: Shortest time [s] between two log lines of one kind (the lines in
            between are counted and summarised in the next one).
        report_gap: Stamp gaps at least this long [s] are also logged (the device was
            silent; shorter gaps are only counted).
    """

    angle_margin: float = 1e-6
    max_velocity: float = 50.0
    max_torque: float = 10.0
    max_gap: float = 0.02
    max_joints: int = 256
    max_clock_jump: float = 5.0
    clock_step: float = 0.25
    resync_after: int = 3
    spike_tolerance: float = 0.05
    speed_limit: float | None = None
    log_interval: float = 5.0
    report_gap: float = 0.5


@dataclass(frozen=True)
class MirrorState:
    """The twin's reconstruction of one accepted device sample.

    Forces are the twin's (``State.fingertip_force`` / ``State.cuff_forces``), expressed in
    world-aligned axes (the URDF root link's axes) at the frame's origin; the ``*_local``
    variants are the same vectors in the frame's own axes (what ROS ``WrenchStamped``
    messages with that ``frame_id`` carry).

    Attributes:
        stamp: Measurement time of the sample [s].
        crank_angle: θ [rad].
        crank_velocity: θ̇ [rad/s].
        motor_torque: Commanded τ [N·m].
        crank_acceleration: Measured θ̈ estimate [rad/s²] (backward difference of the
            velocities), NaN on the first sample and after a gap.
        model_acceleration: θ̈ the twin predicts under the commanded torque [rad/s²].
        predicted_torque: Motor torque the twin needs for the measured acceleration [N·m]
            (NaN when ``crank_acceleration`` is NaN).
        torque_error: ``predicted_torque - motor_torque`` [N·m] (NaN likewise).
        effective_inertia: I_eff(θ) = Bᵀ M B [kg·m²].
        joint_names: Every joint of the model, in q order (passive loop joints included).
        joint_positions: Joint angles [rad], same order.
        joint_velocities: Joint velocities B(q)·θ̇ [rad/s], same order.
        q: Pinocchio configuration vector.
        fingertip_frame: Contact frame name (``None`` if the spec has none).
        fingertip_force: Fingertip force, world-aligned [N], shape (3,).
        fingertip_force_local: Same force in the contact frame's axes [N], shape (3,).
        loop_names: Loop names from the closure spec.
        cuff_frames: ``frame_b`` of each loop (the patient side).
        cuff_forces: Loop-closure forces, world-aligned [N], shape (n_loops, 3).
        cuff_forces_local: Same forces in each ``frame_b``'s axes [N], shape (n_loops, 3).
        closure_residual: Largest loop gap of ``q`` [m].
        gap_before: Whether a stamp gap preceded this sample.
        compute_time: Wall time spent validating and evaluating the sample [s].
    """

    stamp: float
    crank_angle: float
    crank_velocity: float
    motor_torque: float
    crank_acceleration: float
    model_acceleration: float
    predicted_torque: float
    torque_error: float
    effective_inertia: float
    joint_names: tuple[str, ...]
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    q: np.ndarray
    fingertip_frame: str | None
    fingertip_force: np.ndarray
    fingertip_force_local: np.ndarray
    loop_names: tuple[str, ...]
    cuff_frames: tuple[str, ...]
    cuff_forces: np.ndarray
    cuff_forces_local: np.ndarray
    closure_residual: float
    gap_before: bool
    compute_time: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary for a live feed (angles in rad, forces in N, SI throughout).

        Returns:
            Plain dict with floats and lists only; NaN becomes ``None``.
        """

        def num(value: float) -> float | None:
            return float(value) if math.isfinite(value) else None

        return {
            "stamp": self.stamp,
            "crank_angle": self.crank_angle,
            "crank_velocity": self.crank_velocity,
            "crank_acceleration": num(self.crank_acceleration),
            "motor_torque": self.motor_torque,
            "predicted_torque": num(self.predicted_torque),
            "torque_error": num(self.torque_error),
            "joints": dict(zip(self.joint_names, map(float, self.joint_positions), strict=True)),
            "fingertip_force": [float(x) for x in self.fingertip_force],
            "cuff_forces": {
                name: [float(x) for x in force]
                for name, force in zip(self.loop_names, self.cuff_forces, strict=True)
            },
            "closure_residual": self.closure_residual,
        }


@dataclass
class MirrorCounters:
    """Counts since the mirror was created (or :meth:`Mirror.reset`).

    Attributes:
        received: Samples or messages offered to the mirror.
        accepted: Samples fed to the twin.
        rejected: Rejections by :class:`RejectReason` value.
        gaps: Accepted samples preceded by a stamp gap longer than ``max_gap``.
        callback_errors: Exceptions raised by subscriber callbacks (caught).
        resyncs: Times the anchor moved to a new device clock (or crank position) after
            ``resync_after`` agreeing samples (a clock reset, a long pause, a re-zeroed
            encoder).
        dropped: Messages lost before the mirror saw them (queue overflow, oldest first;
            counted by the bridge from the publisher's sequence numbers).
    """

    received: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    gaps: int = 0
    callback_errors: int = 0
    resyncs: int = 0
    dropped: int = 0

    @property
    def rejected_total(self) -> int:
        """Sum of all rejections."""
        return sum(self.rejected.values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy."""
        return {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
            "rejected_total": self.rejected_total,
            "gaps": self.gaps,
            "callback_errors": self.callback_errors,
            "resyncs": self.resyncs,
            "dropped": self.dropped,
        }


def _finite(value: float) -> bool:
    return math.isfinite(value)


def sample_from_joint_state(
    stamp: float,
    names: Sequence[str],
    positions: Sequence[float],
    velocities: Sequence[float],
    efforts: Sequence[float],
    crank_joint: str,
    max_joints: int = 256,
) -> DeviceSample:
    """Extract the crank sample from the fields of a ``sensor_msgs/JointState``.

    Args:
        stamp: Header stamp [s] (``sec + nanosec·1e-9``).
        names: Joint names of the message.
        positions: Positions [rad], one per name.
        velocities: Velocities [rad/s], one per name (or empty).
        efforts: Efforts [N·m], one per name (or empty).
        crank_joint: Name of the crank joint in the device's message.
        max_joints: Largest accepted number of names.

    Returns:
        The crank's :class:`DeviceSample`.

    Raises:
        SampleError: With reason ``malformed``, ``missing_joint``, ``missing_field``,
            ``missing_stamp`` or ``non_finite``.
    """
    try:
        n = len(names)
        if n > max_joints:
            raise SampleError(RejectReason.MALFORMED, f"{n} joint names (limit {max_joints})")
        if len(positions) != n:
            raise SampleError(
                RejectReason.MALFORMED, f"{len(positions)} positions for {n} joint names"
            )
        for label, array in (("velocities", velocities), ("efforts", efforts)):
            if len(array) not in (0, n):
                raise SampleError(
                    RejectReason.MALFORMED, f"{len(array)} {label} for {n} joint names"
                )
        name_list = list(names)
        if len(set(name_list)) != n:
            raise SampleError(RejectReason.MALFORMED, "duplicate joint names")
        try:
            index = name_list.index(crank_joint)
        except ValueError:
            shown = ", ".join(repr(x) for x in name_list[:8])
            raise SampleError(
                RejectReason.MISSING_JOINT, f"no joint {crank_joint!r} in [{shown}]"
            ) from None
        if len(velocities) == 0:
            raise SampleError(RejectReason.MISSING_FIELD, f"no velocity for {crank_joint!r}")
        if len(efforts) == 0:
            raise SampleError(
                RejectReason.MISSING_FIELD, f"no effort (motor torque) for {crank_joint!r}"
            )
        sample = DeviceSample(
            stamp=float(stamp),
            crank_angle=float(positions[index]),
            crank_velocity=float(velocities[index]),
            motor_torque=float(efforts[index]),
        )
    except SampleError:
        raise
    except (TypeError, ValueError, IndexError) as error:
        raise SampleError(RejectReason.MALFORMED, str(error)) from error
    if sample.stamp == 0.0:
        raise SampleError(RejectReason.MISSING_STAMP, "header stamp is 0")
    for label, value in (
        ("stamp", sample.stamp),
        ("crank angle", sample.crank_angle),
        ("crank velocity", sample.crank_velocity),
        ("motor torque", sample.motor_torque),
    ):
        if not _finite(value):
            raise SampleError(RejectReason.NON_FINITE, f"{label} is {value}")
    return sample


def _loops(mech: Mechanism) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Loop names and their ``frame_b`` from the mechanism's closure spec."""
    spec = getattr(mech, "spec", None)
    loops = getattr(spec, "loops", ())
    return tuple(loop.name for loop in loops), tuple(loop.frame_b for loop in loops)


_MAX_WARM_STEP = 0.1
"""Largest crank step [rad] over which the previous pose is used as the closure's start."""

StateCallback = Callable[[MirrorState], None]
RejectCallback = Callable[[SampleError], None]


LogSink = Callable[[str], None]
_Pending = tuple[float, float, float, float, float | None, float | None, bool, float]
"""An admitted sample not evaluated yet: (stamp [s], crank angle [rad], crank velocity
[rad/s], motor torque [N·m], previous stamp [s], previous velocity [rad/s], gap before it,
wall time it arrived [s]) — plain floats, so admitting a sample allocates no objects."""

_LOGGER = logging.getLogger(__name__)


class _RateLimitedLog:
    """One line per kind at most every ``interval`` seconds; the rest counted and summarised."""

    def __init__(self, sink: LogSink, interval: float):
        self.sink = sink
        self.interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.lines = 0

    def __call__(self, kind: str, text: str) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        self._last[kind] = now
        more = self._suppressed.pop(kind, 0)
        if more and last is not None:  # suppressed ones followed a logged one
            text += f" ({more} more of this kind in the last {now - last:.0f} s)"
        self.lines += 1
        with contextlib.suppress(Exception):  # a broken log sink must not stop the mirror
            self.sink(text)


@dataclass
class _Anchor:
    """The last accepted sample: what the next one must be consistent with."""

    stamp: float
    angle: float
    velocity: float
    sequence: int | None


class Mirror:
    """Validates device samples and runs the twin on the good ones.

    Thread-safe: feeding is serialised (one sample at a time) while other threads read
    :meth:`latest` / :meth:`counters`.
    Subscriber callbacks run in the feeding thread, after the state is stored; exceptions
    they raise are caught and counted (``callback_errors``). Give each mirror its own
    ``Mechanism`` and ``ReducedDynamics``: both keep Pinocchio data that must not be shared
    with another thread (e.g. a planning request running on the same fitted device).

    Args:
        mech: The (patient-fitted) mechanism.
        dyn: Its reduced dynamics (gravity, friction, passive torques, contact).
        config: Validation limits.
        log: Where rejections, re-anchoring and drops are reported, one line each
            (rate-limited per kind by ``config.log_interval``); default: the
            ``app.live.mirror`` logger at WARNING. The ROS bridge points it at its node's
            logger.
    """

    def __init__(
        self,
        mech: Mechanism,
        dyn: ReducedDynamics,
        config: MirrorConfig | None = None,
        log: LogSink | None = None,
    ):
        self.mech = mech
        self.dyn = dyn
        self.config = config or MirrorConfig()
        theta_min, theta_max = mech.reachable_range()
        self.reachable = (float(theta_min), float(theta_max))
        self.joint_names: tuple[str, ...] = tuple(mech.joint_names)
        self.loop_names, self.cuff_frames = _loops(mech)
        self.fingertip_frame: str | None = mech.contact_frame
        model = mech.model
        self._model = model
        self._data = model.createData()
        frames = [*self.cuff_frames]
        if self.fingertip_frame is not None:
            frames.append(self.fingertip_frame)
        self._frame_ids = {name: model.getFrameId(name) for name in frames}
        self._joint_slots = []
        for name in self.joint_names:
            joint = model.joints[model.getJointId(name)]
            self._joint_slots.append((joint.idx_q, joint.nq, joint.idx_v))
        self._joint_index = (
            (
                np.array([iq for iq, _, _ in self._joint_slots], dtype=int),
                np.array([iv for _, _, iv in self._joint_slots], dtype=int),
            )
            if all(nq == 1 for _, nq, _ in self._joint_slots)
            else None
        )
        self._tip_id = (
            None if self.fingertip_frame is None else self._frame_ids[self.fingertip_frame]
        )
        self._cuff_ids = [self._frame_ids[frame] for frame in self.cuff_frames]
        # the per-output fast path (_evaluate_fast): a twin.ReducedDynamics with single-
        # coordinate joints; any other dynamics object goes through theta_terms/evaluate
        outputs = getattr(dyn, "outputs_continued", None)
        self._outputs = (
            outputs
            if outputs is not None and hasattr(dyn, "theta_terms") and self._joint_index is not None
            else None
        )
        self._last_theta = math.nan
        self.speed_limit = self._speed_limit()
        cfg = self.config
        # the fast path's limits (admit_crank), precomputed once
        self._angle_bounds = (
            self.reachable[0] - cfg.angle_margin,
            self.reachable[1] + cfg.angle_margin,
        )
        self._fast_gap = min(cfg.max_gap, cfg.max_clock_jump)
        self.log = _RateLimitedLog(log or _LOGGER.warning, self.config.log_interval)
        self._lock = threading.Lock()
        self._feed_lock = threading.Lock()
        self._subscribers: list[tuple[StateCallback, RejectCallback | None]] = []
        self.reset()

    def _speed_limit(self) -> float:
        """The crank speed limit [rad/s] a jump between samples may imply."""
        if self.config.speed_limit is not None:
            return float(self.config.speed_limit)
        try:
            joint = self._model.joints[self._model.getJointId(self.mech.independent_joint)]
            urdf = float(self._model.velocityLimit[joint.idx_v])
        except Exception:
            urdf = math.nan
        if math.isfinite(urdf) and urdf > 0:
            return min(urdf, self.config.max_velocity)
        return self.config.max_velocity

    def set_log(self, log: LogSink) -> None:
        """Send the mirror's log lines to ``log`` (e.g. a ROS node's logger)."""
        self.log.sink = log

    # ------------------------------------------------------------------ bookkeeping
    def reset(self) -> None:
        """Forget the previous samples (warm start, stamps, counters, latest state)."""
        with self._feed_lock:
            with self._lock:
                self._counters = MirrorCounters()
                self._latest: MirrorState | None = None
                self._last_q: np.ndarray | None = None
                self._anchor: _Anchor | None = None
                self._candidates: list[tuple[DeviceSample, RejectReason, str]] = []
                self._pending: _Pending | None = None
                self.last_rejection: SampleError | None = None
            reset_dynamics = getattr(self.dyn, "reset", None)
            if callable(reset_dynamics):
                reset_dynamics()  # its own warm start too

    def latest(self) -> MirrorState | None:
        """The most recent accepted state, or ``None`` before the first one."""
        with self._lock:
            return self._latest

    def counters(self) -> MirrorCounters:
        """A snapshot copy of the counters."""
        with self._lock:
            c = self._counters
            return MirrorCounters(
                received=c.received,
                accepted=c.accepted,
                rejected=dict(c.rejected),
                gaps=c.gaps,
                callback_errors=c.callback_errors,
                resyncs=c.resyncs,
                dropped=c.dropped,
            )

    def count_dropped(self, count: int, detail: str = "") -> None:
        """Record ``count`` messages lost before the mirror saw them (and log it, rate-limited).

        Args:
            count: Lost messages (≥ 1).
            detail: Where they were lost (e.g. "device queue overflow").
        """
        if count <= 0:
            return
        with self._lock:
            self._counters.dropped += count
            total = self._counters.dropped
        self.log(
            "dropped",
            f"mirror fell behind: {count} device message(s) dropped, oldest first"
            f"{f' ({detail})' if detail else ''}; {total} dropped so far",
        )

    def subscribe(
        self, on_state: StateCallback, on_reject: RejectCallback | None = None
    ) -> Callable[[], None]:
        """Call ``on_state(state)`` after every accepted sample (and ``on_reject(error)``).

        Callbacks run in the thread that feeds the mirror (the ROS executor thread when
        live): keep them short — e.g. hand the state to an asyncio loop with
        ``loop.call_soon_threadsafe`` — and decimate to display rate yourself.

        Args:
            on_state: Called with each new :class:`MirrorState`.
            on_reject: Optional; called with each :class:`SampleError`.

        Returns:
            A function that removes this subscription.
        """
        entry = (on_state, on_reject)
        with self._lock:
            self._subscribers.append(entry)

        def unsubscribe() -> None:
            with self._lock:
                if entry in self._subscribers:
                    self._subscribers.remove(entry)

        return unsubscribe

    def _reject(self, error: SampleError, log: bool = True) -> None:
        with self._lock:
            key = error.reason.value
            self._counters.rejected[key] = self._counters.rejected.get(key, 0) + 1
            self.last_rejection = error
            subscribers = list(self._subscribers)
        if log:
            self.log(key, f"device sample rejected ({key}): {error.detail}")
        for _, on_reject in subscribers:
            if on_reject is None:
                continue
            try:
                on_reject(error)
            except Exception:
                with self._lock:
                    self._counters.callback_errors += 1

    # ------------------------------------------------------------------ feeding
    def feed_joint_state(
        self,
        stamp: float,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float],
        efforts: Sequence[float],
        crank_joint: str | None = None,
        sequence: int | None = None,
    ) -> MirrorState | None:
        """Validate and mirror the fields of one ``sensor_msgs/JointState``.

        Args:
            stamp: Header stamp [s].
            names: Joint names.
            positions: Positions [rad].
            velocities: Velocities [rad/s].
            efforts: Efforts [N·m] (the crank's is the commanded motor torque).
            crank_joint: The crank's name in the message (default: the mechanism's
                independent joint).
            sequence: The publisher's message sequence number, if known (a repeat of the
                last accepted one is a duplicate).

        Returns:
            The new state, or ``None`` if the message was rejected (see
            :attr:`last_rejection` and :meth:`counters`).
        """
        started = time.perf_counter()
        sample = self._extract(stamp, names, positions, velocities, efforts, crank_joint)
        if sample is None:
            return None
        return self._feed(sample, started, sequence)

    def admit_joint_state(
        self,
        stamp: float,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float],
        efforts: Sequence[float],
        crank_joint: str | None = None,
        sequence: int | None = None,
    ) -> bool:
        """Validate one ``sensor_msgs/JointState`` without running the twin yet.

        The accepted sample becomes the one :meth:`evaluate_latest` evaluates (the live
        bridge admits every device message and evaluates at its output rate). Same
        arguments as :meth:`feed_joint_state`.

        Returns:
            Whether the sample was accepted.
        """
        started = time.perf_counter()
        sample = self._extract(stamp, names, positions, velocities, efforts, crank_joint)
        if sample is None:
            return False
        with self._feed_lock:
            return self._admit(sample, started, sequence)

    def admit_crank(
        self,
        stamp: float,
        crank_angle: float,
        crank_velocity: float,
        motor_torque: float,
        sequence: int | None = None,
    ) -> bool:
        """Validate one crank sample (already extracted from its message) without running
        the twin: the live bridge's per-message path.

        The common case — a sample that follows the anchor within ``max_gap``, inside every
        limit, consistent with the reported velocity, no fault candidates held — is decided
        inline (a handful of float comparisons, no objects made); anything else takes the
        general path of :meth:`feed` (same counters, reasons and log lines, so the result is
        the same either way).

        Args:
            stamp: Header stamp [s].
            crank_angle: θ [rad].
            crank_velocity: θ̇ [rad/s].
            motor_torque: Commanded τ [N·m].
            sequence: The publisher's message sequence number, if known.

        Returns:
            Whether the sample was accepted (it is then what :meth:`evaluate_latest`
            evaluates).
        """
        started = time.perf_counter()
        with self._feed_lock:
            anchor = self._anchor
            if anchor is not None and not self._candidates:
                cfg = self.config
                dt = stamp - anchor.stamp
                lo, hi = self._angle_bounds
                # NaN fails every comparison and ±inf the limits: both take the general path
                if (
                    0.0 < dt <= self._fast_gap
                    and dt < cfg.report_gap
                    and stamp != 0.0
                    and lo <= crank_angle <= hi
                    and -cfg.max_velocity <= crank_velocity <= cfg.max_velocity
                    and -cfg.max_torque <= motor_torque <= cfg.max_torque
                    and (sequence is None or sequence != anchor.sequence)
                ):
                    step = crank_angle - anchor.angle
                    v0 = anchor.velocity
                    tolerance = cfg.spike_tolerance
                    if abs(step) <= self.speed_limit * dt + tolerance and (
                        (v0 == 0.0 and crank_velocity == 0.0)
                        or abs(step - 0.5 * (v0 + crank_velocity) * dt) <= tolerance
                    ):
                        with self._lock:
                            self._pending = (
                                stamp,
                                crank_angle,
                                crank_velocity,
                                motor_torque,
                                anchor.stamp,
                                v0,
                                False,
                                started,
                            )
                            anchor.stamp = stamp
                            anchor.angle = crank_angle
                            anchor.velocity = crank_velocity
                            anchor.sequence = sequence
                            counters = self._counters
                            counters.received += 1
                            counters.accepted += 1
                        return True
            # the general path (first sample, faults, gaps, resynchronisation)
            with self._lock:
                self._counters.received += 1
            if stamp == 0.0:
                self._reject(SampleError(RejectReason.MISSING_STAMP, "header stamp is 0"))
                return False
            sample = DeviceSample(
                float(stamp), float(crank_angle), float(crank_velocity), float(motor_torque)
            )
            return self._admit(sample, started, sequence)

    def evaluate_latest(self) -> MirrorState | None:
        """Run the twin on the newest admitted sample not evaluated yet.

        Returns:
            Its state (also stored as :meth:`latest` and given to subscribers), or ``None``
            if there is none (or the twin failed on it: counted as a rejection).
        """
        with self._feed_lock:
            return self._evaluate_pending()

    def feed(self, sample: DeviceSample, sequence: int | None = None) -> MirrorState | None:
        """Validate and mirror one device sample.

        Args:
            sample: The crank measurement.
            sequence: The publisher's message sequence number, if known.

        Returns:
            The new state, or ``None`` if the sample was rejected (see
            :attr:`last_rejection` and :meth:`counters`).
        """
        started = time.perf_counter()
        with self._lock:
            self._counters.received += 1
        return self._feed(sample, started, sequence)

    def _extract(
        self,
        stamp: float,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float],
        efforts: Sequence[float],
        crank_joint: str | None,
    ) -> DeviceSample | None:
        with self._lock:
            self._counters.received += 1
        try:
            return sample_from_joint_state(
                stamp,
                names,
                positions,
                velocities,
                efforts,
                crank_joint or self.mech.independent_joint,
                self.config.max_joints,
            )
        except SampleError as error:
            self._reject(error)
            return None

    def _check_values(self, s: DeviceSample) -> None:
        """Raise :class:`SampleError` for a non-finite or out-of-range sample."""
        cfg = self.config
        for label, value in (
            ("stamp", s.stamp),
            ("crank angle", s.crank_angle),
            ("crank velocity", s.crank_velocity),
            ("motor torque", s.motor_torque),
        ):
            try:
                finite = _finite(value)
            except TypeError:
                finite = False
            if not finite:
                raise SampleError(RejectReason.NON_FINITE, f"{label} is {value!r}")
        lo, hi = self.reachable
        if not lo - cfg.angle_margin <= s.crank_angle <= hi + cfg.angle_margin:
            raise SampleError(
                RejectReason.OUT_OF_RANGE,
                f"crank angle {s.crank_angle:.6g} rad outside the reachable range "
                f"[{lo:.4f}, {hi:.4f}] rad",
            )
        if abs(s.crank_velocity) > cfg.max_velocity:
            raise SampleError(
                RejectReason.OUT_OF_RANGE,
                f"crank velocity {s.crank_velocity:.6g} rad/s beyond ±{cfg.max_velocity} rad/s",
            )
        if abs(s.motor_torque) > cfg.max_torque:
            raise SampleError(
                RejectReason.OUT_OF_RANGE,
                f"motor torque {s.motor_torque:.6g} N·m beyond ±{cfg.max_torque} N·m",
            )

    def _continuity(
        self, s: DeviceSample, ref: _Anchor | DeviceSample
    ) -> tuple[RejectReason, str] | None:
        """Why ``s`` cannot follow ``ref`` (a clock jump or a spike), or ``None`` if it can."""
        cfg = self.config
        dt = s.stamp - ref.stamp
        if dt > cfg.max_clock_jump:
            return (
                RejectReason.FUTURE_STAMP,
                f"stamp {s.stamp:.6f} s is {dt:.3f} s ahead of the device clock "
                f"(last accepted {ref.stamp:.6f} s; limit {cfg.max_clock_jump:g} s)",
            )
        if dt < -cfg.clock_step:
            return (
                RejectReason.OUT_OF_ORDER,
                f"stamp {s.stamp:.6f} s is {-dt:.3f} s behind the device clock "
                f"(last accepted {ref.stamp:.6f} s): a clock reset?",
            )
        if dt <= 0.0:
            return None  # handled by the order check (not a candidate for re-anchoring)
        ref_angle = ref.angle if isinstance(ref, _Anchor) else ref.crank_angle
        ref_velocity = ref.velocity if isinstance(ref, _Anchor) else ref.crank_velocity
        step = s.crank_angle - ref_angle
        reach = self.speed_limit * dt + cfg.spike_tolerance
        if abs(step) > reach:
            return (
                RejectReason.SPIKE,
                f"crank jumped {step:+.4f} rad in {dt * 1e3:.3f} ms (the linkage's speed limit "
                f"{self.speed_limit:g} rad/s allows ±{reach:.4f} rad)",
            )
        if dt <= cfg.max_gap and (ref_velocity != 0.0 or s.crank_velocity != 0.0):
            # (a device without a velocity sensor reports zeros: only the speed limit then)
            expected = 0.5 * (ref_velocity + s.crank_velocity) * dt
            if abs(step - expected) > cfg.spike_tolerance:
                return (
                    RejectReason.SPIKE,
                    f"crank jumped {step:+.4f} rad in {dt * 1e3:.3f} ms; the reported "
                    f"velocities imply {expected:+.4f} rad (tolerance "
                    f"{cfg.spike_tolerance:g} rad)",
                )
        return None

    def _order(self, s: DeviceSample, anchor: _Anchor, sequence: int | None) -> None:
        """Raise :class:`SampleError` for a late, repeated or re-delivered sample."""
        dt = s.stamp - anchor.stamp
        if dt < 0.0:
            raise SampleError(
                RejectReason.OUT_OF_ORDER,
                f"stamp {s.stamp:.9f} s is {-dt * 1e3:.3f} ms before the last accepted sample",
            )
        if dt == 0.0:
            raise SampleError(RejectReason.DUPLICATE_STAMP, f"stamp {s.stamp:.9f} s repeated")
        if sequence is not None and sequence == anchor.sequence:
            raise SampleError(
                RejectReason.DUPLICATE_MESSAGE,
                f"message sequence number {sequence} delivered again (stamp {s.stamp:.9f} s)",
            )

    def _admit(self, s: DeviceSample, started: float, sequence: int | None) -> bool:
        """Validate ``s`` against the anchor; on success it becomes the pending sample."""
        try:
            self._check_values(s)
        except SampleError as error:
            self._reject(error)
            return False
        anchor = self._anchor
        resynced = False
        if anchor is not None:
            fault = self._continuity(s, anchor)
            if fault is None:
                try:
                    self._order(s, anchor, sequence)
                except SampleError as error:
                    self._reject(error)
                    return False
                if self._candidates:
                    self._dismiss_candidates()
            else:
                if not self._hold_candidate(s, *fault):
                    return False
                resynced = True
        gap = anchor is None or resynced or s.stamp - anchor.stamp > self.config.max_gap
        prev_stamp = None if gap or anchor is None else anchor.stamp
        prev_velocity = None if gap or anchor is None else anchor.velocity
        with self._lock:
            self._anchor = _Anchor(s.stamp, s.crank_angle, s.crank_velocity, sequence)
            self._pending = (
                s.stamp,
                s.crank_angle,
                s.crank_velocity,
                s.motor_torque,
                prev_stamp,
                prev_velocity,
                gap,
                started,
            )
            self._counters.accepted += 1
            if resynced:
                self._counters.resyncs += 1
            elif gap and anchor is not None:
                self._counters.gaps += 1
        if anchor is not None and not resynced and s.stamp - anchor.stamp >= self.config.report_gap:
            self.log(
                "gap",
                f"device silent for {s.stamp - anchor.stamp:.3f} s (stamps {anchor.stamp:.6f} → "
                f"{s.stamp:.6f} s); mirroring again",
            )
        return True

    def _hold_candidate(self, s: DeviceSample, reason: RejectReason, detail: str) -> bool:
        """Reject ``s`` as a fault candidate; return True when it confirms a re-anchoring."""
        chain = self._candidates
        if chain and self._continuity(s, chain[-1][0]) is None and s.stamp > chain[-1][0].stamp:
            chain.append((s, reason, detail))
        else:
            if chain:
                self._dismiss_candidates()
            chain = self._candidates = [(s, reason, detail)]
        if len(chain) >= self.config.resync_after:
            first = chain[0]
            anchor = self._anchor
            moved = first[0].stamp - anchor.stamp if anchor is not None else 0.0
            jump = first[0].crank_angle - anchor.angle if anchor is not None else 0.0
            what = (
                f"device clock moved by {moved:+.3f} s"
                if first[1] is not RejectReason.SPIKE
                else f"crank moved by {jump:+.4f} rad"
            )
            self.log(
                "resync",
                f"{what} ({first[1].value}: {first[2]}); {len(chain)} consecutive samples "
                f"agree, so the mirror re-anchored on them ({len(chain) - 1} rejected while "
                "confirming)",
            )
            self._candidates = []
            return True
        self._reject(SampleError(reason, detail), log=False)
        return False

    def _dismiss_candidates(self) -> None:
        """The old anchor held: the held candidates were one-off faults (one line each run)."""
        chain, self._candidates = self._candidates, []
        if not chain:
            return
        _, reason, detail = chain[0]
        self.log(
            reason.value,
            f"ignored {len(chain)} device sample(s) ({reason.value}): {detail}; the samples "
            "after agree with the previous ones",
        )

    def _feed(self, s: DeviceSample, started: float, sequence: int | None) -> MirrorState | None:
        # One feeder at a time (the twin's Pinocchio data are not shareable); readers of
        # latest() / counters() only wait for the short bookkeeping sections.
        with self._feed_lock:
            if not self._admit(s, started, sequence):
                return None
            return self._evaluate_pending()

    def _evaluate_pending(self) -> MirrorState | None:
        with self._lock:
            pending, self._pending = self._pending, None
            last_q = self._last_q
        if pending is None:
            return None
        stamp, angle, velocity, torque, prev_stamp, prev_velocity, gap, started = pending
        s = DeviceSample(stamp, angle, velocity, torque)
        try:
            state = self._evaluate(s, last_q, prev_stamp, prev_velocity, gap, started)
        except SampleError as error:
            with self._lock:
                self._counters.accepted -= 1
            self._reject(error)
            return None
        with self._lock:
            self._last_q = state.q
            self._last_theta = state.crank_angle
            self._latest = state
            subscribers = list(self._subscribers)
        for on_state, _ in subscribers:
            try:
                on_state(state)
            except Exception:
                with self._lock:
                    self._counters.callback_errors += 1
        return state

    def _evaluate_fast(
        self,
        s: DeviceSample,
        last_q: np.ndarray | None,
        last_stamp: float | None,
        last_velocity: float | None,
        gap: bool,
        started: float,
        outputs: Callable[..., tuple[float, np.ndarray, np.ndarray, np.ndarray | None]],
    ) -> MirrorState:
        """:meth:`_evaluate` for a :class:`twin.ReducedDynamics`: the same outputs from one
        warm-started compiled θ-terms call and :meth:`~twin.ReducedDynamics.outputs_continued`
        (no :class:`twin.State`, no RNEA), the frame rotations from one forward pass."""
        theta, theta_dot, tau = s.crank_angle, s.crank_velocity, s.motor_torque
        try:
            if last_q is None or abs(theta - self._last_theta) > _MAX_WARM_STEP:
                last_q = np.asarray(self.mech.close(theta), dtype=float)
            # the closure continues from the previous output's pose: the compiled predictor
            # of that solution, else a solve from it (same tolerance and limit checks as
            # ``mech.close(θ, q_guess=last_q)``)
            terms = self.dyn.theta_terms_continued(theta, last_q)
            model_acc, tip, cuffs, rotations = outputs(terms, theta_dot, tau)
        except ClosureFailed as error:
            raise SampleError(RejectReason.CLOSURE_FAILED, str(error)) from error
        except (TwinError, ValueError, FloatingPointError, np.linalg.LinAlgError) as error:
            raise SampleError(RejectReason.TWIN_ERROR, str(error)) from error
        q, B = terms.q, terms.motion_direction
        inertia = terms.effective_inertia
        if last_stamp is not None and last_velocity is not None and not gap:
            measured_acc = (theta_dot - last_velocity) / (s.stamp - last_stamp)
            predicted = tau + inertia * (measured_acc - model_acc)
        else:
            measured_acc = predicted = math.nan
        index = self._joint_index
        assert index is not None  # the fast path is chosen only then (see __init__)
        positions = q[index[0]]
        velocities = B[index[1]] * theta_dot
        n_loops = len(cuffs)
        if rotations is not None:  # from the compiled stage: Rᵀ f for every frame at once
            cuffs_local = np.matmul(cuffs[:, None, :], rotations[:n_loops])[:, 0, :]
            tip_local = tip.copy() if self._tip_id is None else tip @ rotations[n_loops]
        else:
            oMf = self._data.oMf
            pin.framesForwardKinematics(self._model, self._data, q)
            tip_id = self._tip_id
            tip_local = tip.copy() if tip_id is None else oMf[tip_id].rotation.T @ tip
            cuffs_local = np.empty_like(cuffs)
            for k, frame_id in enumerate(self._cuff_ids[:n_loops]):
                cuffs_local[k] = oMf[frame_id].rotation.T @ cuffs[k]
        return self._state(
            s,
            theta,
            theta_dot,
            tau,
            (measured_acc, model_acc, predicted),
            inertia,
            (positions, velocities),
            q,
            (tip, tip_local),
            (cuffs, cuffs_local),
            terms.closure_residual,
            gap,
            started,
        )

    def _evaluate(
        self,
        s: DeviceSample,
        last_q: np.ndarray | None,
        last_stamp: float | None,
        last_velocity: float | None,
        gap: bool,
        started: float,
    ) -> MirrorState:
        if self._outputs is not None:
            return self._evaluate_fast(
                s, last_q, last_stamp, last_velocity, gap, started, self._outputs
            )
        theta, theta_dot, tau = s.crank_angle, s.crank_velocity, s.motor_torque
        try:
            if last_q is None or abs(theta - self._last_theta) > _MAX_WARM_STEP:
                # No nearby pose (first sample, reset, or a jump after a gap): start from the
                # assembly branch of the reference pose, so the mirror never switches branch.
                last_q = np.asarray(self.mech.close(theta), dtype=float)
            theta_terms = getattr(self.dyn, "theta_terms", None)
            if theta_terms is not None:
                # One warm-started closure: ``theta_terms`` closes the chain through
                # ``mech.kinematics(θ, q_guess=last_q)`` (the same Newton solve and limit checks
                # as ``mech.close``) and the state is built from those θ-only terms.
                st = self.dyn.state_from_terms(theta_terms(theta, q_guess=last_q), theta_dot, tau)
                q = np.asarray(st.q, dtype=float)
                residual = float(st.closure_residual)
            else:
                q = np.asarray(self.mech.close(theta, q_guess=last_q), dtype=float)
                st = self.dyn.evaluate(theta, theta_dot, tau)
                residual = float(self.mech.closure_residual(q))
        except ClosureFailed as error:
            raise SampleError(RejectReason.CLOSURE_FAILED, str(error)) from error
        except (TwinError, ValueError, FloatingPointError, np.linalg.LinAlgError) as error:
            raise SampleError(RejectReason.TWIN_ERROR, str(error)) from error
        B = np.asarray(st.B if hasattr(st, "B") else st.terms.motion_direction, dtype=float)
        model_acc = float(st.theta_ddot if hasattr(st, "theta_ddot") else st.crank_acceleration)
        inertia = float(st.effective_inertia)
        if last_stamp is not None and last_velocity is not None and not gap:
            measured_acc = (theta_dot - last_velocity) / (s.stamp - last_stamp)
            # θ̈ is affine in the motor torque with slope 1/I_eff (τ acts on the crank and
            # B[crank] = 1), so the torque that yields the measured θ̈ is:
            predicted = tau + inertia * (measured_acc - model_acc)
        else:
            measured_acc = predicted = math.nan
        if self._joint_index is not None:  # every joint has one coordinate: two gathers
            positions = q[self._joint_index[0]]
            velocities = B[self._joint_index[1]] * theta_dot
        else:
            positions = np.empty(len(self.joint_names))
            velocities = np.empty(len(self.joint_names))
            for i, (iq, nq, iv) in enumerate(self._joint_slots):
                positions[i] = q[iq] if nq == 1 else math.atan2(q[iq + 1], q[iq])
                velocities[i] = B[iv] * theta_dot
        pin.framesForwardKinematics(self._model, self._data, q)
        tip = np.asarray(st.fingertip_force, dtype=float).reshape(3)
        if self.fingertip_frame is not None:
            rot = self._data.oMf[self._frame_ids[self.fingertip_frame]].rotation
            tip_local = rot.T @ tip
        else:
            tip_local = tip.copy()
        cuffs = np.asarray(st.cuff_forces, dtype=float).reshape(-1, 3)
        cuffs_local = np.empty_like(cuffs)
        for k, frame in enumerate(self.cuff_frames[: len(cuffs)]):
            rot = self._data.oMf[self._frame_ids[frame]].rotation
            cuffs_local[k] = rot.T @ cuffs[k]
        return self._state(
            s,
            theta,
            theta_dot,
            tau,
            (measured_acc, model_acc, predicted),
            inertia,
            (positions, velocities),
            q,
            (tip, tip_local),
            (cuffs, cuffs_local),
            residual,
            gap,
            started,
        )

    def _state(
        self,
        s: DeviceSample,
        theta: float,
        theta_dot: float,
        tau: float,
        accelerations: tuple[float, float, float],
        inertia: float,
        joints: tuple[np.ndarray, np.ndarray],
        q: np.ndarray,
        tip: tuple[np.ndarray, np.ndarray],
        cuffs: tuple[np.ndarray, np.ndarray],
        residual: float,
        gap: bool,
        started: float,
    ) -> MirrorState:
        """The mirrored state of one device sample (both evaluation paths end here).

        Args:
            s: The device sample.
            theta: Crank angle [rad].
            theta_dot: Crank velocity [rad/s].
            tau: Measured motor torque [N·m].
            accelerations: (measured, model) crank accelerations [rad/s²] and the torque the
                model predicts [N·m].
            inertia: Effective inertia at the crank [kg·m²].
            joints: Human joint positions [rad] and velocities [rad/s].
            q: The closed configuration.
            tip: Fingertip force in world axes and in the fingertip frame [N].
            cuffs: Cuff forces in world axes and in each cuff frame (n_loops, 3) [N].
            residual: Loop closure residual [m].
            gap: Whether a stamp gap preceded this sample.
            started: ``time.perf_counter()`` when the sample's evaluation began [s].

        Raises:
            SampleError: A non-finite pose or force (one finiteness test for all of them: a
                NaN or ±inf anywhere makes the sum non-finite).
        """
        tip_world, tip_local = tip
        cuffs_world, cuffs_local = cuffs
        total = float(q.sum()) + float(tip_world.sum()) + float(cuffs_world.sum())
        if not math.isfinite(total):
            raise SampleError(RejectReason.TWIN_ERROR, "twin returned non-finite values")
        measured_acc, model_acc, predicted = accelerations
        return MirrorState(
            stamp=s.stamp,
            crank_angle=theta,
            crank_velocity=theta_dot,
            motor_torque=tau,
            crank_acceleration=measured_acc,
            model_acceleration=model_acc,
            predicted_torque=predicted,
            torque_error=predicted - tau,
            effective_inertia=inertia,
            joint_names=self.joint_names,
            joint_positions=joints[0],
            joint_velocities=joints[1],
            q=q,
            fingertip_frame=self.fingertip_frame,
            fingertip_force=tip_world,
            fingertip_force_local=tip_local,
            loop_names=self.loop_names,
            cuff_frames=self.cuff_frames,
            cuff_forces=cuffs_world,
            cuff_forces_local=cuffs_local,
            closure_residual=residual,
            gap_before=gap,
            compute_time=time.perf_counter() - started,
        )
