"""Session records: a live or replayed session kept with its recording and the twin's measures.

A *session record* (table ``session_record``, Alembic revision 0004) is one session the
device ran with a patient: the recording file (CSV in the format of
:mod:`twin.analysis.measured`, or a zipped rosbag2 directory) kept under
``<data_dir>/recordings/<patient id>/``, the patient version and plan it ran against, who
ran it, start and end, and the measures the twin derives from it (:func:`derive_measures`):

* achieved range per human joint (min, max, active range) [deg] against the patient's ROM;
* peak fingertip and cuff forces [N] and crank speed [deg/s] against the patient's limits;
* time in each limit band (``within`` < 80 % of the limit, ``near`` 80–100 %, ``over``)
  and the limit events (each excursion over a limit, with its peak);
* measured-vs-planned error: the plan simulated by the twin from the measured start, the
  RMS and largest difference of the crank and joint angles [deg];
* where the data allow, the identification of :func:`twin.analysis.identify.identify`
  (crank friction, stiffness scale and rest-angle shift per joint group, with intervals),
  persisted — or the reason it was not possible, in words.

A therapist may accept the identified stiffness into a new profile version whose change
note reads ``measured on <date> from session <N>: …`` (:func:`acceptance_note`).

Retention: ``EXOTWIN_RECORDING_RETENTION_DAYS`` (0 = keep) removes recording files older
than that (the measures stay; :func:`purge_expired_recordings`), and
``EXOTWIN_RECORDING_MAX_BYTES`` bounds one recording. Deleting a patient deletes its rows
(foreign key ``ON DELETE CASCADE``) and :func:`delete_patient_recordings` its files.

Units: SI inside (the twin), degrees, N, N·m and s in the stored measures (API units).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import shutil
import socket
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import sqlalchemy as sa
from sqlalchemy import JSON, Column, Text
from sqlmodel import Field, Session, SQLModel, col, select

from app.models import utcnow

__all__ = [
    "ACCEPT_PARTS",
    "BAND_NEAR_SHARE",
    "JOB_LEASE_S",
    "KINDS",
    "MEASURES_STATES",
    "RECORDINGS_DIR",
    "ROM_NEAR_DEG",
    "RecordJobs",
    "RecordingRejected",
    "RecordingTooLarge",
    "SessionRecord",
    "acceptance_note",
    "accepted_parts",
    "delete_patient_recordings",
    "delete_recording_file",
    "derive_measures",
    "derive_session",
    "finish_record",
    "friction_source",
    "identification_summary",
    "measured_friction",
    "new_recording_path",
    "passive_fit",
    "plan_snapshot",
    "purge_expired_recordings",
    "record_pending",
    "record_session",
    "recording_path",
    "state_message",
    "store_get",
    "store_recording",
    "too_short_reason",
    "verify_recordings",
]

#: Folder of the recordings inside the data dir.
RECORDINGS_DIR = "recordings"
#: How a session came to be: mirrored live, replayed from a bag, or uploaded afterwards.
KINDS: tuple[str, ...] = ("live", "replay", "upload")
#: Share of a limit above which a sample counts as ``near`` the limit.
BAND_NEAR_SHARE = 0.8
#: Distance from a ROM end [deg] inside which a joint angle counts as ``near`` it.
ROM_NEAR_DEG = 5.0
_DEG = 180.0 / math.pi
_TZ = sa.DateTime(timezone=True)


class SessionRecord(SQLModel, table=True):
    """One recorded session of a patient, with the measures the twin derived from it."""

    __tablename__: ClassVar[str] = "session_record"

    id: int | None = Field(default=None, primary_key=True)
    patient_id: str = Field(
        sa_column=Column(
            sa.String(36),
            sa.ForeignKey("patient.id", ondelete="CASCADE"),
            nullable=False,
            index=True,
        )
    )
    patient_version: int
    plan_id: int | None = Field(
        default=None,
        sa_column=Column(sa.Integer, sa.ForeignKey("plan.id", ondelete="SET NULL"), nullable=True),
    )
    plan_version: int | None = None
    #: The plan as it ran (name, segments, repetitions, contact): kept if the plan changes.
    plan_snapshot: dict[str, Any] | None = Field(default=None, sa_column=Column(JSON))
    kind: str = Field(max_length=16)
    user_id: int = Field(foreign_key="app_user.id")
    username: str = Field(max_length=64)
    started_at: datetime = Field(sa_type=_TZ)
    ended_at: datetime = Field(sa_type=_TZ)
    created_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    recording_name: str = Field(max_length=200)
    #: Path relative to the data dir; ``None`` once the retention removed the file.
    recording_path: str | None = Field(default=None, max_length=300)
    recording_sha256: str = Field(max_length=64)
    recording_bytes: int
    recording_purged_at: datetime | None = Field(default=None, sa_type=_TZ)
    measures: dict[str, Any] = Field(sa_column=Column(JSON, nullable=False))
    identification: dict[str, Any] | None = Field(default=None, sa_column=Column(JSON))
    identification_error: str | None = Field(default=None, max_length=500)
    accepted_version: int | None = None
    accepted_at: datetime | None = Field(default=None, sa_type=_TZ)
    accepted_by: str | None = Field(default=None, max_length=64)
    #: ``stiffness``, ``crank_friction`` or both (comma-separated); ``None`` with an
    #: :attr:`accepted_version` (records before revision 0006) means the stiffness.
    accepted_parts: str | None = Field(default=None, max_length=64)
    notes: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    #: ``ready``, ``pending`` (the background job derives the measures), ``refused`` (the
    #: twin cannot measure this recording; why in :attr:`measures_error`) or ``failed``.
    measures_state: str = Field(
        default="ready",
        sa_column=Column(
            sa.String(16), nullable=False, server_default="ready", index=True, default="ready"
        ),
    )
    measures_error: str | None = Field(default=None, max_length=500)
    #: The server process that took the job (``host:pid:token``) and when.
    measures_owner: str | None = Field(default=None, max_length=200)
    measures_claimed_at: datetime | None = Field(default=None, sa_type=_TZ)
    measures_ready_at: datetime | None = Field(default=None, sa_type=_TZ)


class RecordingTooLarge(ValueError):
    """A recording larger than ``EXOTWIN_RECORDING_MAX_BYTES`` (the message names it)."""


# ---------------------------------------------------------------------------- files
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def recording_path(data_dir: Path, relative: str) -> Path:
    """The absolute path of a stored recording (refuses paths leaving the folder)."""
    root = (Path(data_dir) / RECORDINGS_DIR).resolve()
    path = (Path(data_dir) / relative).resolve()
    if not path.is_relative_to(root):
        raise ValueError(f"recording path {relative!r} is outside {RECORDINGS_DIR}/")
    return path


def new_recording_path(data_dir: Path, patient_id: str, name: str) -> Path:
    """A new, unique file path under ``<data_dir>/recordings/<patient_id>/`` (folder made).

    Args:
        data_dir: The service's data dir.
        patient_id: The patient (a UUID: the folder name).
        name: The file name to keep (sanitised, after a unique prefix).
    """
    folder = Path(data_dir) / RECORDINGS_DIR / _SAFE.sub("_", patient_id)
    folder.mkdir(parents=True, exist_ok=True)
    safe = _SAFE.sub("_", Path(name).name)[-80:] or "recording"
    return folder / f"{uuid.uuid4().hex[:12]}-{safe}"


def store_recording(
    data_dir: Path, patient_id: str, name: str, raw: bytes, max_bytes: int
) -> tuple[str, str]:
    """Write a recording under ``<data_dir>/recordings/<patient_id>/`` (atomically).

    Args:
        data_dir: The service's data dir.
        patient_id: The patient (a UUID: the folder name).
        name: The uploaded file name (kept, sanitised, after a unique prefix).
        raw: The file's bytes.
        max_bytes: Largest allowed size [bytes].

    Returns:
        (path relative to ``data_dir``, sha256 hex digest).

    Raises:
        RecordingTooLarge: ``raw`` is larger than ``max_bytes``.
    """
    if len(raw) > max_bytes:
        raise RecordingTooLarge(
            f"the recording is {len(raw)} bytes; EXOTWIN_RECORDING_MAX_BYTES allows ≤ {max_bytes}"
        )
    target = new_recording_path(data_dir, patient_id, name)
    tmp = target.with_name(target.name + ".part")
    with open(tmp, "wb") as handle:
        handle.write(raw)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, target)
    return target.relative_to(Path(data_dir)).as_posix(), hashlib.sha256(raw).hexdigest()


def delete_recording_file(data_dir: Path, relative: str | None) -> bool:
    """Remove one stored recording; ``True`` if a file was removed."""
    if not relative:
        return False
    path = recording_path(data_dir, relative)
    try:
        path.unlink()
        return True
    except FileNotFoundError:
        return False


def delete_patient_recordings(data_dir: Path, patient_id: str) -> int:
    """Remove every recording file of a patient (call when the patient is deleted; the rows
    go with the patient row by ``ON DELETE CASCADE``). Returns the files removed."""
    folder = Path(data_dir) / RECORDINGS_DIR / _SAFE.sub("_", patient_id)
    if not folder.is_dir():
        return 0
    count = sum(1 for p in folder.iterdir() if p.is_file())
    shutil.rmtree(folder)
    return count


def _aware(value: datetime) -> datetime:
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


def purge_expired_recordings(
    engine: Any, data_dir: Path, retention_days: int, now: datetime | None = None
) -> list[int]:
    """Remove the recording files of sessions that ended more than ``retention_days`` ago.

    The rows and their measures stay (``recording_path`` becomes ``None``,
    ``recording_purged_at`` is set; one ``session.purge`` audit entry per patient in the
    same transaction). ``retention_days`` ≤ 0 keeps everything.

    Returns:
        Ids of the sessions whose recording was removed.
    """
    if retention_days <= 0:
        return []
    from app.core.writes import begin_write

    cutoff = (now or utcnow()) - timedelta(days=retention_days)
    purged: list[int] = []
    with Session(engine, expire_on_commit=False) as session:
        begin_write(session)
        rows = session.exec(
            select(SessionRecord).where(SessionRecord.recording_path.is_not(None))  # type: ignore[union-attr]
        ).all()
        for row in rows:
            if _aware(row.ended_at) < cutoff:
                delete_recording_file(data_dir, row.recording_path)
                row.recording_path = None
                row.recording_purged_at = now or utcnow()
                session.add(row)
                purged.append(int(row.id or 0))
        if purged:
            from app.core import audit

            for patient_id in sorted({r.patient_id for r in rows if r.id in purged}):
                ids = [r.id for r in rows if r.id in purged and r.patient_id == patient_id]
                audit.record(
                    session,
                    None,
                    None,
                    "session.purge",
                    patient_id=patient_id,
                    username="retention",
                    detail=f"recordings of sessions {ids} removed after {retention_days} days",
                    commit=False,
                )
        session.commit()
    return purged


def verify_recordings(engine: Any, data_dir: Path) -> list[dict[str, Any]]:
    """Check every kept recording against its stored size and sha256 (after a restore).

    Returns:
        One ``{"session_id", "problem"}`` per missing or altered file (empty: all good).
    """
    problems: list[dict[str, Any]] = []
    with Session(engine) as session:
        rows = session.exec(select(SessionRecord)).all()
    for row in rows:
        if row.recording_path is None:
            continue
        path = recording_path(data_dir, row.recording_path)
        if not path.is_file():
            problems.append({"session_id": row.id, "problem": "missing"})
        elif hashlib.sha256(path.read_bytes()).hexdigest() != row.recording_sha256:
            problems.append({"session_id": row.id, "problem": "sha256 differs"})
    return problems


# ---------------------------------------------------------------------------- measures
def _smooth(dataset: Any, window_s: float = 0.051) -> tuple[np.ndarray, ...]:
    """θ, θ̇, θ̈ [rad, rad/s, rad/s²] by a cubic Savitzky–Golay fit (as identification)."""
    from scipy.signal import savgol_filter

    dt = dataset.sample_interval
    n = len(dataset)
    w = min(max(7, round(window_s / dt) | 1), (n // 4) | 1)
    angle = dataset.crank_angle
    return (
        savgol_filter(angle, w, 3),
        savgol_filter(angle, w, 3, deriv=1, delta=dt),
        savgol_filter(angle, w, 3, deriv=2, delta=dt),
    )


def _bands(values: np.ndarray, limit: float, dt: float) -> dict[str, float]:
    """Seconds below ``BAND_NEAR_SHARE`` × limit, up to the limit, and over it."""
    over = values > limit
    near = (values > BAND_NEAR_SHARE * limit) & ~over
    return {
        "within_s": round(float(np.count_nonzero(~near & ~over) * dt), 4),
        "near_s": round(float(np.count_nonzero(near) * dt), 4),
        "over_s": round(float(np.count_nonzero(over) * dt), 4),
    }


def _events(
    time: np.ndarray, values: np.ndarray, over: np.ndarray, quantity: str, limit: Any, unit: str
) -> list[dict[str, Any]]:
    """One event per contiguous run of ``over`` samples, with its peak."""
    out = []
    edges = np.flatnonzero(np.diff(np.r_[0, over.astype(np.int8), 0]))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        seg = values[start:stop]
        k = int(np.argmax(np.abs(seg)))
        out.append(
            {
                "quantity": quantity,
                "start_s": round(float(time[start]), 4),
                "end_s": round(float(time[stop - 1]), 4),
                "peak": round(float(seg[k]), 4),
                "limit": limit,
                "unit": unit,
            }
        )
    return out


@dataclass(frozen=True)
class _Planned:
    time: np.ndarray
    crank_angle: np.ndarray


def derive_measures(
    table: Any,
    dataset: Any,
    rom_deg: dict[str, tuple[float, float]],
    limits: dict[str, float],
    cuff_labels: list[str],
    planned: Any = None,
) -> dict[str, Any]:
    """The measures of one session, derived by the twin from its recording.

    Args:
        table: The patient-fitted :class:`twin.TabulatedDynamics` of the session's contact.
        dataset: The recording as a :class:`twin.analysis.measured.MeasuredDataset` (SI).
        rom_deg: The patient's ROM ``{joint: (min, max)}`` [deg].
        limits: ``max_fingertip_force_n`` [N], ``max_cuff_force_n`` [N],
            ``max_crank_speed_deg_s`` [deg/s].
        cuff_labels: Name of each cuff (loop order).
        planned: The plan's simulated :class:`twin.Trajectory` (``time`` [s],
            ``crank_angle`` [rad]) started at the measured start, or ``None``.

    Returns:
        JSON-ready measures in degrees, N, s (see the module docstring).
    """
    mech = table.dynamics.mechanism
    human = list(mech.human_joints)
    low, high = table.theta_range
    theta, theta_dot, theta_ddot = _smooth(dataset)
    theta = np.clip(theta, low, high)
    time = dataset.time
    dt = float(dataset.sample_interval)
    q_index = [mech.model.joints[mech.model.getJointId(j)].idx_q for j in human]
    joints = np.asarray(table.configuration(theta))[:, q_index] * _DEG
    if dataset.fingertip_force is not None:
        fingertip = np.abs(np.asarray(dataset.fingertip_force, dtype=float))
        fingertip_source = "measured (load cell)"
    else:
        fingertip = np.linalg.norm(np.asarray(table.fingertip_force(theta, theta_dot)), axis=-1)
        fingertip_source = "twin (contact model of the plan)"
    cuffs = np.linalg.norm(
        np.asarray(table.cuff_forces(theta, theta_dot, theta_ddot, dataset.motor_torque)),
        axis=-1,
    )
    cuff_max = cuffs.max(axis=1) if cuffs.size else np.zeros_like(theta)
    speed = np.abs(theta_dot) * _DEG

    rom: dict[str, Any] = {}
    events: list[dict[str, Any]] = []
    bands: dict[str, Any] = {}
    for k, joint in enumerate(human):
        series = joints[:, k]
        lo, hi = rom_deg.get(joint, (-math.inf, math.inf))
        rom[joint] = {
            "min_deg": round(float(series.min()), 3),
            "max_deg": round(float(series.max()), 3),
            "active_range_deg": round(float(series.max() - series.min()), 3),
            "rom_deg": [lo, hi],
        }
        outside = (series < lo) | (series > hi)
        near = ~outside & ((series < lo + ROM_NEAR_DEG) | (series > hi - ROM_NEAR_DEG))
        bands[f"rom_{joint}"] = {
            "within_s": round(float(np.count_nonzero(~near & ~outside) * dt), 4),
            "near_s": round(float(np.count_nonzero(near) * dt), 4),
            "over_s": round(float(np.count_nonzero(outside) * dt), 4),
        }
        events += _events(time, series, outside, f"rom_{joint}", [lo, hi], "deg")
    checks = (
        ("fingertip_force", fingertip, limits["max_fingertip_force_n"], "N"),
        ("cuff_force", cuff_max, limits["max_cuff_force_n"], "N"),
        ("crank_speed", speed, limits["max_crank_speed_deg_s"], "deg/s"),
    )
    for name, values, limit, unit in checks:
        bands[name] = _bands(values, float(limit), dt)
        events += _events(time, values, values > limit, name, float(limit), unit)
    peaks = {
        "fingertip_force_n": round(float(fingertip.max()), 4),
        "fingertip_force_source": fingertip_source,
        "cuff_force_n": {
            label: round(float(cuffs[:, i].max()), 4) for i, label in enumerate(cuff_labels)
        },
        "cuff_force_max_n": round(float(cuff_max.max()), 4),
        "crank_speed_deg_s": round(float(speed.max()), 3),
        "motor_torque_nm": round(float(np.abs(dataset.motor_torque).max()), 5),
    }
    out: dict[str, Any] = {
        "duration_s": round(float(dataset.duration), 4),
        "samples": len(dataset),
        "rate_hz": round(1.0 / dt, 3),
        "rom": rom,
        "peaks": peaks,
        "limits": {k: float(v) for k, v in limits.items()},
        "bands": bands,
        "band_definition": (
            f"within < {BAND_NEAR_SHARE:.0%} of the limit ≤ near ≤ limit < over; ROM: near = "
            f"within {ROM_NEAR_DEG:g}° of an end"
        ),
        "limit_events": events,
        "limits_exceeded": sorted({e["quantity"] for e in events}),
        "planned_error": None,
    }
    if planned is not None:
        out["planned_error"] = _planned_error(table, q_index, human, time, theta, joints, planned)
    return out


def _planned_error(table, q_index, human, time, theta, joints, planned) -> dict[str, Any] | None:
    t_plan = np.asarray(planned.time, dtype=float)
    inside = time <= t_plan[-1]
    if np.count_nonzero(inside) < 2:
        return None
    theta_plan = np.interp(time[inside], t_plan, np.asarray(planned.crank_angle, dtype=float))
    crank_err = (theta[inside] - theta_plan) * _DEG
    joints_plan = np.asarray(table.configuration(theta_plan))[:, q_index] * _DEG
    per_joint = {}
    for k, joint in enumerate(human):
        e = joints[inside, k] - joints_plan[:, k]
        per_joint[joint] = {
            "rms_deg": round(float(np.sqrt(np.mean(e**2))), 4),
            "max_abs_deg": round(float(np.abs(e).max()), 4),
        }
    return {
        "compared_s": round(float(time[inside][-1] - time[inside][0]), 4),
        "crank_rms_deg": round(float(np.sqrt(np.mean(crank_err**2))), 4),
        "crank_max_abs_deg": round(float(np.abs(crank_err).max()), 4),
        "joints": per_joint,
    }


# ---------------------------------------------------------------------------- identification
def passive_fit(model: Any) -> dict[str, Any]:
    """The patients-model fit (degrees, N·mm) of an identified twin passive model, as JSON."""
    from twin import DoubleExponentialPassive

    if isinstance(model, DoubleExponentialPassive):
        return {
            "form": "double_exponential",
            "a_nmm": model.A * 1e3,
            "b_per_deg": model.B / _DEG,
            "c_nmm": model.C * 1e3,
            "d_per_deg": model.D / _DEG,
            "e_deg": model.E * _DEG,
            "f_deg": model.F * _DEG,
            "damping_nms_per_rad": model.damping,
        }
    return {
        "form": "exponential",
        "stiffness_nmm": model.stiffness * 1e3,
        "alpha_per_deg": model.alpha / _DEG,
        "damping_nms_per_rad": model.damping,
    }


def identification_summary(result: Any) -> dict[str, Any]:
    """What is persisted of an identification: parameters with intervals and their
    covariance, per-joint scale and shift, friction, fit quality, and the passive fits a new
    profile version would take."""
    return {
        "confidence": result.confidence,
        "parameters": [dict(p.__dict__) for p in result.parameters],
        "covariance": np.asarray(result.covariance).tolist(),  # in the parameters' order
        "groups": dict(result.groups),
        "joint_scale": dict(result.joint_scale),
        "joint_shift_deg": {j: v * _DEG for j, v in result.joint_shift.items()},
        "friction": {
            "viscous_nms_per_rad": result.friction.viscous,
            "coulomb_nm": result.friction.coulomb,
        },
        "residual_rms_nm": result.residual_rms,
        "r_squared": result.r_squared,
        "lag1_autocorrelation": result.lag1_autocorrelation,
        "warnings": list(result.warnings),
        "passive_fits": {m.joint: passive_fit(m) for m in result.passive},
    }


#: What a therapist may accept from a session into a new profile version.
ACCEPT_PARTS: tuple[str, ...] = ("stiffness", "crank_friction")


def accepted_parts(record: SessionRecord) -> set[str]:
    """The parts of a session already accepted into a profile version."""
    if record.accepted_parts:
        return set(record.accepted_parts.split(","))
    return {"stiffness"} if record.accepted_version is not None else set()


def _interval(ident: dict[str, Any], name: str) -> str:
    for p in ident.get("parameters", []):
        if p["name"] == name:
            return f" [{p['low']:.3g}, {p['high']:.3g}]"
    return ""


def friction_source(record: SessionRecord) -> str:
    """The provenance of a crank friction accepted from a session (≤ 300 chars)."""
    ident = record.identification or {}
    friction = ident.get("friction", {})
    day = _aware(record.started_at).date().isoformat()
    text = (
        f"measured on {day} from session {record.id} ({record.recording_name}): "
        f"b={friction.get('viscous_nms_per_rad', float('nan')):.3g}"
        f"{_interval(ident, 'viscous')} N·m·s/rad, "
        f"f_c={friction.get('coulomb_nm', float('nan')):.3g}{_interval(ident, 'coulomb')} N·m "
        f"({ident.get('confidence', 0.95):.0%} intervals)"
    )
    return text[:300]


def measured_friction(record: SessionRecord) -> dict[str, Any]:
    """The profile's ``crank_friction`` block of a session's identified friction."""
    friction = (record.identification or {}).get("friction", {})
    return {
        "viscous_nms_per_rad": float(friction.get("viscous_nms_per_rad", float("nan"))),
        "coulomb_nm": float(friction.get("coulomb_nm", float("nan"))),
        "source": friction_source(record),
        "session_record_id": int(record.id or 0) or None,
    }


def acceptance_note(record: SessionRecord, parts: Any = ("stiffness",)) -> str:
    """The change note of a profile version made from a session's identification.

    Args:
        record: The session record.
        parts: What is accepted (:data:`ACCEPT_PARTS`).
    """
    ident = record.identification or {}
    day = _aware(record.started_at).date().isoformat()
    params = {p["name"]: p for p in ident.get("parameters", [])}
    parts = set(parts)
    pieces = []
    if "stiffness" in parts:
        scales = []
        for name, p in params.items():
            if name.startswith("scale_"):
                scales.append(f"{name[6:]} x{p['value']:.3g} [{p['low']:.3g}, {p['high']:.3g}]")
        pieces.append(
            f"stiffness {'; '.join(scales)} ({ident.get('confidence', 0.95):.0%} intervals) "
            f"relative to v{record.patient_version}"
        )
    friction = ident.get("friction", {})
    text = (
        f"crank friction b={friction.get('viscous_nms_per_rad', float('nan')):.3g} N·m·s/rad, "
        f"f_c={friction.get('coulomb_nm', float('nan')):.3g} N·m"
    )
    if "crank_friction" in parts:
        pieces.append(text + " (replaces the device's nominal in simulations)")
    else:
        pieces.append(text + " (not accepted)")
    note = (
        f"measured on {day} from session {record.id} ({record.recording_name}, "
        f"sha256:{record.recording_sha256[:12]}): " + "; ".join(pieces)
    )
    return note[:500]


# ---------------------------------------------------------------------------- recording a session
class RecordingRejected(ValueError):
    """The twin cannot make a session record of this recording or plan (→ 422 naming the field).

    Attributes:
        field: The request field at fault (``file``, ``plan_id``).
        kind: Error type for the API (``value_error``, ``dataset_<reason>``, …).
        ctx: Extra context (``column``, ``le``).
    """

    def __init__(self, field: str, message: str, kind: str = "value_error", **ctx: Any) -> None:
        super().__init__(message)
        self.field = field
        self.kind = kind
        self.ctx = ctx


def store_get(engine: Any, patient_id: str, version: int | None = None) -> Any:
    """The patient version (:func:`patients.store.get_patient`)."""
    from patients import store

    return store.get_patient(engine, patient_id, version)


def plan_snapshot(engine: Any, plan_id: int | None) -> tuple[dict[str, Any] | None, int | None]:
    """``(snapshot, version)`` of a plan as it runs now (``(None, None)`` for no plan).

    Raises:
        RecordingRejected: No such plan (field ``plan_id``).
    """
    from app.models import Plan

    if plan_id is None:
        return None, None
    with Session(engine) as session:
        plan = session.get(Plan, plan_id)
        if plan is None:
            raise RecordingRejected("plan_id", f"plan {plan_id} does not exist")
        snapshot = {
            "name": plan.name,
            "segments": plan.segments,
            "repetitions": plan.repetitions,
            "contact": plan.contact,
        }
        return snapshot, plan.version


def derive_session(
    planner: Any, patient: Any, snapshot: dict[str, Any] | None, raw: bytes, filename: str
) -> tuple[Any, dict[str, Any], dict[str, Any] | None, str | None]:
    """Read a recording and derive its measures and identification (the twin's work).

    Returns:
        ``(dataset, measures, identification or None, identification error or None)``.

    Raises:
        RecordingRejected: Unreadable or too short a recording, crank outside the device's
            range, a recording the twin cannot use.
    """
    from app.planning import profile_from_plan
    from app.uploads import dataset_from_upload
    from twin import TwinError, simulate
    from twin.analysis.identify import DatasetError, identify

    contact = (snapshot or {}).get("contact") or {"kind": "free"}
    try:
        dataset = dataset_from_upload(raw, filename)
    except DatasetError as exc:
        raise RecordingRejected(
            "file", str(exc), "dataset_" + exc.reason, column=exc.column
        ) from exc
    fitted = planner.fitted(patient)
    low, high = fitted.mechanism.reachable_range()
    seen = (float(dataset.crank_angle.min()), float(dataset.crank_angle.max()))
    if seen[0] < low - 0.05 or seen[1] > high + 0.05:
        raise RecordingRejected(
            "file",
            f"crank_angle_rad spans {seen[0]:.4g} to {seen[1]:.4g} rad, outside the crank range "
            f"[{low:.3f}, {high:.3f}] rad of patient {patient.code} v{patient.version}'s fitted "
            "device: wrong patient or device, an encoder zero offset, or degrees",
            "dataset_outside_range",
        )
    try:
        with fitted.lock:  # building tables and simulating use the mechanism's data
            table, _ = planner.tabulated(fitted, contact)
            free, _ = planner.tabulated(fitted, {"kind": "free"})
            planned, planned_error = None, None
            if snapshot is not None:
                profile = profile_from_plan(snapshot["segments"], snapshot["repetitions"])
                low, high = table.theta_range
                theta0 = min(max(float(dataset.crank_angle[0]), low), high)
                try:
                    planned = simulate(table, profile, float(profile.duration), theta0=theta0)
                except TwinError as exc:  # the measures stand without the comparison
                    planned_error = (
                        f"the plan could not be simulated from the measured start: {exc}"
                    )
        measures = derive_measures(
            table, dataset, fitted.rom_deg, fitted.limits, fitted.cuff_labels, planned
        )
        if planned_error:
            measures["planned_error_reason"] = planned_error[:500]
    except TwinError as exc:
        raise RecordingRejected("file", f"the twin cannot use this recording: {exc}") from exc
    identification, ident_error = None, None
    try:
        result = identify(free, dataset, passive=fitted.passive)
        identification = identification_summary(result)
    except DatasetError as exc:
        ident_error = f"{exc.reason}: {exc}"[:500]
    return dataset, measures, identification, ident_error


def record_session(
    engine: Any,
    settings: Any,
    planner: Any,
    user: Any,
    patient_id: str,
    raw: bytes,
    filename: str,
    kind: str,
    plan_id: int | None = None,
    patient_version: int | None = None,
    started_at: datetime | None = None,
    notes: str | None = None,
    request: Any = None,
    stored: tuple[str, str] | None = None,
    recording_info: dict[str, Any] | None = None,
) -> SessionRecord:
    """Make a session record: derive the measures, identify, store the file, insert the row.

    The one path of an uploaded recording (``POST /patients/{id}/sessions``) and of a live
    session's own recording (:mod:`app.live.recorder`, on stop).

    Args:
        engine: The database engine.
        settings: The service settings (data dir, recording cap and retention).
        planner: The app's planner (fitted devices, tables).
        user: Who ran the session (``id``, ``username``).
        patient_id: The patient.
        raw: The recording's bytes (CSV, ``.mcap`` or zipped rosbag2 directory).
        filename: Its name (its suffix picks the reader).
        kind: ``live``, ``replay`` or ``upload`` (:data:`KINDS`).
        plan_id: The plan the session ran (``None``: none).
        patient_version: The patient version it ran against (default: the current one).
        started_at: Start (default: now − the recording's duration).
        notes: Free text kept with the record.
        request: The HTTP request for the audit entry (``None``: none).
        stored: ``(path relative to the data dir, sha256)`` of a recording already written
            under the recordings folder (a live recording): not stored again, kept if the
            record fails.
        recording_info: Facts about how the recording was made, kept in
            ``measures["recording"]`` (a live recording's counts, drops and size cap).

    Returns:
        The stored row.

    Raises:
        RecordingRejected: Unreadable recording, unknown plan, crank outside the device's
            range, a recording the twin cannot use, or one over the size cap.
    """
    patient = store_get(engine, patient_id, patient_version)
    snapshot, plan_version = plan_snapshot(engine, plan_id)
    dataset, measures, identification, ident_error = derive_session(
        planner, patient, snapshot, raw, filename
    )
    if recording_info is not None:
        measures["recording"] = dict(recording_info)
    duration = timedelta(seconds=float(dataset.duration))
    start = _aware(started_at) if started_at is not None else utcnow() - duration
    data_dir = settings.data_dir
    if stored is not None:
        relative, digest = stored
        if len(raw) > settings.recording_max_bytes:
            raise RecordingRejected(
                "file",
                f"the recording is {len(raw)} bytes; EXOTWIN_RECORDING_MAX_BYTES allows ≤ "
                f"{settings.recording_max_bytes}",
                le=settings.recording_max_bytes,
            )
    else:
        try:
            relative, digest = store_recording(
                data_dir, patient.id, filename, raw, settings.recording_max_bytes
            )
        except RecordingTooLarge as exc:
            raise RecordingRejected("file", str(exc), le=settings.recording_max_bytes) from exc
    row = SessionRecord(
        patient_id=patient.id,
        patient_version=patient.version,
        plan_id=plan_id,
        plan_version=plan_version,
        plan_snapshot=snapshot,
        kind=kind,
        user_id=int(user.id or 0),
        username=user.username,
        started_at=start,
        ended_at=start + duration,
        recording_name=filename[:200],
        recording_path=relative,
        recording_sha256=digest,
        recording_bytes=len(raw),
        measures=measures,
        identification=identification,
        identification_error=ident_error,
        notes=notes,
    )
    try:
        _insert(engine, row, request, user)
    except BaseException:
        if stored is None:
            delete_recording_file(data_dir, relative)
        raise
    purge_expired_recordings(engine, data_dir, settings.recording_retention_days)
    return row


def _insert(engine: Any, row: SessionRecord, request: Any, user: Any) -> None:
    """Insert a record with its ``session.record`` audit entry (one transaction)."""
    from app.core import audit
    from app.core.writes import begin_write

    with Session(engine, expire_on_commit=False) as session:
        begin_write(session)
        session.add(row)
        session.flush()
        plan = f" plan {row.plan_id}" if row.plan_id else ""
        audit.record(
            session,
            request,
            user,
            "session.record",
            patient_id=row.patient_id,
            detail=f"session {row.id} ({row.kind}) {row.recording_name} "
            f"sha256:{row.recording_sha256[:16]} v{row.patient_version}{plan}"
            + ("" if row.measures_state == "ready" else f" measures {row.measures_state}"),
            commit=False,
        )
        session.commit()


# ---------------------------------------------------------------------------- off the request path
#: Measures states of a record (:attr:`SessionRecord.measures_state`).
MEASURES_STATES: tuple[str, ...] = ("pending", "ready", "refused", "failed")
#: A job claimed longer ago than this [s] by a process that may be gone is taken again.
JOB_LEASE_S = 600.0


def too_short_reason(duration_s: float) -> str:
    """The measures refused in words for a session shorter than the twin can measure."""
    from twin.analysis.measured import MIN_DURATION_S

    return (
        f"{duration_s:.1f} s recorded: the twin needs at least {MIN_DURATION_S:g} s to "
        "measure a range"
    )


def state_message(row: SessionRecord) -> str:
    """``record #N: measures pending`` / ``… ready`` / ``… refused: <why>`` (for answers)."""
    text = f"record #{row.id}: measures {row.measures_state}"
    if row.measures_state in ("refused", "failed") and row.measures_error:
        text += f": {row.measures_error}"
    return text


def record_pending(
    engine: Any,
    user: Any,
    patient: Any,
    kind: str,
    relative: str,
    digest: str,
    size: int,
    filename: str,
    started_at: datetime,
    ended_at: datetime,
    plan_id: int | None = None,
    notes: str | None = None,
    recording_info: dict[str, Any] | None = None,
    request: Any = None,
    owner: str | None = None,
    duration_s: float | None = None,
) -> SessionRecord:
    """Store a session record now, its measures to follow (:func:`finish_record`).

    The fast part of a replay or a live stop: no twin work, one insert. The recording is
    already under the recordings folder (``relative``, ``digest``, ``size``). A session
    shorter than :data:`twin.analysis.measured.MIN_DURATION_S` is stored ``refused`` at once
    (its file and times kept, the reason in words); any other is ``pending``, claimed by
    ``owner`` (the :class:`RecordJobs` that will finish it).

    Args:
        engine: The database engine.
        user: Who ran the session (``id``, ``username``).
        patient: The patient version it ran against (:class:`patients.model.PatientPublic`).
        kind: ``live`` or ``replay`` (:data:`KINDS`).
        relative: The recording's path relative to the data dir.
        digest: Its sha256.
        size: Its size [bytes].
        filename: The name to show.
        started_at: Start (UTC).
        ended_at: End (UTC).
        plan_id: The plan the session ran (``None``: none).
        notes: Free text kept with the record.
        recording_info: Facts about the recording (``measures["recording"]``).
        request: The HTTP request for the audit entry.
        owner: The job owner's token.
        duration_s: The recording's span [s] (default: end − start; a replay played faster
            than real time gives it).

    Raises:
        RecordingRejected: No such plan.
    """
    snapshot, plan_version = plan_snapshot(engine, plan_id)
    duration = (
        float(duration_s)
        if duration_s is not None
        else (_aware(ended_at) - _aware(started_at)).total_seconds()
    )
    from twin.analysis.measured import MIN_DURATION_S

    short = duration < MIN_DURATION_S
    measures: dict[str, Any] = {"duration_s": round(duration, 4)}
    if recording_info is not None:
        measures["recording"] = dict(recording_info)
    now = utcnow()
    row = SessionRecord(
        patient_id=patient.id,
        patient_version=patient.version,
        plan_id=plan_id,
        plan_version=plan_version,
        plan_snapshot=snapshot,
        kind=kind,
        user_id=int(user.id or 0),
        username=user.username,
        started_at=_aware(started_at),
        ended_at=_aware(ended_at),
        recording_name=filename[:200],
        recording_path=relative,
        recording_sha256=digest,
        recording_bytes=int(size),
        measures=measures,
        identification=None,
        identification_error=too_short_reason(duration) if short else None,
        notes=notes,
        measures_state="refused" if short else "pending",
        measures_error=too_short_reason(duration) if short else None,
        measures_owner=None if short else owner,
        measures_claimed_at=None if short else now,
        measures_ready_at=now if short else None,
    )
    _insert(engine, row, request, user)
    return row


def finish_record(engine: Any, settings: Any, planner: Any, record_id: int, owner: str) -> str:
    """Derive the measures and the identification of a pending record and store them.

    Runs on :class:`RecordJobs`'s thread (or anywhere: it only touches a row ``owner`` has
    claimed). A recording the twin refuses leaves the record ``refused`` with the reason in
    words; an unexpected error (a missing file …) leaves it ``failed``, in words.

    Returns:
        The new state (``ready``, ``refused``, ``failed``; ``skipped`` if the row is gone or
        no longer pending/claimed by ``owner``).
    """
    from twin.analysis.measured import MIN_DURATION_S

    with Session(engine, expire_on_commit=False) as session:
        row = session.get(SessionRecord, record_id)
    if row is None or row.measures_state != "pending" or row.measures_owner != owner:
        return "skipped"
    base = dict(row.measures or {})
    values: dict[str, Any] = {}
    try:
        if row.recording_path is None:
            raise FileNotFoundError("the recording file was removed before it was measured")
        path = recording_path(settings.data_dir, row.recording_path)
        if not path.is_file():
            raise FileNotFoundError(f"the recording file {row.recording_name} is missing")
        raw = path.read_bytes()
        patient = store_get(engine, row.patient_id, row.patient_version)
        _, measures, identification, ident_error = derive_session(
            planner, patient, row.plan_snapshot, raw, path.name
        )
        if "recording" in base:
            measures["recording"] = base["recording"]
        values = {
            "measures": measures,
            "identification": identification,
            "identification_error": ident_error,
            "measures_state": "ready",
            "measures_error": None,
        }
    except RecordingRejected as exc:
        duration = float(base.get("duration_s", 0.0))
        reason = str(exc)
        if exc.kind == "dataset_too_short" and duration < MIN_DURATION_S + 0.5:
            reason = f"{too_short_reason(duration)} ({exc})"
        values = {
            "measures_state": "refused",
            "measures_error": reason[:500],
            "identification_error": reason[:500],
        }
    except Exception as exc:  # the record stays, with the reason
        reason = f"the measures could not be derived: {type(exc).__name__}: {exc}"
        values = {"measures_state": "failed", "measures_error": reason[:500]}
    values["measures_ready_at"] = utcnow()
    from app.core.writes import begin_write

    with Session(engine) as session:
        begin_write(session)
        done: Any = session.execute(
            sa.update(SessionRecord)
            .where(
                col(SessionRecord.id) == record_id,
                col(SessionRecord.measures_state) == "pending",
                col(SessionRecord.measures_owner) == owner,
            )
            .values(**values)
        )
        session.commit()
    return str(values["measures_state"]) if done.rowcount else "skipped"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner_gone(owner: str | None, claimed_at: datetime | None, mine: str, now: datetime) -> bool:
    """Whether a pending record's job owner is gone (so another process may take it)."""
    if owner is None or claimed_at is None:
        return True
    if owner == mine:
        return False
    if (now - _aware(claimed_at)).total_seconds() > JOB_LEASE_S:
        return True
    host, _, rest = owner.partition(":")
    pid_text = rest.partition(":")[0]
    if host == socket.gethostname() and pid_text.isdigit():
        return int(pid_text) == os.getpid() or not _pid_alive(int(pid_text))
    return False


class RecordJobs:
    """The background job that derives the measures of pending session records.

    One thread at a lower CPU priority (:data:`app.planning.SIMULATION_NICE`), so that a
    replay or a live stop answers at once and the measures follow (a few seconds). The job's
    state lives in the database (:attr:`SessionRecord.measures_state`), so a record pending
    when the server stopped is finished at the next start (:meth:`recover`).

    Args:
        engine: The database engine.
        settings: The service settings.
        planner: The app's planner (fitted devices, tables).
    """

    def __init__(self, engine: Any, settings: Any, planner: Any) -> None:
        from concurrent.futures import ThreadPoolExecutor

        from app.planning import _lower_thread_priority

        self.engine = engine
        self.settings = settings
        self.planner = planner
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="exotwin-record", initializer=_lower_thread_priority
        )
        self._futures: dict[int, Any] = {}

    def submit(self, record_id: int) -> None:
        """Finish a pending record claimed by this owner, in the background."""
        self._futures[record_id] = self._executor.submit(
            finish_record, self.engine, self.settings, self.planner, record_id, self.owner
        )

    def wait(self, record_id: int, timeout: float = 60.0) -> str | None:
        """Wait for a submitted job (tests, the CLI); its state, or ``None`` if not here."""
        future = self._futures.get(record_id)
        return None if future is None else str(future.result(timeout))

    def recover(self, now: datetime | None = None) -> list[int]:
        """Claim the pending records whose owner is gone and finish them (at start).

        Returns:
            The ids claimed (their jobs are queued).
        """
        from app.core.writes import begin_write

        now = now or utcnow()
        with Session(self.engine) as session:
            rows = session.exec(
                select(SessionRecord).where(col(SessionRecord.measures_state) == "pending")
            ).all()
            candidates = [
                (int(r.id or 0), r.measures_owner)
                for r in rows
                if _owner_gone(r.measures_owner, r.measures_claimed_at, self.owner, now)
            ]
        claimed: list[int] = []
        for record_id, previous in candidates:
            with Session(self.engine) as session:
                begin_write(session)
                was = (
                    col(SessionRecord.measures_owner).is_(None)
                    if previous is None
                    else col(SessionRecord.measures_owner) == previous
                )
                done: Any = session.execute(
                    sa.update(SessionRecord)
                    .where(
                        col(SessionRecord.id) == record_id,
                        col(SessionRecord.measures_state) == "pending",
                        was,
                    )
                    .values(measures_owner=self.owner, measures_claimed_at=now)
                )
                session.commit()
            if done.rowcount:
                claimed.append(record_id)
                self.submit(record_id)
        return claimed

    def close(self) -> None:
        """Finish the running job; queued ones stay pending for the next start."""
        self._executor.shutdown(wait=True, cancel_futures=True)
