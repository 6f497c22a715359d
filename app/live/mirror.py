"""Live mirror core: device samples in, the whole closed chain and its forces out.

The exoskeleton reports only its crank: angle θ [rad], velocity θ̇ [rad/s] and the commanded
motor torque τ [N·m]. For every such sample the mirror

1. validates it (finite, inside the mechanism's reachable crank range and the plausibility
   limits, stamped after the previous accepted sample, not a burst) and rejects bad ones with
   a counted :class:`RejectReason` — a rejected sample never reaches the twin;
2. closes the chain warm-started on the previous accepted pose (``mech.close(θ,
   q_guess=last_q)``; with :class:`twin.ReducedDynamics` the same solve runs once inside
   ``dyn.theta_terms(θ, q_guess=last_q)``);
3. evaluates the reduced dynamics at (θ, θ̇, τ) (``dyn.evaluate``): fingertip force, one
   force per loop closure (the cuff forces, from the loop multipliers λ) and the closure
   residual;
4. estimates θ̈ from consecutive velocities (backward difference) and compares the torque the
   twin needs for that measured acceleration with the commanded motor torque.

It keeps counters and the latest :class:`MirrorState` for the app's live feed
(:meth:`Mirror.latest`, :meth:`Mirror.subscribe`). This module is pure Python: the ROS 2
side lives in :mod:`app.live.ros_bridge`, the rosbag2 side in :mod:`app.live.replay`; both feed
the mirror
through :meth:`Mirror.feed_joint_state`, so live and replayed sessions share one code path.

Units: SI throughout (s, rad, rad/s, rad/s², N·m, N, m).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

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
    """Stamp earlier than the last accepted sample."""
    DUPLICATE_STAMP = "duplicate_stamp"
    """Stamp equal to the last accepted sample."""
    BURST = "burst"
    """Stamp closer than ``MirrorConfig.min_interval`` to the last accepted sample."""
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
        min_interval: Smallest accepted stamp spacing [s]; closer samples are a burst
            (default 0.25 ms: nothing above a 4 kHz device rate).
        max_gap: Stamp spacing [s] above which a gap is counted; the acceleration estimate
            restarts after a gap (the sample itself is accepted).
        max_joints: Largest accepted number of joint names in one message.
    """

    angle_margin: float = 1e-6
    max_velocity: float = 50.0
    max_torque: float = 10.0
    min_interval: float = 2.5e-4
    max_gap: float = 0.02
    max_joints: int = 256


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
    """

    received: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    gaps: int = 0
    callback_errors: int = 0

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
    """

    def __init__(
        self,
        mech: Mechanism,
        dyn: ReducedDynamics,
        config: MirrorConfig | None = None,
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
        self._lock = threading.Lock()
        self._feed_lock = threading.Lock()
        self._subscribers: list[tuple[StateCallback, RejectCallback | None]] = []
        self.reset()

    # ------------------------------------------------------------------ bookkeeping
    def reset(self) -> None:
        """Forget the previous samples (warm start, stamps, counters, latest state)."""
        with self._feed_lock:
            with self._lock:
                self._counters = MirrorCounters()
                self._latest: MirrorState | None = None
                self._last_q: np.ndarray | None = None
                self._last_stamp: float | None = None
                self._last_velocity: float | None = None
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

    def _reject(self, error: SampleError) -> None:
        with self._lock:
            key = error.reason.value
            self._counters.rejected[key] = self._counters.rejected.get(key, 0) + 1
            self.last_rejection = error
            subscribers = list(self._subscribers)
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

        Returns:
            The new state, or ``None`` if the message was rejected (see
            :attr:`last_rejection` and :meth:`counters`).
        """
        started = time.perf_counter()
        with self._lock:
            self._counters.received += 1
        try:
            sample = sample_from_joint_state(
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
        return self._feed(sample, started)

    def feed(self, sample: DeviceSample) -> MirrorState | None:
        """Validate and mirror one device sample.

        Args:
            sample: The crank measurement.

        Returns:
            The new state, or ``None`` if the sample was rejected (see
            :attr:`last_rejection` and :meth:`counters`).
        """
        started = time.perf_counter()
        with self._lock:
            self._counters.received += 1
        return self._feed(sample, started)

    def _validate(self, s: DeviceSample) -> bool:
        """Raise :class:`SampleError` for a bad sample; return whether a gap preceded it."""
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
        last = self._last_stamp
        if last is None:
            return False
        dt = s.stamp - last
        if dt < 0.0:
            raise SampleError(
                RejectReason.OUT_OF_ORDER,
                f"stamp {s.stamp:.9f} s is {-dt * 1e3:.3f} ms before the last accepted sample",
            )
        if dt == 0.0:
            raise SampleError(RejectReason.DUPLICATE_STAMP, f"stamp {s.stamp:.9f} s repeated")
        if dt < cfg.min_interval:
            raise SampleError(
                RejectReason.BURST,
                f"{dt * 1e6:.1f} µs after the last accepted sample "
                f"(minimum {cfg.min_interval * 1e6:.0f} µs)",
            )
        return dt > cfg.max_gap

    def _feed(self, s: DeviceSample, started: float) -> MirrorState | None:
        # One feeder at a time (the twin's Pinocchio data are not shareable); readers of
        # latest() / counters() only wait for the short bookkeeping sections.
        with self._feed_lock:
            return self._feed_serialised(s, started)

    def _feed_serialised(self, s: DeviceSample, started: float) -> MirrorState | None:
        with self._lock:
            try:
                gap = self._validate(s)
            except SampleError as error:
                rejected = error
            else:
                rejected = None
                last_q = self._last_q
                last_stamp = self._last_stamp
                last_velocity = self._last_velocity
        if rejected is not None:
            self._reject(rejected)
            return None
        try:
            state = self._evaluate(s, last_q, last_stamp, last_velocity, gap, started)
        except SampleError as error:
            self._reject(error)
            return None
        with self._lock:
            self._last_q = state.q
            self._last_stamp = s.stamp
            self._last_velocity = s.crank_velocity
            self._latest = state
            self._counters.accepted += 1
            self._counters.gaps += int(gap)
            subscribers = list(self._subscribers)
        for on_state, _ in subscribers:
            try:
                on_state(state)
            except Exception:
                with self._lock:
                    self._counters.callback_errors += 1
        return state

    def _evaluate(
        self,
        s: DeviceSample,
        last_q: np.ndarray | None,
        last_stamp: float | None,
        last_velocity: float | None,
        gap: bool,
        started: float,
    ) -> MirrorState:
        from twin import ClosureFailed, TwinError

        theta, theta_dot, tau = s.crank_angle, s.crank_velocity, s.motor_torque
        try:
            if last_q is None or abs(theta - self.mech.crank_angle(last_q)) > _MAX_WARM_STEP:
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
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(tip)) and np.all(np.isfinite(cuffs))):
            raise SampleError(RejectReason.TWIN_ERROR, "twin returned non-finite values")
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
            joint_positions=positions,
            joint_velocities=velocities,
            q=q,
            fingertip_frame=self.fingertip_frame,
            fingertip_force=tip,
            fingertip_force_local=tip_local,
            loop_names=self.loop_names,
            cuff_frames=self.cuff_frames,
            cuff_forces=cuffs,
            cuff_forces_local=cuffs_local,
            closure_residual=residual,
            gap_before=gap,
            compute_time=time.perf_counter() - started,
        )
