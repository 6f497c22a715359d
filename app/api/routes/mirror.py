"""Live mirroring in the app: start/stop a live source, the display-rate feed, recorded sessions.

* ``POST /mirror/live/replay`` (multipart: ``patient_id``, ``file`` = a rosbag2 ``.mcap``,
  optional ``simulation_id``, ``speed``, ``topic``, ``crank_joint``): replay a recorded
  session *as live* — played at real time through the mirror, as the ROS bridge would feed
  it, so a clinic can rehearse without the device. ``record=true`` (therapists, admins) keeps
  the bag as a session record (kind ``replay``) when the session stops.
* ``POST /mirror/live/ros`` (JSON): the ROS 2 bridge on the device's topic; 503 with the
  reason when the ``ros`` extra cannot be imported.
* ``POST /mirror/live/stop``, ``GET /mirror/live`` (status, counters, ROS availability). The
  stop stores the session record of a live recording (or a recorded replay) at once —
  ``measures_state: pending`` — and :class:`app.session_records.RecordJobs` derives its
  measures in the background.
* ``GET /mirror/live/stream``: server-sent events at display rate (``rate_hz``, default
  50 Hz): ``session`` (once per session, with the planned overlay), ``state`` (the newest
  mirrored state when a new one exists — device-rate states are decimated, never queued),
  ``status`` (2 Hz: counters, source timing).
* ``POST /mirror/replay`` (multipart): the ``exotwin replay`` comparison of an uploaded bag
  (RMSE, time shift, timing, forces) with decimated measured/predicted series; with
  ``record=true`` (and ``plan_id``) also a session record of the bag (``record`` in the
  answer: "record #N: measures pending").

One live session per server (409 while one runs); every mirror gets its own fitted
``Mechanism`` / ``ReducedDynamics`` built off the event loop. Units at this API: deg,
deg/s, N, N·m, s (``closure_residual_m`` in m, latencies in ms).
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import AsyncIterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import Annotated, Any, Literal

import anyio
from fastapi import APIRouter, Depends, File, Form, HTTPException, Query, Request, UploadFile
from fastapi import status as http
from fastapi.responses import StreamingResponse
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field
from sqlmodel import Session, select

from app.api.deps import AuthContext, CurrentUser, as_utc, get_current_auth
from app.core import audit
from app.core.guard import FormText
from app.core.security import SESSION_COOKIE
from app.live import (
    LiveBusy,
    LiveError,
    LiveManager,
    LiveSession,
    Overlay,
    ReplaySource,
    RosSource,
    RosUnavailable,
    ros_available,
)
from app.live.feed import LiveFeedBus
from app.models import AuthSession, Plan, Simulation, User
from patients import store

__all__ = [
    "DEFAULT_RATE_HZ",
    "MAX_BAG_BYTES",
    "MAX_LIVE_DURATION_S",
    "MAX_RECORDED_DURATION_S",
    "RosStart",
    "router",
]

router = APIRouter(prefix="/mirror", tags=["mirror"])

MAX_BAG_BYTES = 32_000_000
"""Largest accepted upload [bytes] (≈ 4 min of a 1 kHz device)."""
MAX_LIVE_DURATION_S = 3600.0
"""Longest recording replayed as live [s]."""
MAX_RECORDED_DURATION_S = 120.0
"""Longest recording compared offline [s] (the prediction runs the full twin)."""
DEFAULT_RATE_HZ = 50.0
"""Default display rate of the feed [Hz]."""
_STATUS_PERIOD_S = 0.5
_AUTH_RECHECK_S = 15.0
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_CHUNK = 1 << 20

_bearer = HTTPBearer(auto_error=False, description="Token from POST /api/v1/login.")
_cookie = APIKeyCookie(name=SESSION_COOKIE, auto_error=False, description="Session cookie.")
_RESP: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    404: {"description": "No such patient or simulation"},
    409: {"description": "A live session is running (one per server)"},
    422: {"description": "Bad upload or field (the field and allowed range are named)"},
}


class RosStart(BaseModel):
    """Start the ROS 2 bridge as the live source for a patient."""

    patient_id: str = Field(min_length=1, max_length=64, description="Patient id.")
    simulation_id: int | None = Field(
        default=None, ge=1, le=2**62, description="Stored simulation drawn as the plan."
    )
    device_topic: str = Field(
        default="/device/joint_states",
        min_length=2,
        max_length=200,
        pattern=r"^/[A-Za-z0-9_/]+$",
        description="The device's sensor_msgs/JointState topic.",
    )
    crank_joint: str | None = Field(
        default=None,
        max_length=100,
        pattern=r"^[A-Za-z0-9_]+$",
        description="Crank name in the device's message (default: the spec's).",
    )
    reliability: Literal["best_effort", "reliable"] = "best_effort"


def _require_writer(user: User) -> None:
    """403 unless the user may change data (``record=true`` stores a session record)."""
    from app.api.deps import get_current_writer

    try:
        get_current_writer(user)
    except HTTPException as error:
        raise HTTPException(
            http.HTTP_403_FORBIDDEN,
            detail=f"{error.detail}; replay with record=false to only watch or compare",
        ) from error


def _bag_name(file: UploadFile) -> str:
    name = Path(file.filename or "replay.mcap").name
    return name if name.lower().endswith(".mcap") else name + ".mcap"


def _field(field: str, msg: str, **ctx: Any) -> HTTPException:
    return HTTPException(
        status_code=http.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": ["body", field], "msg": msg, "type": "value_error", "ctx": ctx}],
    )


def _manager(request: Request) -> LiveManager:
    return request.app.state.live


def _bus(request: Request) -> LiveFeedBus | None:
    """The cross-worker live feed (PostgreSQL), or ``None`` (SQLite: one worker)."""
    bus = getattr(request.app.state, "live_bus", None)
    return bus if bus is not None and bus.enabled else None


def stream_auth(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    cookie: Annotated[str | None, Depends(_cookie)],
) -> AuthContext:
    """Authenticate like every endpoint, on a short-lived database session (the stream
    must not hold a connection for its lifetime)."""
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        return get_current_auth(request, session, bearer, cookie)


StreamAuth = Annotated[AuthContext, Depends(stream_auth)]


def _still_signed_in(engine: Any, auth_session_id: int) -> bool:
    with Session(engine) as session:
        row = session.get(AuthSession, auth_session_id)
        return row is not None and as_utc(row.expires_at) > datetime.now(UTC)


# ---------------------------------------------------------------------------------- uploads
async def _save_upload(file: UploadFile) -> tuple[Path, Path]:
    """Write the upload to a private temp folder; 422 unless it is an MCAP ≤ the limit.

    Returns:
        ``(folder, file)``; the caller removes the folder.
    """
    folder = Path(tempfile.mkdtemp(prefix="exotwin-bag-"))
    target = folder / "session.mcap"
    size = 0
    try:
        with target.open("wb") as out:
            while chunk := await file.read(_CHUNK):
                size += len(chunk)
                if size > MAX_BAG_BYTES:
                    raise _field(
                        "file",
                        f"the file is larger than {MAX_BAG_BYTES} bytes (allowed ≤ "
                        f"{MAX_BAG_BYTES // 1_000_000} MB)",
                        le=MAX_BAG_BYTES,
                    )
                out.write(chunk)
        with target.open("rb") as inp:
            head = inp.read(len(_MCAP_MAGIC))
        if head != _MCAP_MAGIC:
            raise _field(
                "file",
                "not an MCAP file (a rosbag2 recorded with `ros2 bag record -s mcap`: upload "
                "the .mcap inside the bag folder)",
            )
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder, target


def _read_records(path: Path, topic: str | None) -> tuple[str, list[Any]]:
    """The device messages of an uploaded bag; 422 naming ``file`` or ``topic``."""
    from app.live.replay import BagError, read_joint_states

    def clean(error: Exception) -> str:  # no server paths in answers
        return str(error).replace(str(path), "the uploaded file")

    try:
        found, records = read_joint_states(path, topic)
    except BagError as error:
        field = "topic" if topic is not None and "topic" in str(error) else "file"
        raise _field(field, clean(error)) from error
    except Exception as error:  # a corrupt MCAP: rosbags raises its own errors
        raise _field("file", f"cannot read the bag: {clean(error)}") from error
    if not records:
        raise _field("file", f"the bag has no messages on {found!r}")
    return found, records


def _duration(records: list[Any]) -> float:
    ns = [r.stamp_sec * 1_000_000_000 + r.stamp_nanosec for r in records]
    return (max(ns) - min(ns)) * 1e-9


# ---------------------------------------------------------------------------------- mirrors
def _overlay(engine: Any, simulation_id: int | None, patient_id: str) -> tuple[Overlay | None, Any]:
    """The planned trajectory of a stored simulation of this patient, and its plan contact."""
    if simulation_id is None:
        return None, {"kind": "free"}
    with Session(engine) as session:
        sim = session.get(Simulation, simulation_id)
        if sim is None:
            raise HTTPException(404, detail=f"simulation {simulation_id} does not exist")
        if sim.patient_id != patient_id:
            raise _field(
                "simulation_id",
                f"simulation {simulation_id} belongs to another patient; choose one of "
                f"patient {patient_id}",
            )
        plan = session.get(Plan, sim.plan_id)
        contact = plan.contact if plan is not None else {"kind": "free"}
        s = sim.result["series"]
        keys = (
            "time_s",
            "crank_angle_deg",
            "joint_angles_deg",
            "fingertip_force_n",
            "cuff_force_n",
            "motor_torque_nm",
        )
        series = {k: s[k] for k in keys if k in s}
        return Overlay(simulation_id=sim.id or 0, plan_id=sim.plan_id, series=series), contact


def _build_session(
    request: Request,
    session_id: int,
    patient_id: str,
    simulation_id: int | None,
    source: Any,
    user: User,
) -> LiveSession:
    """Fit a private copy of the patient's device and wrap it in a mirror (blocking)."""
    from app.live.mirror import Mirror
    from app.planning import contact_from_api, fit_patient
    from twin import ReducedDynamics

    engine = request.app.state.engine
    patient = store.get_patient(engine, patient_id)  # 404 via PatientNotFound
    overlay, contact = _overlay(engine, simulation_id, patient_id)
    fitted = fit_patient(patient)  # uncached: this mirror's Pinocchio data are its own
    mech = fitted.mechanism
    dyn = ReducedDynamics(
        mech,
        friction=fitted.friction,
        passive=fitted.passive,
        contact=contact_from_api(contact, mech),
    )
    settings = request.app.state.settings
    if source.kind == "ros" and settings.live_recording:  # the session's own recording
        from app.live.recorder import LiveRecorder
        from app.session_records import new_recording_path

        path = new_recording_path(settings.data_dir, patient.id, f"live-{session_id}.mcap")
        source.recorder = LiveRecorder(path, source.device_topic, settings.recording_max_bytes)
    bag = getattr(source, "record_bag", None)
    if source.kind == "replay" and bag is not None:  # record=true: keep the bag itself
        source.kept = _keep_bag(request.app.state, patient, *bag)
    with Session(engine) as db:
        audit.record(
            db,
            request,
            user,
            f"mirror.{source.kind}",
            patient_id=patient.id,
            detail=f"live session {session_id}, patient v{patient.version}"
            + (f", overlay sim {simulation_id}" if simulation_id else ""),
        )
    return LiveSession(
        id=session_id,
        patient_id=str(patient.id),
        patient_version=int(patient.version),
        label=f"patient {patient.code} · {'replay' if source.kind == 'replay' else 'device'}",
        mirror=Mirror(mech, dyn),
        source=source,
        overlay=overlay,
        cuff_labels=list(fitted.cuff_labels),
        human_joints=tuple(mech.human_joints),
        on_stop=functools.partial(
            _record_live,
            request.app.state,
            SimpleNamespace(id=user.id, username=user.username),
            overlay.plan_id if overlay is not None else None,
        ),
    )


def _keep_bag(state: Any, patient: Any, path: Path, name: str) -> dict[str, Any]:
    """Keep an uploaded bag under the recordings folder for a replay's session record.

    Returns:
        ``relative``, ``sha256``, ``bytes``, ``name``, and ``existing`` (the id of a replay
        record of this patient with the same bag: the bag is not kept twice) or ``None``.
    """
    from app.session_records import RecordingTooLarge, SessionRecord, store_recording

    raw = path.read_bytes()
    digest = hashlib.sha256(raw).hexdigest()
    with Session(state.engine) as db:
        existing = db.exec(
            select(SessionRecord.id).where(
                SessionRecord.patient_id == patient.id,
                SessionRecord.kind == "replay",
                SessionRecord.recording_sha256 == digest,
            )
        ).first()
    info: dict[str, Any] = {"sha256": digest, "bytes": len(raw), "name": name, "existing": None}
    if existing is not None:
        info["existing"] = int(existing)
        return info
    try:
        relative, _ = store_recording(
            state.settings.data_dir, patient.id, name, raw, state.settings.recording_max_bytes
        )
    except RecordingTooLarge as error:  # the replay goes on; the answer says why
        info["refused"] = str(error)
        return info
    info["relative"] = relative
    return info


def _record_outcome(row: Any, recording: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a stop or a replay answers about the session record it made."""
    from app.session_records import state_message

    out: dict[str, Any] = {
        "recorded": True,
        "session_record_id": row.id,
        "measures_state": row.measures_state,
        "message": state_message(row),
    }
    if recording is not None:
        out["recording"] = recording
    return out


def _record_replay(
    state: Any,
    user: Any,
    patient: Any,
    kept: dict[str, Any],
    plan_id: int | None,
    started: datetime,
    ended: datetime,
    duration_s: float,
    notes: str,
    request: Any = None,
) -> dict[str, Any]:
    """The pending session record (kind ``replay``) of a kept bag; its job queued."""
    from app.session_records import RecordingRejected, delete_recording_file, record_pending

    if kept.get("existing") is not None:
        return {
            "recorded": False,
            "session_record_id": kept["existing"],
            "reason": f"this bag is already recorded for this patient as record "
            f"#{kept['existing']} (a replay of the same bag is not recorded twice)",
        }
    if kept.get("refused"):
        return {"recorded": False, "reason": kept["refused"]}
    jobs = state.record_jobs
    try:
        row = record_pending(
            state.engine,
            user,
            patient,
            "replay",
            kept["relative"],
            kept["sha256"],
            kept["bytes"],
            kept["name"],
            started,
            ended,
            plan_id=plan_id,
            notes=notes,
            request=request,
            owner=jobs.owner,
            duration_s=duration_s,
        )
    except RecordingRejected as error:
        delete_recording_file(state.settings.data_dir, kept["relative"])
        return {"recorded": False, "reason": str(error)}
    except BaseException:
        delete_recording_file(state.settings.data_dir, kept["relative"])
        raise
    if row.measures_state == "pending":
        jobs.submit(int(row.id or 0))
    return _record_outcome(row)


def _record_live(
    state: Any, user: Any, plan_id: int | None, session: LiveSession
) -> dict[str, Any] | None:
    """On stop: the session record of a live session's recording (or a replay's bag).

    Fast: the record is stored at once, ``measures_state`` ``pending`` (``refused`` for a
    session shorter than the twin can measure); the measures and the identification follow
    on :class:`app.session_records.RecordJobs`.

    Returns:
        ``None`` (not recorded: a replay without ``record``, or live recording off), else
        ``recorded`` (bool), ``session_record_id``, ``measures_state`` and ``message``
        ("record #N: measures pending") or ``reason``, and the recording's counts.
    """
    from app.session_records import record_pending, store_get

    source = session.source
    kept = getattr(source, "kept", None)
    if kept is not None:  # a replay as live with record=true: the bag itself
        now = time.time()
        played = min(now - session.started_at, source.duration_s / max(source.speed, 1e-9))
        started = datetime.fromtimestamp(session.started_at, UTC)
        patient = store_get(state.engine, session.patient_id, session.patient_version)
        notes = (
            f"replayed as live (session {session.id}) at ×{source.speed:g}: "
            f"{source.fed} of {len(source.records)} messages fed; the measures are the bag's"
        )
        return _record_replay(
            state,
            user,
            patient,
            kept,
            plan_id,
            started,
            datetime.fromtimestamp(session.started_at + max(played, 0.0), UTC),
            source.duration_s,
            notes,
        )
    summary = getattr(source, "recording", None)
    if summary is None:
        error = getattr(source, "recording_error", None)
        return {"recorded": False, "reason": error} if error else None
    info = summary.to_dict()
    if summary.messages == 0:
        return {"recorded": False, "reason": "no device message was accepted", "recording": info}
    settings = state.settings
    relative = summary.path.relative_to(settings.data_dir).as_posix()
    digest = hashlib.sha256()
    with summary.path.open("rb") as handle:
        while block := handle.read(_CHUNK):
            digest.update(block)
    notes = f"live session {session.id} on {source.device_topic}: {summary.messages} messages"
    if summary.dropped:
        notes += f"; {summary.dropped} lost (the recorder's queue was full)"
    span = (summary.last_stamp_s or 0.0) - (summary.first_stamp_s or 0.0)
    if summary.capped:
        notes += (
            f"; the recording stopped at EXOTWIN_RECORDING_MAX_BYTES = {summary.max_bytes} "
            f"bytes after {span:.1f} s, {summary.not_recorded} later messages not recorded"
        )
    first = summary.first_wall_s or session.started_at
    patient = store_get(state.engine, session.patient_id, session.patient_version)
    jobs = state.record_jobs
    from app.session_records import RecordingRejected

    try:
        row = record_pending(
            state.engine,
            user,
            patient,
            "live",
            relative,
            digest.hexdigest(),
            summary.bytes,
            summary.path.name,
            datetime.fromtimestamp(first, UTC),
            datetime.fromtimestamp(first + span, UTC),
            plan_id=plan_id,
            notes=notes,
            recording_info=info,
            owner=jobs.owner,
        )
    except RecordingRejected as error:  # the file stays under recordings/ (named here)
        return {"recorded": False, "reason": str(error), "file": relative, "recording": info}
    if row.measures_state == "pending":
        jobs.submit(int(row.id or 0))
    return _record_outcome(row, info)


async def _start(
    request: Request,
    patient_id: str,
    simulation_id: int | None,
    source: Any,
    user: User,
) -> dict[str, Any]:
    manager = _manager(request)
    bus = _bus(request)
    try:
        session_id = await anyio.to_thread.run_sync(manager.reserve)
        if bus is not None:  # the one slot of the server, across every worker
            try:
                session_id = await anyio.to_thread.run_sync(bus.claim, patient_id)
            except BaseException:
                manager.release()
                raise
    except LiveError as error:
        source.stop()  # removes an uploaded bag
        code = http.HTTP_409_CONFLICT if isinstance(error, LiveBusy) else 503
        raise HTTPException(code, detail=str(error)) from error
    try:
        session = await request.app.state.planner.run(
            _build_session, request, session_id, patient_id, simulation_id, source, user
        )
        await anyio.to_thread.run_sync(manager.activate, session)
    except RosUnavailable as error:
        manager.release()
        raise HTTPException(http.HTTP_503_SERVICE_UNAVAILABLE, detail=str(error)) from error
    except BaseException:
        manager.release()
        source.stop()
        kept = getattr(source, "kept", None)
        if kept is not None and kept.get("relative"):  # the session never ran
            from app.session_records import delete_recording_file

            delete_recording_file(request.app.state.settings.data_dir, kept["relative"])
        raise
    return session.info()


# ---------------------------------------------------------------------------------- routes
@router.get("/live", responses={401: {"description": "Not signed in"}})
def read_live(request: Request, _: CurrentUser) -> dict[str, Any]:
    """The live session (or ``null``), whether ROS is available here, and the limits."""
    session = _manager(request).current()
    ok, reason = ros_available()
    info = session.info() if session is not None else None
    bus = _bus(request)
    if info is None and bus is not None:  # running in another worker
        remote, _state, status = bus.remote()
        if remote is not None:
            info = (status or {}).get("session") or remote.get("session")
    return {
        "session": info,
        "ros": {"available": ok, "reason": reason},
        "limits": {
            "max_bag_bytes": MAX_BAG_BYTES,
            "max_live_duration_s": MAX_LIVE_DURATION_S,
            "max_recorded_duration_s": MAX_RECORDED_DURATION_S,
            "speed_min": 0.1,
            "speed_max": 10.0,
            "rate_hz_default": DEFAULT_RATE_HZ,
        },
    }


@router.post("/live/replay", status_code=http.HTTP_201_CREATED, responses=_RESP)
async def start_replay(
    request: Request,
    user: CurrentUser,
    patient_id: Annotated[FormText, Form(min_length=1, max_length=64)],
    file: Annotated[UploadFile, File(description="rosbag2 .mcap of a device session")],
    simulation_id: Annotated[int | None, Form(ge=1, le=2**62)] = None,
    speed: Annotated[float, Form(ge=0.1, le=10.0, description="× real time")] = 1.0,
    topic: Annotated[FormText | None, Form(min_length=1, max_length=200)] = None,
    crank_joint: Annotated[FormText | None, Form(min_length=1, max_length=100)] = None,
    record: Annotated[
        bool,
        Form(
            description="keep a session record (kind replay) of the bag when the replay "
            "stops; its measures follow in the background (therapists, admins)"
        ),
    ] = False,
) -> dict[str, Any]:
    """Replay an uploaded recording as live (real time × ``speed``) for a patient."""
    if record:
        _require_writer(user)
    current = _manager(request).current()
    if current is not None and current.running:  # fail fast, before reading the upload
        raise HTTPException(
            http.HTTP_409_CONFLICT,
            detail=f"a live session is running (session {current.id}); stop it first",
        )
    folder, path = await _save_upload(file)
    try:
        found, records = await anyio.to_thread.run_sync(_read_records, path, topic)
        duration = _duration(records)
        if duration > MAX_LIVE_DURATION_S:
            raise _field(
                "file",
                f"the recording lasts {duration:.1f} s; allowed ≤ {MAX_LIVE_DURATION_S:g} s",
                le=MAX_LIVE_DURATION_S,
            )
        source = ReplaySource(records, found, speed, crank_joint, cleanup=folder)
        if record:
            source.record_bag = (path, _bag_name(file))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return await _start(request, patient_id, simulation_id, source, user)


@router.post(
    "/live/ros",
    status_code=http.HTTP_201_CREATED,
    responses={**_RESP, 503: {"description": "The ros extra cannot be imported here"}},
)
async def start_ros(body: RosStart, request: Request, user: CurrentUser) -> dict[str, Any]:
    """Mirror the live device through the ROS 2 bridge (needs the ``ros`` extra)."""
    ok, reason = await anyio.to_thread.run_sync(ros_available, True)
    if not ok:
        raise HTTPException(http.HTTP_503_SERVICE_UNAVAILABLE, detail=reason)
    source = RosSource(body.device_topic, body.crank_joint, body.reliability)
    return await _start(request, body.patient_id, body.simulation_id, source, user)


@router.post("/live/stop", responses={401: {"description": "Not signed in"}})
async def stop_live(request: Request, user: CurrentUser) -> dict[str, Any]:
    """Stop the live session (its threads are joined); ``stopped: false`` if none ran."""
    info = await anyio.to_thread.run_sync(_stop, request, user)
    return {"stopped": info is not None, "session": info}


def _stop(request: Request, user: User) -> dict[str, Any] | None:
    info = _manager(request).stop()
    bus = _bus(request)
    if info is not None and bus is not None:
        bus.release(info["id"])  # the slot is free for every worker when this answers
    elif info is None and bus is not None:  # running in another worker: ask it to stop
        remote, _, _ = bus.remote()
        if bus.request_stop() and remote is not None:
            info = remote.get("session")
    if info is not None:
        with Session(request.app.state.engine) as db:
            audit.record(
                db, request, user, "mirror.stop", patient_id=info["patient_id"],
                detail=f"live session {info['id']}",
            )  # fmt: skip
    return info


def _event(name: str, data: dict[str, Any]) -> str:
    return f"event: {name}\ndata: {json.dumps(data, allow_nan=False, separators=(',', ':'))}\n\n"


@router.get(
    "/live/stream",
    responses={
        401: {"description": "Not signed in"},
        200: {"content": {"text/event-stream": {}}, "description": "Server-sent events"},
    },
    response_class=StreamingResponse,
)
async def live_stream(
    request: Request,
    auth: StreamAuth,
    rate_hz: float = Query(default=DEFAULT_RATE_HZ, ge=5.0, le=60.0, description="Hz"),
    max_s: float = Query(default=600.0, ge=1.0, le=3600.0, description="stream lifetime, s"),
) -> StreamingResponse:
    """Server-sent events of the live session at display rate (``EventSource`` reconnects
    after ``max_s``): ``session`` (with the planned ``overlay``), ``state``, ``status``."""
    manager = _manager(request)
    bus = _bus(request)
    engine = request.app.state.engine
    auth_id = auth.auth_session.id or 0

    async def events() -> AsyncIterator[str]:
        loop = asyncio.get_running_loop()
        period = 1.0 / rate_hz
        start = loop.time()
        deadline = start
        next_status = next_auth = start
        shown: int | None = -1
        sent_seq: tuple[Any, Any] | None = None
        yield "retry: 1000\n\n"
        while not manager.closed and loop.time() - start < max_s:
            now = loop.time()
            if now >= next_auth:
                next_auth = now + _AUTH_RECHECK_S
                if not await anyio.to_thread.run_sync(_still_signed_in, engine, auth_id):
                    yield _event("end", {"reason": "signed out or session expired"})
                    return
            session = manager.current()
            remote = state = status = None
            if session is None and bus is not None:  # running in another worker
                remote, state, status = bus.remote()
            if remote is not None:
                sid = (remote.get("session") or {}).get("id")
                if sid != shown:
                    shown, sent_seq = sid, None
                    yield _event("session", remote)
                if state is not None and (sid, state.get("stamp_s")) != sent_seq:
                    sent_seq = (sid, state.get("stamp_s"))
                    yield _event("state", state)
                if now >= next_status:
                    next_status = now + _STATUS_PERIOD_S
                    yield _event(
                        "status",
                        {
                            "session": (status or {}).get("session") or remote.get("session"),
                            "server_time": time.time(),
                        },
                    )
            else:
                sid = session.id if session is not None else None
                if sid != shown:
                    shown, sent_seq = sid, None
                    info = await anyio.to_thread.run_sync(session.info) if session else None
                    overlay = session.overlay.to_dict() if session and session.overlay else None
                    yield _event("session", {"session": info, "overlay": overlay})
                if session is not None:
                    entry = session.latest()
                    if entry is not None and (sid, entry[0].stamp) != sent_seq:
                        sent_seq = (sid, entry[0].stamp)
                        yield _event("state", session.payload(*entry))
                if now >= next_status:
                    next_status = now + _STATUS_PERIOD_S
                    # percentiles over the bridge's latency windows: off the event loop
                    info = await anyio.to_thread.run_sync(session.info) if session else None
                    yield _event("status", {"session": info, "server_time": time.time()})
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:  # fell behind (loaded machine): skip, never queue
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))
        yield _event(
            "end", {"reason": "stream lifetime reached" if not manager.closed else "shutdown"}
        )

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        # which worker process serves this feed (operators, and the two-worker test)
        headers={
            "Cache-Control": "no-store",
            "X-Accel-Buffering": "no",
            "X-Exotwin-Worker": str(os.getpid()),
        },
    )


def _compare(
    request: Request,
    path: Path,
    patient_id: str,
    topic: str | None,
    user: User,
    points: int,
    record: str | None = None,
    plan_id: int | None = None,
) -> dict[str, Any]:
    """Blocking part of ``POST /mirror/replay`` (on the planner pool).

    With ``record`` (the bag's name), a session record (kind ``replay``) of the bag is
    stored once the comparison succeeded; its measures are derived in the background.
    """
    from app.live.mirror import Mirror
    from app.live.replay import BagError, replay_bag
    from app.planning import fit_patient
    from twin import ReducedDynamics, TwinError

    engine = request.app.state.engine
    begun = datetime.now(UTC)
    patient = store.get_patient(engine, patient_id)
    if record is not None and plan_id is not None:
        from app.session_records import RecordingRejected, plan_snapshot

        try:
            plan_snapshot(engine, plan_id)
        except RecordingRejected as error:
            raise _field("plan_id", str(error)) from error
    found, records = _read_records(path, topic)
    duration = _duration(records)
    if duration > MAX_RECORDED_DURATION_S:
        raise _field(
            "file",
            f"the recording lasts {duration:.1f} s; allowed ≤ {MAX_RECORDED_DURATION_S:g} s "
            "here (use `exotwin replay` for longer ones)",
            le=MAX_RECORDED_DURATION_S,
        )
    fitted = fit_patient(patient)
    mech = fitted.mechanism
    mirror = Mirror(mech, ReducedDynamics(mech, friction=fitted.friction, passive=fitted.passive))
    try:
        result = replay_bag(path, mirror, topic=found)
    except (BagError, TwinError) as error:
        raise _field("file", str(error)) from error
    out = result.to_dict(max_points=points)
    report = out["report"]
    report["bag"] = "upload"
    deg = 180.0 / math.pi
    for key in ("crank_rmse", "crank_max_error", "crank_rmse_shifted"):
        value = report.get(key)
        report[f"{key}_deg"] = None if value is None else value * deg
    out["measured"]["crank_angle_deg"] = [a * deg for a in out["measured"].pop("crank_angle")]
    out["predicted"]["crank_angle_deg"] = [a * deg for a in out["predicted"].pop("crank_angle")]
    out["cuff_labels"] = list(fitted.cuff_labels)
    with Session(engine) as db:
        audit.record(
            db, request, user, "mirror.compare", patient_id=patient.id,
            detail=f"recorded session, {report['messages']} messages",
        )  # fmt: skip
    if record is not None:
        kept = _keep_bag(request.app.state, patient, path, record)
        out["record"] = _record_replay(
            request.app.state,
            SimpleNamespace(id=user.id, username=user.username),
            patient,
            kept,
            plan_id,
            begun,
            begun + timedelta(seconds=duration),
            duration,
            f"replayed offline (POST /mirror/replay) by {user.username}: "
            f"{report['messages']} messages compared with the twin",
            request,
        )
    return out


@router.post("/replay", responses={k: v for k, v in _RESP.items() if k != 409})
async def compare_recorded(
    request: Request,
    user: CurrentUser,
    patient_id: Annotated[FormText, Form(min_length=1, max_length=64)],
    file: Annotated[UploadFile, File(description="rosbag2 .mcap of a device session")],
    topic: Annotated[FormText | None, Form(min_length=1, max_length=200)] = None,
    points: Annotated[int, Form(ge=10, le=4000)] = 2000,
    record: Annotated[
        bool,
        Form(
            description="also keep a session record (kind replay) of the bag; the answer's "
            "`record` names it ('record #N: measures pending'), its measures follow in the "
            "background (therapists, admins)"
        ),
    ] = False,
    plan_id: Annotated[
        int | None, Form(ge=1, le=2**62, description="the plan the session ran (with record)")
    ] = None,
) -> dict[str, Any]:
    """``exotwin replay`` for an uploaded bag: the mirror's path, then measured vs the twin
    simulated from the first sample under the recorded torques (RMSE [deg], time shift [s],
    rate, rejections, peak forces) and the decimated series (s, deg, N)."""
    if record:
        _require_writer(user)
    folder, path = await _save_upload(file)
    try:
        return await request.app.state.planner.run(
            _compare,
            request,
            path,
            patient_id,
            topic,
            user,
            points,
            _bag_name(file) if record else None,
            plan_id,
        )
    finally:
        shutil.rmtree(folder, ignore_errors=True)
