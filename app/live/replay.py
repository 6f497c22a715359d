"""Recorded device sessions: rosbag2 (MCAP) in, the live mirror's path, measured vs predicted.

A recorded session is a rosbag2 bag whose device topic carries ``sensor_msgs/JointState``
(crank position [rad], velocity [rad/s], effort = commanded motor torque [N·m]). The
`rosbags <https://pypi.org/project/rosbags/>`_ package reads and writes it without ROS.

:func:`replay_bag` feeds every message, in bag order, through
:meth:`app.live.mirror.Mirror.feed_joint_state` — the exact path of the live bridge — and then
compares measured with predicted: the twin simulated forward (:func:`twin.simulate`) under the
recorded motor torques (zero-order hold, as a motor driver holds its command between
samples), re-anchored on the measured crank state every ``horizon`` seconds (default 0.5 s).
An open-loop prediction of a whole session is not a measure of the twin: a device that holds
the finger still without a passive model around it (or any unstable equilibrium) diverges
from any tiny error and reaches an end stop — the re-anchored prediction compares what the
twin says over each horizon. The open-loop prediction from the first sample is still run:
its RMSE and the best time shift between measured and predicted are reported when it covers
the whole session, and refused in words (where and why it stopped) when it does not. The
:class:`ReplayReport` also holds the recording's timing (rate, jitter, gaps) and the mirror's
own cost per sample. SI units inside; the printed table uses degrees and ms.

Damaged bags (corrupt or truncated MCAP, header-only files, truncated CDR payloads, empty
bags) raise :class:`BagError` with one line saying what is wrong and what to try
(``mcap recover``, ``ros2 bag reindex``).
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from app.core.archive_limits import MAX_MESSAGE_BYTES, ArchiveTooLarge, bag_budget
from app.live.mirror import Mirror, MirrorState

if TYPE_CHECKING:
    from twin import ReducedDynamics

__all__ = [
    "JOINT_STATE_TYPE",
    "BagError",
    "BagTooLarge",
    "HeldTorque",
    "HorizonPrediction",
    "JointStateRecord",
    "ReplayReport",
    "ReplayResult",
    "format_report",
    "mirror_records",
    "predict_crank_angle",
    "predict_horizons",
    "read_joint_states",
    "replay_bag",
    "session_from_trajectory",
    "write_joint_states",
]

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
"""rosbag2 type name of the device messages."""

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(ValueError):
    """A bag cannot be read as a device session: missing, damaged (corrupt, truncated,
    header-only, a truncated message payload), empty, or no / an ambiguous JointState topic.

    The message is one line: what is wrong, and what to try.
    """


def _repair_hint(bag: Path) -> str:
    """What to try on a damaged bag, for its storage."""
    if bag.is_dir() or bag.suffix == ".db3":
        where = bag if bag.is_dir() else bag.parent
        mcaps = sorted(where.glob("*.mcap")) if where.is_dir() else []
        if mcaps:
            return (
                f"try `mcap recover {mcaps[0].name} -o recovered.mcap` (the mcap CLI) on the "
                f"storage file, or `ros2 bag reindex {where.name}` to rebuild the bag's metadata"
            )
        return f"try `ros2 bag reindex {where.name}` to rebuild the bag's metadata"
    return (
        f"try `mcap recover {bag.name} -o recovered.mcap` (the mcap CLI) and replay the "
        "recovered file"
    )


_EMPTY_BAG_BYTES = 8192
"""Storage larger than this with no readable message is damaged, not empty [bytes] (an empty
MCAP with a JointState channel and its schema is about 2 kB)."""


def _storage_bytes(bag: Path) -> int:
    if bag.is_file():
        return bag.stat().st_size
    return sum(f.stat().st_size for f in bag.iterdir() if f.suffix in (".mcap", ".db3"))


def _open_failure(bag: Path, error: Exception) -> BagError:
    text = str(error)
    if "seems to be empty" in text or (bag.is_file() and bag.stat().st_size == 0):
        what = "the file is empty (0 bytes): nothing was recorded"
        return BagError(f"cannot read bag {bag}: {what}; record the session again")
    if "ord() expected" in text or (bag.is_file() and bag.stat().st_size < 64):
        what = "the MCAP file ends after its header (the recording stopped before any data)"
    elif "end magic" in text.lower() or "truncated" in text.lower():
        what = "the MCAP file is truncated (no end magic: the recorder did not close it)"
    else:
        what = f"the file is corrupt ({type(error).__name__}: {text})"
    return BagError(f"cannot read bag {bag}: {what}; {_repair_hint(bag)}")


class BagTooLarge(BagError):
    """The bag expands past a bound (decompressed chunk, total, or message size)."""


@dataclass(frozen=True)
class JointStateRecord:
    """The fields of one ``sensor_msgs/JointState`` message.

    Attributes:
        stamp_sec: Header stamp, whole seconds.
        stamp_nanosec: Header stamp, nanoseconds part.
        names: Joint names.
        positions: Positions [rad].
        velocities: Velocities [rad/s] (may be empty).
        efforts: Efforts [N·m] (may be empty).
        log_time: Time the recorder received it [ns] (0 if unknown).
    """

    stamp_sec: int
    stamp_nanosec: int
    names: tuple[str, ...]
    positions: tuple[float, ...]
    velocities: tuple[float, ...] = ()
    efforts: tuple[float, ...] = ()
    log_time: int = 0

    @property
    def stamp(self) -> float:
        """Header stamp [s]."""
        return self.stamp_sec + self.stamp_nanosec * 1e-9

    @classmethod
    def from_message(cls, msg: Any, log_time: int = 0) -> JointStateRecord:
        """From any JointState-shaped object (rclpy or rosbags message).

        Args:
            msg: Object with ``header.stamp.sec/nanosec``, ``name``, ``position``,
                ``velocity`` and ``effort``.
            log_time: Recorder receive time [ns].

        Returns:
            The record.
        """
        return cls(
            stamp_sec=int(msg.header.stamp.sec),
            stamp_nanosec=int(msg.header.stamp.nanosec),
            names=tuple(str(n) for n in msg.name),
            positions=tuple(float(x) for x in msg.position),
            velocities=tuple(float(x) for x in msg.velocity),
            efforts=tuple(float(x) for x in msg.effort),
            log_time=int(log_time),
        )

    @classmethod
    def crank(
        cls,
        stamp: float,
        angle: float,
        velocity: float,
        torque: float,
        joint: str = "crank",
    ) -> JointStateRecord:
        """A one-joint device message.

        Args:
            stamp: Header stamp [s] (≥ 0).
            angle: Crank angle [rad].
            velocity: Crank velocity [rad/s].
            torque: Motor torque [N·m].
            joint: Crank joint name.

        Returns:
            The record (log time = stamp).
        """
        total = round(stamp * 1e9)
        return cls(
            stamp_sec=total // 1_000_000_000,
            stamp_nanosec=total % 1_000_000_000,
            names=(joint,),
            positions=(float(angle),),
            velocities=(float(velocity),),
            efforts=(float(torque),),
            log_time=total,
        )


def session_from_trajectory(
    trajectory: Any, start_stamp: float, joint: str = "crank", every: int = 1
) -> list[JointStateRecord]:
    """A synthetic device session from a simulated :class:`twin.Trajectory`.

    What the device would have reported had it behaved exactly like the twin: crank angle,
    velocity and motor torque at each step, stamped ``start_stamp + time``. Used for demos,
    tests and benchmarks (measured and predicted then agree up to the integration error).

    Args:
        trajectory: Simulated run (``time``, ``crank_angle``, ``crank_velocity``,
            ``motor_torque`` arrays).
        start_stamp: Stamp of the first sample [s].
        joint: Crank joint name in the messages.
        every: Keep every ``every``-th step (device rate = 1 / (every · dt)).

    Returns:
        One record per kept step.
    """
    start_ns = round(start_stamp * 1e9)  # integer nanoseconds: no float jitter in the stamps
    records = []
    for t, a, v, tau in zip(
        trajectory.time[::every],
        trajectory.crank_angle[::every],
        trajectory.crank_velocity[::every],
        trajectory.motor_torque[::every],
        strict=True,
    ):
        total = start_ns + round(float(t) * 1e9)
        records.append(
            JointStateRecord(
                stamp_sec=total // 1_000_000_000,
                stamp_nanosec=total % 1_000_000_000,
                names=(joint,),
                positions=(float(a),),
                velocities=(float(v),),
                efforts=(float(tau),),
                log_time=total,
            )
        )
    return records


def _bag_path(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} not found")
    if path.is_file() and path.suffix == ".mcap" and (path.parent / "metadata.yaml").is_file():
        return path.parent
    if path.is_file() and path.suffix in (".mcap", ".db3"):
        return path  # a bare storage file (e.g. uploaded): rosbags reads its own summary
    if path.is_file():
        raise BagError(
            f"{path} is not a rosbag2 bag (expected a folder with metadata.yaml, or a .mcap file)"
        )
    return path


def read_joint_states(
    path: str | Path, topic: str | None = None
) -> tuple[str, list[JointStateRecord]]:
    """Read the device's JointState messages of a rosbag2 bag (MCAP or SQLite3).

    Args:
        path: Bag directory (or the ``.mcap`` file inside it).
        topic: Device topic; default: the bag's only ``sensor_msgs/msg/JointState`` topic.

    Returns:
        ``(topic, records)`` in bag (log-time) order.

    Raises:
        BagError: Missing, damaged or empty bag, topic not in the bag, or no / several
            JointState topics and no ``topic`` given — one line saying what to try.
    """
    bag = _bag_path(path)
    with bag_budget():  # decompression bombs: bounded chunks and total (issue 11)
        try:
            return _read_joint_states(bag, topic)
        except ArchiveTooLarge as error:
            raise BagTooLarge(str(error)) from None


def _read_joint_states(bag: Path, topic: str | None) -> tuple[str, list[JointStateRecord]]:
    try:
        reader = Reader(bag)
        reader.open()
    except ArchiveTooLarge:
        raise
    except Exception as error:
        raise _open_failure(bag, error) from error
    try:
        candidates = sorted({c.topic for c in reader.connections if c.msgtype == JOINT_STATE_TYPE})
        if topic is None:
            if len(candidates) != 1:
                raise BagError(
                    f"bag {bag} has {len(candidates)} JointState topics {candidates}; "
                    "choose one with --topic"
                )
            topic = candidates[0]
        elif topic not in candidates:
            raise BagError(f"topic {topic!r} is not a JointState topic of {bag}: {candidates}")
        connections = [
            c for c in reader.connections if c.topic == topic and c.msgtype == JOINT_STATE_TYPE
        ]
        records: list[JointStateRecord] = []
        expected = sum(int(getattr(c, "msgcount", 0) or 0) for c in connections)
        messages = reader.messages(connections=connections)
        while True:
            try:
                item = next(messages, None)
            except ArchiveTooLarge:
                raise
            except Exception as error:  # a damaged chunk or record
                raise BagError(
                    f"bag {bag} is damaged after message {len(records)} on {topic!r} "
                    f"({type(error).__name__}: {error}); {_repair_hint(bag)}"
                ) from error
            if item is None:
                break
            connection, log_time, raw = item
            if len(raw) > MAX_MESSAGE_BYTES:
                raise BagTooLarge(
                    f"a message on {topic!r} has {len(raw)} bytes; allowed ≤ {MAX_MESSAGE_BYTES}"
                )
            try:
                msg = _TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                records.append(JointStateRecord.from_message(msg, log_time))
            except Exception as error:  # a truncated or corrupt CDR payload
                raise BagError(
                    f"message {len(records) + 1} on {topic!r} in {bag} (log time {log_time} ns) "
                    f"is not a readable JointState: truncated or corrupt payload "
                    f"({type(error).__name__}: {error}); {_repair_hint(bag)}, or cut the bag "
                    "before it (`ros2 bag convert` with an end time)"
                ) from error
    finally:
        with contextlib.suppress(Exception):
            reader.close()
    if not records:
        size = _storage_bytes(bag)
        if size > _EMPTY_BAG_BYTES:
            raise BagError(
                f"bag {bag} has no readable message on {topic!r} although its storage holds "
                f"{size} bytes: it is damaged; {_repair_hint(bag)}"
            )
        raise BagError(
            f"bag {bag} has no messages on {topic!r} (an empty recording); check "
            "`ros2 bag info` and record while the device publishes"
        )
    if expected and len(records) < expected:
        raise BagError(
            f"bag {bag} is damaged: {len(records)} of the {expected} messages on {topic!r} "
            f"its index lists could be read; {_repair_hint(bag)}"
        )
    return topic, records


def write_joint_states(
    path: str | Path,
    records: Iterable[JointStateRecord],
    topic: str = "/device/joint_states",
) -> Path:
    """Write JointState records as a rosbag2 MCAP bag (what ``ros2 bag record -s mcap`` makes).

    Args:
        path: New bag directory (must not exist).
        records: Messages in order; each record's ``log_time`` (or its stamp if 0) is the
            bag timestamp.
        topic: Topic name.

    Returns:
        The bag directory.
    """
    path = Path(path)
    JointState = _TYPESTORE.types[JOINT_STATE_TYPE]
    Header = _TYPESTORE.types["std_msgs/msg/Header"]
    Time = _TYPESTORE.types["builtin_interfaces/msg/Time"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(topic, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        for rec in records:
            msg = JointState(
                header=Header(
                    stamp=Time(sec=rec.stamp_sec, nanosec=rec.stamp_nanosec), frame_id=""
                ),
                name=list(rec.names),
                position=np.asarray(rec.positions, dtype=np.float64),
                velocity=np.asarray(rec.velocities, dtype=np.float64),
                effort=np.asarray(rec.efforts, dtype=np.float64),
            )
            stamp_ns = rec.log_time or rec.stamp_sec * 1_000_000_000 + rec.stamp_nanosec
            writer.write(connection, stamp_ns, _TYPESTORE.serialize_cdr(msg, JOINT_STATE_TYPE))
    return path


def mirror_records(
    mirror: Mirror, records: Iterable[JointStateRecord], crank_joint: str | None = None
) -> list[MirrorState]:
    """Feed records through the mirror exactly as the live bridge does.

    Args:
        mirror: The mirror (its counters keep the rejections).
        records: Device messages in order.
        crank_joint: Crank name in the messages (default: the mechanism's independent joint).

    Returns:
        The accepted states, in order.
    """
    return [state for _, state in _mirror_pairs(mirror, records, crank_joint)]


def _mirror_pairs(
    mirror: Mirror, records: Iterable[JointStateRecord], crank_joint: str | None
) -> list[tuple[JointStateRecord, MirrorState]]:
    pairs = []
    for rec in records:
        state = mirror.feed_joint_state(
            rec.stamp, rec.names, rec.positions, rec.velocities, rec.efforts, crank_joint
        )
        if state is not None:
            pairs.append((rec, state))
    return pairs


class HeldTorque:
    """Recorded motor torques held between samples, with every change declared as a kink.

    The motor driver holds each command until the next sample (zero-order hold). A held
    torque that jumps at every sample without saying so costs the error-controlled
    integrator a collapse of its sub-step at each jump (≈ 60 sub-steps per 1 ms sample,
    issue 13); here each change is a linear ramp over the last ``edge`` seconds before the
    next sample, both ends declared in :meth:`breakpoints`, so a sub-step ends on each side
    of it and the hold is integrated in one or two sub-steps. τ equals the recorded value at
    every sample time and on all of its interval but the ``edge`` before the next sample
    (the impulse differs from the exact hold by ½ · Δτ · ``edge`` per change).

    Args:
        times: Sample times [s], increasing.
        torques: Motor torque at each sample [N·m], same length.
        edge: Width of each change [s] (capped at 1 % of the shortest sample interval).
    """

    def __init__(self, times: np.ndarray, torques: np.ndarray, edge: float = 1e-9):
        t = np.asarray(times, dtype=float)
        tau = np.asarray(torques, dtype=float)
        if t.ndim != 1 or t.shape != tau.shape or not len(t):
            raise ValueError("held torque: times and torques must be equal-length 1-D arrays")
        if len(t) > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("held torque: sample times must be increasing")
        if len(t) > 1:
            edge = min(edge, 0.01 * float(np.min(np.diff(t))))
        changes = np.flatnonzero(tau[1:] != tau[:-1]) + 1  # samples where the command changes
        knots_t = np.empty(1 + 2 * len(changes))
        knots_tau = np.empty_like(knots_t)
        knots_t[0], knots_tau[0] = t[0], tau[0]
        knots_t[1::2], knots_tau[1::2] = t[changes] - edge, tau[changes - 1]
        knots_t[2::2], knots_tau[2::2] = t[changes], tau[changes]
        self._t, self._tau = knots_t, knots_tau
        self._t_list, self._tau_list = knots_t.tolist(), knots_tau.tolist()
        self._kinks = knots_t[1:].tolist()

    def breakpoints(self) -> list[float]:
        """Times where the torque's slope changes [s] (both ends of every change)."""
        return list(self._kinks)

    def __call__(self, time: float) -> float:
        """Motor torque [N·m] at ``time`` [s] (the first value before, the last after)."""
        ts, taus = self._t_list, self._tau_list
        k = bisect.bisect_right(ts, time)
        if k == 0:
            return taus[0]
        if k == len(ts):
            return taus[-1]
        t0, t1 = ts[k - 1], ts[k]
        v0, v1 = taus[k - 1], taus[k]
        if v0 == v1:
            return v0
        return v0 + (v1 - v0) * (time - t0) / (t1 - t0)

    def sample(self, times: np.ndarray) -> np.ndarray:
        """Motor torque [N·m] at each of ``times`` [s] (vectorised :meth:`__call__`)."""
        return np.interp(np.asarray(times, dtype=float), self._t, self._tau)


def predict_crank_angle(
    dyn: ReducedDynamics,
    times: Sequence[float] | np.ndarray,
    torques: Sequence[float] | np.ndarray,
    theta0: float,
    theta_dot0: float,
    dt: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray, str]:
    """Simulate the twin forward under recorded motor torques (zero-order hold).

    The torques are held by :class:`HeldTorque` (each change declared to the integrator),
    so the cost grows with the session's length at a few sub-steps per sample.

    Args:
        dyn: Reduced dynamics.
        times: Sample times from the first sample [s], increasing, ``times[0] == 0``.
        torques: Motor torque at each sample [N·m].
        theta0: Initial crank angle [rad].
        theta_dot0: Initial crank velocity [rad/s].
        dt: Integration step [s].

    Returns:
        ``(time [s], crank angle [rad], note)``; if the simulation ended early (an end stop
        of the reachable range, or divergence) the trajectory up to that point and a note
        saying why.
    """
    from twin import SimulationDiverged, simulate

    t = np.asarray(times, dtype=float)
    profile = HeldTorque(t, np.asarray(torques, dtype=float))
    duration = float(t[-1])
    try:
        trajectory = simulate(dyn, profile, duration, dt=dt, theta0=theta0, theta_dot0=theta_dot0)
        note = str(getattr(trajectory, "termination", None) or "")
    except SimulationDiverged as error:
        note = f"prediction stopped at t = {error.time:.3f} s: {error}"
        short = max(error.time - 2 * dt, dt)
        trajectory = simulate(dyn, profile, short, dt=dt, theta0=theta0, theta_dot0=theta_dot0)
    return np.asarray(trajectory.time), np.asarray(trajectory.crank_angle), note


@dataclass(frozen=True)
class HorizonPrediction:
    """The twin re-anchored on the measured state every horizon.

    Attributes:
        time: Prediction time axis from the first accepted sample [s] (increasing; each
            horizon's own points).
        angle: Predicted crank angle [rad], same length.
        error: Measured − predicted at every sample [rad] (NaN where no horizon covered it:
            its prediction stopped early).
        horizons: Number of horizons.
        stopped: Notes of the horizons whose prediction stopped early.
    """

    time: np.ndarray
    angle: np.ndarray
    error: np.ndarray
    horizons: int
    stopped: tuple[str, ...]


def predict_horizons(
    dyn: ReducedDynamics,
    times: np.ndarray,
    angles: np.ndarray,
    velocities: np.ndarray,
    torques: np.ndarray,
    horizon: float = 0.5,
    dt: float = 1e-3,
) -> HorizonPrediction:
    """Simulate the twin from the measured state at the start of every horizon.

    Args:
        dyn: Reduced dynamics.
        times: Sample times from the first sample [s], increasing, ``times[0] == 0``.
        angles: Measured crank angles [rad].
        velocities: Measured crank velocities [rad/s].
        torques: Recorded motor torques [N·m] (zero-order hold).
        horizon: Length of each horizon [s] (> 0).
        dt: Integration step [s].

    Returns:
        The concatenated prediction and the per-sample error.
    """
    if not horizon > 0:
        raise ValueError(f"prediction horizon {horizon} s; must be > 0")
    n = len(times)
    error = np.full(n, np.nan)
    pieces_t, pieces_a, stopped = [], [], []
    starts = [0]
    for k in range(1, n):
        if times[k] - times[starts[-1]] >= horizon - 1e-12:
            starts.append(k)
    if len(starts) > 1 and starts[-1] == n - 1:
        starts.pop()  # a lone last sample belongs to the horizon before it
    bounds = [*starts, n]
    for h, (i, j) in enumerate(itertools.pairwise(bounds)):
        last = min(j, n - 1)  # each horizon runs to the next one's first sample
        if last == i:
            error[i] = 0.0
            pieces_t.append(times[i : i + 1])
            pieces_a.append(angles[i : i + 1])
            continue
        local = times[i : last + 1] - times[i]
        pt, pa, note = predict_crank_angle(
            dyn, local, torques[i : last + 1], float(angles[i]), float(velocities[i]), dt
        )
        inside = local <= pt[-1] + 1e-12
        if note or not inside[: j - i].all():
            stopped.append(f"horizon {h + 1} (t = {times[i]:.3f} s): {note or 'stopped early'}")
        seg = slice(i, j)
        covered = inside[: j - i]
        error[seg] = np.where(covered, angles[seg] - np.interp(local[: j - i], pt, pa), np.nan)
        keep = times[i] + pt < (times[j] if j < n else math.inf)
        pieces_t.append(times[i] + pt[keep])
        pieces_a.append(pa[keep])
    return HorizonPrediction(
        time=np.concatenate(pieces_t),
        angle=np.concatenate(pieces_a),
        error=error,
        horizons=len(starts),
        stopped=tuple(stopped),
    )


@dataclass
class ReplayReport:
    """Measured vs predicted for one recorded session (SI units).

    Attributes:
        bag: Bag path.
        topic: Device topic.
        messages: Messages on the topic.
        accepted: Samples the mirror accepted.
        rejected: Rejections by reason.
        gaps: Stamp gaps longer than the mirror's ``max_gap``.
        duration: First to last accepted stamp [s].
        rate: Median sample rate [Hz].
        jitter_p95: 95th percentile of |Δt − median Δt| [s].
        crank_rmse: RMSE of measured vs predicted crank angle [rad], the twin re-anchored on
            the measured state every ``horizon`` (over the samples a horizon covered).
        crank_max_error: Largest |measured − predicted| [rad], same prediction.
        time_shift: Shift of the open-loop prediction that minimises its RMSE [s]
            (positive: the device lags the twin); NaN when the open-loop prediction did not
            cover the session.
        crank_rmse_shifted: Open-loop RMSE at that shift [rad] (NaN likewise).
        compared: Samples covered by the re-anchored prediction.
        prediction_note: What stopped early (horizons, the open-loop prediction), in words;
            empty when nothing did.
        horizon: Length of the re-anchoring horizon [s].
        horizons: Number of horizons.
        open_loop_rmse: RMSE of the prediction from the first sample alone [rad]; NaN when it
            stopped before the end of the session (see ``prediction_note``).
        open_loop_compared: Samples the open-loop prediction reached.
        max_closure_residual: Largest loop gap of the mirrored states [m].
        torque_error_rms: RMS of the predicted-vs-commanded torque error [N·m].
        peak_fingertip_force: Largest fingertip force norm [N].
        peak_cuff_forces: Largest force norm per loop [N].
        mirror_time_p50: Mirror cost per sample, median [s].
        mirror_time_p95: Mirror cost per sample, 95th percentile [s].
        wall_time: Wall time of the whole replay [s].
    """

    bag: str
    topic: str
    messages: int
    accepted: int
    rejected: dict[str, int]
    gaps: int
    duration: float
    rate: float
    jitter_p95: float
    crank_rmse: float
    crank_max_error: float
    time_shift: float
    crank_rmse_shifted: float
    compared: int
    prediction_note: str
    max_closure_residual: float
    torque_error_rms: float
    peak_fingertip_force: float
    peak_cuff_forces: dict[str, float] = field(default_factory=dict)
    mirror_time_p50: float = math.nan
    mirror_time_p95: float = math.nan
    wall_time: float = math.nan
    horizon: float = math.nan
    horizons: int = 0
    open_loop_rmse: float = math.nan
    open_loop_compared: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy (NaN → ``None``)."""

        def clean(value: Any) -> Any:
            if isinstance(value, float) and not math.isfinite(value):
                return None
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            return value

        return {k: clean(v) for k, v in asdict(self).items()}


@dataclass
class ReplayResult:
    """A replayed session.

    Attributes:
        states: Mirrored states of the accepted samples.
        predicted_time: Prediction time axis from the first accepted sample [s].
        predicted_angle: Predicted crank angle [rad].
        report: The comparison.
    """

    states: list[MirrorState]
    predicted_time: np.ndarray
    predicted_angle: np.ndarray
    report: ReplayReport

    def to_dict(self, max_points: int = 2000) -> dict[str, Any]:
        """JSON-ready report plus measured and predicted series for a plot (SI units).

        Args:
            max_points: Largest number of points per series (evenly decimated).

        Returns:
            ``{"report", "measured": {"time", "crank_angle", "fingertip_force",
            "cuff_forces": {loop: [...]}}, "predicted": {"time", "crank_angle"}}`` with
            times [s] from the first accepted sample, angles [rad], force norms [N].
        """
        states = self.states
        t0 = states[0].stamp if states else 0.0
        step = max(1, -(-len(states) // max_points))
        kept = states[::step]
        pstep = max(1, -(-len(self.predicted_time) // max_points))
        loops = kept[0].loop_names if kept else ()
        return {
            "report": self.report.to_dict(),
            "measured": {
                "time": [s.stamp - t0 for s in kept],
                "crank_angle": [s.crank_angle for s in kept],
                "fingertip_force": [float(np.linalg.norm(s.fingertip_force)) for s in kept],
                "cuff_forces": {
                    name: [float(np.linalg.norm(s.cuff_forces[k])) for s in kept]
                    for k, name in enumerate(loops)
                },
            },
            "predicted": {
                "time": self.predicted_time[::pstep].tolist(),
                "crank_angle": self.predicted_angle[::pstep].tolist(),
            },
        }


def _best_shift(
    t: np.ndarray, measured: np.ndarray, pt: np.ndarray, pa: np.ndarray, max_shift: float
) -> tuple[float, float]:
    """Shift s [s] minimising RMSE of measured(t) vs predicted(t − s), on a 1 ms grid."""
    best = (0.0, math.inf)
    steps = round(max_shift / 1e-3)
    for shift in np.arange(-steps, steps + 1) * 1e-3:
        tt = t - shift
        inside = (tt >= pt[0]) & (tt <= pt[-1])
        if inside.sum() < max(3, len(t) // 2):
            continue
        err = measured[inside] - np.interp(tt[inside], pt, pa)
        rmse = float(np.sqrt(np.mean(err**2)))
        if rmse < best[1] - 1e-15:
            best = (float(shift), rmse)
    return best


def replay_bag(
    path: str | Path,
    mirror: Mirror,
    topic: str | None = None,
    crank_joint: str | None = None,
    dt: float = 1e-3,
    max_shift: float = 0.1,
    horizon: float = 0.5,
) -> ReplayResult:
    """Replay a recorded session through the mirror and compare it with the twin's prediction.

    Args:
        path: Bag directory (MCAP or SQLite3 storage).
        mirror: A fresh mirror for the (patient-fitted) device; it is :meth:`reset` first.
        topic: Device topic (default: the bag's only JointState topic).
        crank_joint: Crank name in the messages (default: the mechanism's independent joint).
        dt: Integration step of the prediction [s].
        max_shift: Largest time shift searched [s].
        horizon: The prediction is re-anchored on the measured state this often [s].

    Returns:
        States, prediction (the re-anchored one) and report.

    Raises:
        BagError: The bag cannot be read, or no sample was accepted.
    """
    started = time.perf_counter()
    topic, records = read_joint_states(path, topic)
    mirror.reset()
    pairs = _mirror_pairs(mirror, records, crank_joint)
    states = [state for _, state in pairs]
    counters = mirror.counters()
    if not states:
        raise BagError(
            f"no sample of {topic!r} in {path} was accepted by the mirror "
            f"(rejected: {counters.rejected})"
        )
    # exact integer-nanosecond stamps for the timing (float seconds at epoch times only
    # resolve ~0.2 µs)
    stamps_ns = np.array(
        [rec.stamp_sec * 1_000_000_000 + rec.stamp_nanosec for rec, _ in pairs], dtype=np.int64
    )
    t = (stamps_ns - stamps_ns[0]) * 1e-9
    measured = np.array([s.crank_angle for s in states])
    velocity = np.array([s.crank_velocity for s in states])
    torques = np.array([s.motor_torque for s in states])
    notes = []
    if len(states) > 1:
        anchored = predict_horizons(mirror.dyn, t, measured, velocity, torques, horizon, dt)
        pt, pa = anchored.time, anchored.angle
        covered = np.isfinite(anchored.error)
        err = anchored.error[covered]
        if anchored.stopped:
            shown = "; ".join(anchored.stopped[:3])
            more = len(anchored.stopped) - 3
            notes.append(
                f"the re-anchored prediction stopped early in {len(anchored.stopped)} of "
                f"{anchored.horizons} horizons ({shown}{f'; {more} more' if more > 0 else ''}); "
                f"RMSE over the {int(covered.sum())} of {len(t)} samples they reached"
            )
        ot, oa, open_note = predict_crank_angle(
            mirror.dyn, t, torques, float(measured[0]), float(velocity[0]), dt
        )
        reached = t <= ot[-1] + 1e-12
        open_err = measured[reached] - np.interp(t[reached], ot, oa)
        if reached.all() and not open_note:
            open_rmse = float(np.sqrt(np.mean(open_err**2)))
            shift, rmse_shifted = (
                _best_shift(t, measured, ot, oa, max_shift) if len(ot) > 3 else (0.0, open_rmse)
            )
        else:
            open_rmse = shift = rmse_shifted = math.nan
            notes.append(
                f"the open-loop prediction from the first sample stopped at t = {ot[-1]:.3f} s "
                f"after {int(reached.sum())} of {len(t)} samples "
                f"({open_note or 'stopped early'}): no whole-session RMSE or time shift"
            )
        horizons = anchored.horizons
    else:
        pt, pa = np.array([0.0]), measured.copy()
        err, covered = np.zeros(0), np.zeros(1, dtype=bool)
        open_rmse = shift = rmse_shifted = math.nan
        reached = covered
        horizons = 0
        notes.append("single sample: nothing to predict")
    rmse = float(np.sqrt(np.mean(err**2))) if err.size else math.nan
    note = "; ".join(notes)
    intervals = np.diff(stamps_ns) * 1e-9
    median_dt = float(np.median(intervals)) if intervals.size else math.nan
    jitter = float(np.percentile(np.abs(intervals - median_dt), 95)) if intervals.size else math.nan
    torque_errors = np.array([s.torque_error for s in states])
    torque_errors = torque_errors[np.isfinite(torque_errors)]
    cuff_peaks = {
        name: float(max(np.linalg.norm(s.cuff_forces[k]) for s in states))
        for k, name in enumerate(states[0].loop_names)
    }
    compute = np.array([s.compute_time for s in states])
    report = ReplayReport(
        bag=str(path),
        topic=topic,
        messages=len(records),
        accepted=counters.accepted,
        rejected=dict(counters.rejected),
        gaps=counters.gaps,
        duration=float(t[-1]),
        rate=1.0 / median_dt if median_dt and math.isfinite(median_dt) else math.nan,
        jitter_p95=jitter,
        crank_rmse=rmse,
        crank_max_error=float(np.max(np.abs(err))) if err.size else math.nan,
        time_shift=shift,
        crank_rmse_shifted=rmse_shifted,
        compared=int(covered.sum()),
        prediction_note=note,
        max_closure_residual=float(max(s.closure_residual for s in states)),
        torque_error_rms=(
            float(np.sqrt(np.mean(torque_errors**2))) if torque_errors.size else math.nan
        ),
        peak_fingertip_force=float(max(np.linalg.norm(s.fingertip_force) for s in states)),
        peak_cuff_forces=cuff_peaks,
        mirror_time_p50=float(np.percentile(compute, 50)),
        mirror_time_p95=float(np.percentile(compute, 95)),
        wall_time=time.perf_counter() - started,
        horizon=horizon,
        horizons=horizons,
        open_loop_rmse=open_rmse,
        open_loop_compared=int(reached.sum()),
    )
    return ReplayResult(states=states, predicted_time=pt, predicted_angle=pa, report=report)


def format_report(report: ReplayReport) -> str:
    """The report as an aligned two-column table (degrees, ms, N, µm at this interface).

    Args:
        report: Replay report.

    Returns:
        Multi-line text.
    """

    def deg(value: float) -> str:
        return f"{math.degrees(value):.3f} °" if math.isfinite(value) else "n/a"

    def ms(value: float) -> str:
        return f"{value * 1e3:.3f} ms" if math.isfinite(value) else "n/a"

    rejected = ", ".join(f"{k} {v}" for k, v in sorted(report.rejected.items())) or "none"
    rows = [
        ("bag", report.bag),
        ("topic", report.topic),
        ("messages / accepted", f"{report.messages} / {report.accepted}"),
        ("rejected", rejected),
        ("gaps", str(report.gaps)),
        ("duration", f"{report.duration:.3f} s"),
        ("sample rate (median)", f"{report.rate:.1f} Hz" if math.isfinite(report.rate) else "n/a"),
        ("stamp jitter p95", ms(report.jitter_p95)),
        (
            f"crank angle RMSE (measured vs twin, re-anchored every {report.horizon:g} s)",
            deg(report.crank_rmse),
        ),
        ("crank angle max error", deg(report.crank_max_error)),
        ("samples compared", f"{report.compared} of {report.accepted}"),
        (
            "open-loop RMSE (from the first sample)",
            deg(report.open_loop_rmse)
            if math.isfinite(report.open_loop_rmse)
            else f"n/a: stopped after {report.open_loop_compared} of {report.accepted} samples",
        ),
        (
            "best time shift (open loop)",
            ms(report.time_shift) if math.isfinite(report.time_shift) else "n/a",
        ),
        ("open-loop RMSE at that shift", deg(report.crank_rmse_shifted)),
        ("max closure residual", f"{report.max_closure_residual * 1e6:.3g} µm"),
        (
            "torque error RMS (twin − commanded)",
            f"{report.torque_error_rms * 1e3:.3f} mN·m"
            if math.isfinite(report.torque_error_rms)
            else "n/a",
        ),
        ("peak fingertip force", f"{report.peak_fingertip_force:.3f} N"),
        *(
            (f"peak cuff force {name}", f"{value:.3f} N")
            for name, value in report.peak_cuff_forces.items()
        ),
        (
            "mirror cost per sample p50 / p95",
            f"{ms(report.mirror_time_p50)} / {ms(report.mirror_time_p95)}",
        ),
        ("replay wall time", f"{report.wall_time:.2f} s"),
    ]
    if report.prediction_note:
        rows.append(("note", report.prediction_note))
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)
