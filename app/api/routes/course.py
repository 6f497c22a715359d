"""The patient's course: session records, the course view, FHIR R4 and CSV exports (issue 15).

* ``POST /patients/{id}/sessions`` — record a session (therapists, admins): the recording
  (CSV of :mod:`twin.analysis.measured` or a zipped rosbag2 directory), how it ran
  (``live``, ``replay``, ``upload``), the plan and the patient version it ran against, when
  it started; the twin derives the measures and, where the data allow, identifies stiffness
  and crank friction (:mod:`app.session_records`). 201 with the stored record.
* ``GET /patients/{id}/sessions``, ``GET /sessions/{sid}``, ``GET /sessions/{sid}/recording``
  — read (every role).
* ``POST /sessions/{sid}/accept`` — put the identified stiffness and/or crank friction
  (``parts``) into a new profile version ("measured on <date> from session N"; therapists,
  admins; 409 if stale or accepted already, 422 while the measures are pending).
* ``DELETE /sessions/{sid}`` — admins: the record and its recording file.
* ``GET /patients/{id}/course`` — measures over sessions, trend, narrative per session;
  ``…/course/fhir`` (a FHIR R4 Bundle of Observations) and ``…/course.csv``.

Every read and change is audited; a change and its entry are one transaction.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, HTTPException, Path, Request, UploadFile, status
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import event, update
from sqlmodel import Session, select

from app.api.deps import CurrentSuperuser, CurrentUser, CurrentWriter, SessionDep, as_utc
from app.core import audit
from app.core.writes import begin_write
from app.course import course_csv, course_view, fhir_bundle
from app.models import User, utcnow
from app.session_records import (
    RecordingRejected,
    SessionRecord,
    acceptance_note,
    accepted_parts,
    delete_recording_file,
    measured_friction,
    recording_path,
    state_message,
)
from app.session_records import record_session as make_record
from patients import store
from patients.model import CrankFrictionMeasured, PassiveStiffness, PatientUpdate

__all__ = ["AcceptRequest", "SessionRecordPublic", "SessionRecordSummary", "router"]

router = APIRouter(tags=["course"])

PatientId = Path(min_length=1, max_length=64, description="Patient id (UUID).")
SessionId = Path(ge=1, le=2**62, description="Session record id.")
_RESP: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    404: {"description": "No such patient or session"},
}


class SessionRecordSummary(BaseModel):
    """A session record without its measures' detail (for lists)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    patient_id: str
    patient_version: int
    plan_id: int | None
    plan_version: int | None
    kind: str
    username: str
    started_at: datetime
    ended_at: datetime
    recording_name: str
    recording_bytes: int
    recording_sha256: str
    recording_kept: bool = Field(description="False once the retention removed the file")
    identification_error: str | None
    accepted_version: int | None
    accepted_parts: list[str] = Field(
        default_factory=list, description="what was accepted: stiffness, crank_friction"
    )
    measures_state: Literal["pending", "ready", "refused", "failed"] = Field(
        description="ready; pending (derived in the background, seconds); refused (the twin "
        "cannot measure this recording, see measures_error); failed (in words)"
    )
    measures_error: str | None = Field(description="why the measures are refused or failed")
    measures_ready_at: datetime | None
    status: str = Field(description="'record #N: measures pending' / ready / refused: why")


class SessionRecordPublic(SessionRecordSummary):
    """A session record with its measures (deg, N, s) and identification."""

    plan_snapshot: dict[str, Any] | None
    measures: dict[str, Any]
    identification: dict[str, Any] | None
    accepted_at: datetime | None
    accepted_by: str | None
    notes: str | None
    created_at: datetime


class AcceptRequest(BaseModel):
    """Accept a session's identified stiffness and/or crank friction into a new version."""

    model_config = ConfigDict(extra="forbid")

    expected_version: int = Field(
        ge=1, le=2**31, description="the patient version the therapist reviewed against"
    )
    parts: list[Literal["stiffness", "crank_friction"]] = Field(
        default=["stiffness"],
        min_length=1,
        max_length=2,
        description="what to accept: the stiffness (relative to the version the session ran "
        "against: that version must be current), the crank friction (absolute), or both",
    )


def _public(row: SessionRecord, cls: type[SessionRecordSummary] = SessionRecordPublic) -> Any:
    data = row.model_dump()
    data["recording_kept"] = row.recording_path is not None
    data["accepted_parts"] = sorted(accepted_parts(row))
    data["status"] = state_message(row)
    for key in ("started_at", "ended_at", "created_at", "accepted_at", "measures_ready_at"):
        if data.get(key) is not None:
            data[key] = as_utc(data[key])
    return cls.model_validate(data)


def _unprocessable(field: list[str], msg: str, kind: str = "value_error", **ctx: Any):
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": field, "msg": msg, "type": kind, "ctx": ctx}],
    )


def _record(session: Session, session_id: int) -> SessionRecord:
    row = session.get(SessionRecord, session_id)
    if row is None:
        raise HTTPException(status_code=404, detail=f"session record {session_id} does not exist")
    return row


# ---------------------------------------------------------------------------- record
def _run_record(
    request: Request,
    user: User,
    patient_id: str,
    raw: bytes,
    filename: str,
    kind: str,
    plan_id: int | None,
    patient_version: int | None,
    started_at: datetime | None,
    notes: str | None,
) -> SessionRecordPublic:
    state = request.app.state
    try:
        row = make_record(
            state.engine,
            state.settings,
            state.planner,
            user,
            patient_id,
            raw,
            filename,
            kind,
            plan_id,
            patient_version,
            as_utc(started_at) if started_at is not None else None,
            notes,
            request=request,
        )
    except RecordingRejected as exc:
        raise _unprocessable(["body", exc.field], str(exc), exc.kind, **exc.ctx) from exc
    return _public(row)


@router.post(
    "/patients/{patient_id}/sessions",
    status_code=status.HTTP_201_CREATED,
    responses={
        **_RESP,
        403: {"description": "Read-only role"},
        422: {"description": "Bad recording, plan or time (the field is named)"},
    },
)
async def record_session(
    request: Request,
    user: CurrentWriter,
    file: Annotated[
        UploadFile,
        File(
            description="the recording: CSV (time_s, crank_angle_rad, motor_torque_Nm"
            "[, fingertip_force_N]), the .mcap of a rosbag2 session, or a .zip of one "
            "rosbag2 directory"
        ),
    ],
    patient_id: str = PatientId,
    kind: Annotated[Literal["live", "replay", "upload"], Form()] = "upload",
    plan_id: Annotated[int | None, Form(ge=1, le=2**62)] = None,
    patient_version: Annotated[int | None, Form(ge=1, le=2**31)] = None,
    started_at: Annotated[datetime | None, Form()] = None,
    notes: Annotated[str | None, Form(max_length=2000)] = None,
) -> SessionRecordPublic:
    """Store a session with its recording; the twin derives its measures (201)."""
    if started_at is not None:
        earliest, latest = datetime(2000, 1, 1, tzinfo=UTC), utcnow() + timedelta(days=1)
        if not earliest <= as_utc(started_at) <= latest:
            raise _unprocessable(
                ["body", "started_at"],
                f"started_at must lie between {earliest.date()} and tomorrow "
                f"({latest.date()}), UTC",
            )
    limit = request.app.state.settings.recording_max_bytes
    raw = await file.read(limit + 1)
    if len(raw) > limit:
        raise _unprocessable(
            ["body", "file"],
            f"the recording is larger than EXOTWIN_RECORDING_MAX_BYTES = {limit} bytes",
            le=limit,
        )
    return await request.app.state.planner.run(
        _run_record,
        request,
        user,
        patient_id,
        raw,
        file.filename or "recording.csv",
        kind,
        plan_id,
        patient_version,
        started_at,
        notes,
    )


@router.get("/patients/{patient_id}/sessions", responses=_RESP)
def list_sessions(
    request: Request, user: CurrentUser, session: SessionDep, patient_id: str = PatientId
) -> list[SessionRecordSummary]:
    """The patient's session records, oldest first."""
    patient = store.get_patient(request.app.state.engine, patient_id)
    rows = session.exec(
        select(SessionRecord)
        .where(SessionRecord.patient_id == patient.id)
        .order_by(SessionRecord.started_at, SessionRecord.id)  # type: ignore[arg-type]
    ).all()
    audit.record(
        session, request, user, "session.list", patient_id=patient.id, detail=f"{len(rows)}"
    )
    return [_public(r, SessionRecordSummary) for r in rows]


@router.get("/sessions/{session_id}", responses=_RESP)
def read_session(
    request: Request, user: CurrentUser, session: SessionDep, session_id: int = SessionId
) -> SessionRecordPublic:
    """One session record with its measures and identification."""
    row = _record(session, session_id)
    out = _public(row)
    audit.record(
        session, request, user, "session.read", patient_id=row.patient_id, detail=f"{session_id}"
    )
    return out


@router.get(
    "/sessions/{session_id}/recording",
    responses={**_RESP, 410: {"description": "Removed by the retention"}},
)
def read_recording(
    request: Request, user: CurrentUser, session: SessionDep, session_id: int = SessionId
) -> FileResponse:
    """The session's recording file as it was uploaded."""
    row = _record(session, session_id)
    if row.recording_path is None:
        raise HTTPException(
            status_code=status.HTTP_410_GONE,
            detail=f"the recording of session {session_id} was removed by the retention "
            f"(EXOTWIN_RECORDING_RETENTION_DAYS) on {row.recording_purged_at}; its measures stay",
        )
    path = recording_path(request.app.state.settings.data_dir, row.recording_path)
    name, pid = row.recording_name, row.patient_id
    audit.record(
        session, request, user, "session.recording", patient_id=pid, detail=f"{session_id}"
    )
    return FileResponse(path, filename=name, media_type="application/octet-stream")


@router.post(
    "/sessions/{session_id}/accept",
    responses={
        **_RESP,
        403: {"description": "Read-only role"},
        409: {"description": "The patient changed meanwhile, or already accepted"},
        422: {"description": "Nothing identified in this session"},
    },
)
def accept_identification(
    body: AcceptRequest,
    request: Request,
    user: CurrentWriter,
    session: SessionDep,
    session_id: int = SessionId,
) -> dict[str, Any]:
    """Store the session's identified stiffness and/or crank friction as a new patient
    version with provenance ("measured on <date> from session N")."""
    row = _record(session, session_id)
    parts = set(body.parts)
    if row.measures_state != "ready":
        raise _unprocessable(
            ["path", "session_id"],
            f"{state_message(row)}: nothing to accept"
            + (" yet (try again in a few seconds)" if row.measures_state == "pending" else ""),
            "measures_" + row.measures_state,
        )
    if row.identification is None:
        raise _unprocessable(
            ["path", "session_id"],
            f"session {session_id} has no identification: {row.identification_error}",
        )
    done = accepted_parts(row)
    if parts & done:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail=f"session {session_id} was accepted already ({', '.join(sorted(done))} "
            f"in version {row.accepted_version})",
        )
    current = store.get_patient(request.app.state.engine, row.patient_id)
    # the scales are relative to the version the session ran against: only that one
    if "stiffness" in parts and current.version != row.patient_version:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail={
                "message": f"session {session_id} ran against version {row.patient_version}; "
                f"the patient is at version {current.version}: the identified stiffness is "
                "relative to the older version; record a new session to update it (its "
                "crank friction, absolute, may still be accepted alone)",
                "session_version": row.patient_version,
                "current_version": current.version,
            },
        )
    changes: dict[str, Any] = {}
    try:
        if "stiffness" in parts:
            changes["passive"] = PassiveStiffness(**row.identification["passive_fits"])
        if "crank_friction" in parts:
            changes["crank_friction"] = CrankFrictionMeasured(**measured_friction(row))
    except ValidationError as exc:
        raise _unprocessable(
            ["path", "session_id"],
            "the identified value is outside the patient model's range: " + str(exc),
            "identified_out_of_range",
        ) from exc
    note = acceptance_note(row, parts)
    new_version = body.expected_version + 1
    all_parts = ",".join(p for p in ("stiffness", "crank_friction") if p in parts | done)
    session.commit()

    def _mark(sess: Session) -> None:
        sess.execute(
            update(SessionRecord)
            .where(SessionRecord.id == session_id)  # type: ignore[arg-type]
            .values(
                accepted_version=new_version,
                accepted_at=utcnow(),
                accepted_by=user.username,
                accepted_parts=all_parts,
            )
        )

    event.listen(session, "before_commit", _mark, once=True)
    audit.at_commit(
        session,
        request,
        user,
        "session.accept",
        patient_id=row.patient_id,
        detail=f"session {session_id} -> v{new_version} ({', '.join(sorted(parts))})",
    )
    stored = store.update_patient(
        session,
        row.patient_id,
        PatientUpdate(**changes),
        expected_version=body.expected_version,
        changed_by=user.username,
        change_note=note,
    )
    return {"patient": stored.model_dump(mode="json"), "change_note": note}


@router.delete("/sessions/{session_id}", responses={**_RESP, 403: {"description": "Admins only"}})
def delete_session(
    request: Request, user: CurrentSuperuser, session: SessionDep, session_id: int = SessionId
) -> dict[str, Any]:
    """Delete a session record and its recording file (admins)."""
    row = _record(session, session_id)
    relative, pid = row.recording_path, row.patient_id
    session.commit()
    begin_write(session)
    victim = session.get(SessionRecord, session_id)
    if victim is not None:
        session.delete(victim)
    audit.record(
        session,
        request,
        user,
        "session.delete",
        patient_id=pid,
        detail=f"{session_id}",
        commit=False,
    )
    session.commit()
    removed = delete_recording_file(request.app.state.settings.data_dir, relative)
    return {"deleted": session_id, "recording_removed": removed}


# ---------------------------------------------------------------------------- course
def _records(session: Session, patient_id: str) -> list[SessionRecord]:
    return list(
        session.exec(select(SessionRecord).where(SessionRecord.patient_id == patient_id)).all()
    )


@router.get("/patients/{patient_id}/course", responses=_RESP)
def read_course(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    patient_id: str = PatientId,
    joint: Literal["mcp", "pip", "dip"] = "pip",
) -> dict[str, Any]:
    """Measures over sessions, the stiffness trend, and a narrative line per session."""
    patient = store.get_patient(request.app.state.engine, patient_id)
    view = course_view(patient, _records(session, patient.id), joint=joint)
    audit.record(session, request, user, "course.read", patient_id=patient.id)
    return view


@router.get("/patients/{patient_id}/course/fhir", responses=_RESP)
def export_course_fhir(
    request: Request, user: CurrentUser, session: SessionDep, patient_id: str = PatientId
) -> JSONResponse:
    """The patient's measures as a FHIR R4 ``collection`` Bundle of ``Observation``."""
    patient = store.get_patient(request.app.state.engine, patient_id)
    bundle = fhir_bundle(patient, _records(session, patient.id))
    audit.record(
        session,
        request,
        user,
        "course.export",
        patient_id=patient.id,
        detail=f"fhir {len(bundle['entry'])} observations",
    )
    return JSONResponse(bundle, media_type="application/fhir+json")


@router.get("/patients/{patient_id}/course.csv", responses=_RESP)
def export_course_csv(
    request: Request, user: CurrentUser, session: SessionDep, patient_id: str = PatientId
) -> Response:
    """The patient's measures as CSV, one row per session and measure."""
    patient = store.get_patient(request.app.state.engine, patient_id)
    text = course_csv(_records(session, patient.id))
    audit.record(session, request, user, "course.export", patient_id=patient.id, detail="csv")
    return Response(
        text,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="course-{patient.code}.csv"'},
    )
