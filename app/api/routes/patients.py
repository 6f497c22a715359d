"""Patients: the versioned profiles of :mod:`patients.store`, behind sign-in and audited.

Every read and change is written to the audit log (who, which patient, when). An edit
names the version it is based on; if someone saved in between the answer is 409 and
nothing is written. Units as in :mod:`patients.model` (mm, deg, N, deg/s).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

import anyio
import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlmodel import Session, col

from app.api.deps import (
    READ_SECURITY,
    READER_COLUMNS,
    CurrentSuperuser,
    CurrentUser,
    CurrentWriter,
    SessionDep,
    authenticate_read_row,
    authenticate_reader,
    is_admin,
    read_credentials,
    reader_statement,
)
from app.core import audit
from app.models import User
from app.patient_deletion import PatientDeleteRefused, delete_patient
from patients import store
from patients.errors import PatientNotFound
from patients.model import PatientCreate, PatientPublic, PatientSummary, PatientUpdate
from patients.tables import PatientRow

__all__ = ["PatientEdit", "PatientsPublic", "router"]

router = APIRouter(prefix="/patients", tags=["patients"])

PatientId = Path(min_length=1, max_length=64, description="Patient id (UUID).")
_RESP: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    404: {"description": "No such patient"},
}


class PatientEdit(BaseModel):
    """A change to a patient, based on ``version`` (the version the user saw)."""

    model_config = ConfigDict(extra="forbid")

    version: int = Field(ge=1, le=2**31, description="version the change is based on")
    change_note: str | None = Field(default=None, max_length=500, description="why")
    changes: PatientUpdate


class PatientsPublic(BaseModel):
    """The patient list (latest version of each)."""

    data: list[PatientSummary]
    count: int


def _unprocessable(exc: ValidationError, prefix: tuple[str, ...]) -> HTTPException:
    errors = [
        {"loc": [*prefix, *map(str, e["loc"])], "msg": e["msg"], "type": e["type"]}
        for e in exc.errors()
    ]
    return HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=errors)


@router.get("/", responses={401: {"description": "Not signed in"}})
def read_patients(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=200, ge=1, le=1000),
    archived: bool = Query(default=False, description="list the archived patients instead"),
) -> PatientsPublic:
    """List patients (latest versions), by clinic code: the active ones, or the archived
    ones with ``archived=true``."""
    engine = request.app.state.engine
    rows = store.list_patients(engine, offset=skip, limit=limit, archived=archived)
    count = store.count_patients(engine, archived=archived)
    audit.record(
        session,
        request,
        user,
        "patient.list",
        detail=f"{len(rows)} {'archived ' if archived else ''}patients",
    )
    return PatientsPublic(data=rows, count=count)


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    responses={
        401: {"description": "Not signed in"},
        409: {"description": "Clinic code taken"},
        422: {"description": "Bad profile"},
    },
)
def create_patient(
    body: PatientCreate, request: Request, user: CurrentWriter, session: SessionDep
) -> PatientPublic:
    """Store a new patient profile (version 1; therapists and admins)."""
    import sqlalchemy as sa
    from sqlmodel import col

    from patients.tables import PatientRow

    def _new_id(sess: Session) -> str | None:
        return sess.execute(
            sa.select(col(PatientRow.id)).where(col(PatientRow.code) == body.code)
        ).scalar()

    session.commit()
    audit.at_commit(session, request, user, "patient.create", resolve_patient=_new_id)
    return store.create_patient(session, body, changed_by=user.username)


#: Serialised patient versions by (patient id, version). A stored version never changes
#: (``patient_version`` rows are immutable), so the cache needs no invalidation.
_JSON_CACHE: OrderedDict[tuple[str, int], bytes] = OrderedDict()
_JSON_CACHE_SIZE = 2048
_JSON_CACHE_LOCK = threading.Lock()


def _cached_json(patient_id: str, version: int) -> bytes | None:
    key = (patient_id, version)
    with _JSON_CACHE_LOCK:
        cached = _JSON_CACHE.get(key)
        if cached is not None:
            _JSON_CACHE.move_to_end(key)
        return cached


def _version_json(session: Session, patient_id: str, version: int) -> bytes:
    """The JSON bytes of one stored patient version, from the cache when it is there.

    Raises:
        PatientNotFound: no such patient or version.
    """
    cached = _cached_json(patient_id, version)
    if cached is not None:
        return cached
    body = store.get_patient(session, patient_id, version).model_dump_json().encode()
    with _JSON_CACHE_LOCK:
        _JSON_CACHE[(patient_id, version)] = body
        while len(_JSON_CACHE) > _JSON_CACHE_SIZE:
            _JSON_CACHE.popitem(last=False)
    return body


def _patient_json(session: Session, patient_id: str, version: int | None) -> tuple[int, bytes]:
    """``(version, JSON bytes)`` of one patient version, from the cache when it is there."""
    if version is None:
        current = session.execute(
            sa.select(col(PatientRow.current_version)).where(col(PatientRow.id) == patient_id)
        ).scalar_one_or_none()
        if current is None:
            raise PatientNotFound(patient_id)
        version = int(current)
    return version, _version_json(session, patient_id, version)


#: The read's sign-in check and the patient's latest version number in one query.
_READ_STATEMENT = reader_statement(
    sa.select(col(PatientRow.current_version))
    .where(col(PatientRow.id) == sa.bindparam("patient_id"))
    .scalar_subquery()
)


@router.get(
    "/{patient_id}",
    response_model=PatientPublic,
    responses={**_RESP, 304: {"description": "Not modified (If-None-Match)"}},
    openapi_extra=READ_SECURITY,
)
async def read_patient(
    request: Request,
    patient_id: str = PatientId,
    version: int | None = Query(default=None, ge=1, le=2**31),
) -> Response:
    """One patient (latest version, or ``version``).

    The answer carries ``ETag: "<id>.v<version>"``; a request with that ``If-None-Match``
    gets 304 without a body (still audited). The sign-in check and the version pointer are
    one query on one pooled connection (no transaction on PostgreSQL), the stored version's
    JSON is cached per process (versions are immutable); the audit entry is committed (group
    commit with concurrent reads, :class:`app.core.audit.ReadAuditBatcher`) before the
    answer is sent, waited for on the event loop, not on a request thread.
    """
    user, found, body = await anyio.to_thread.run_sync(_read_patient, request, patient_id, version)
    # answered only once its audit entry is committed (shared with concurrent reads)
    await request.app.state.read_audit.record_async(
        audit.entry_values(request, user, "patient.read", patient_id=patient_id, detail=f"v{found}")
    )
    etag = f'"{patient_id}.v{found}"'
    headers = {"ETag": etag}
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return Response(content=body, media_type="application/json", headers=headers)


def _read_patient(request: Request, patient_id: str, version: int | None) -> tuple[Any, int, bytes]:
    engine = request.app.state.engine
    with engine.connect() as conn:
        if engine.dialect.name == "postgresql":
            # a read needs no transaction: no BEGIN/COMMIT round trips (READ COMMITTED
            # statements see the latest commits either way)
            conn.execution_options(isolation_level="AUTOCOMMIT")
        signed_in = authenticate_read_row(
            request, conn, _READ_STATEMENT, {"patient_id": patient_id}
        )
        if signed_in is not None:
            reader, row = signed_in
            current = row[READER_COLUMNS]
            if current is None:
                raise PatientNotFound(patient_id)
            found = int(current) if version is None else version
            body = _cached_json(patient_id, found)
            if body is None:
                with Session(bind=conn, expire_on_commit=False) as session:
                    body = _version_json(session, patient_id, found)
            return reader, found, body
    # an expired session or an inactive user: the full check deletes it and says why (401)
    with Session(engine, expire_on_commit=False) as session:
        user = authenticate_reader(request, session, *read_credentials(request))
        found, body = _patient_json(session, patient_id, version)
        session.commit()
    return user, found, body


@router.get("/{patient_id}/history", responses=_RESP)
def read_patient_history(
    request: Request, user: CurrentUser, session: SessionDep, patient_id: str = PatientId
) -> list[PatientPublic]:
    """Every stored version of a patient, oldest first."""
    versions = store.patient_history(request.app.state.engine, patient_id)
    audit.record(session, request, user, "patient.history", patient_id=patient_id)
    return versions


def _show_range(request: Request, patient_id: str, user: Any) -> dict[str, Any]:
    viewer = request.app.state.viewer
    if viewer is None or not viewer.running:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail="the 3D view is not running (EXOTWIN_VIEWER_ENABLED=false)",
        )
    engine = request.app.state.engine
    patient = store.get_patient(engine, patient_id)
    with Session(engine, expire_on_commit=False) as session:
        audit.record(session, request, user, "patient.view", patient_id=patient.id)
    scene = request.app.state.planner.range_scene(
        patient, f"patient {patient.code} v{patient.version} · fitted device, range within ROM"
    )
    viewer.show(scene)
    return {"url": viewer.url, "scene_version": viewer.scene_version, "frames": len(scene.time_s)}


@router.post(
    "/{patient_id}/view",
    responses={**_RESP, 409: {"description": "3D view not running"}},
)
async def show_patient_in_viewer(
    request: Request, user: CurrentUser, patient_id: str = PatientId
) -> dict[str, Any]:
    """Show the patient-fitted mechanism in the 3D view, sweeping its range within the ROM."""
    return await request.app.state.planner.run(_show_range, request, patient_id, user)


@router.patch(
    "/{patient_id}",
    responses={
        **_RESP,
        409: {"description": "Edited by someone else (stale version) or clinic code taken"},
        422: {"description": "Bad change"},
    },
)
def update_patient(
    body: PatientEdit,
    request: Request,
    user: CurrentWriter,
    session: SessionDep,
    patient_id: str = PatientId,
) -> PatientPublic:
    """Save a change as a new version if ``version`` is still the latest (else 409;
    therapists and admins). The audit entry is written in the same transaction."""
    session.commit()
    audit.at_commit(
        session,
        request,
        user,
        "patient.update",
        patient_id=patient_id,
        detail=f"v{body.version} -> v{body.version + 1}: "
        + ", ".join(sorted(body.changes.model_fields_set)),
    )
    try:
        return store.update_patient(
            session,
            patient_id,
            body.changes,
            expected_version=body.version,
            changed_by=user.username,
            change_note=body.change_note,
        )
    except ValidationError as exc:
        raise _unprocessable(exc, ("body", "changes")) from exc


def _set_archived(
    request: Request, user: User, session: Session, patient_id: str, archived: bool
) -> store.PatientArchiveState:
    what = "archive" if archived else "restore"
    # the owner (who saved version 1) never changes, so checking before the write is exact
    state = store.archive_state(session, patient_id)
    if state.created_by != user.username and not is_admin(user):
        raise HTTPException(
            status_code=status.HTTP_403_FORBIDDEN,
            detail=(
                f"only the patient's owner ({state.created_by!r}, who created it) or an "
                f"admin may {what} patient {state.code}"
            ),
        )
    session.commit()
    audit.at_commit(
        session,
        request,
        user,
        "patient.archive" if archived else "patient.restore",
        patient_id=patient_id,
    )
    return store.archive_patient(session, patient_id, archived=archived, changed_by=user.username)


_ARCHIVE_RESP: dict[int | str, dict[str, Any]] = {
    **_RESP,
    403: {"description": "Neither the patient's owner nor an admin (or read-only)"},
}


@router.post("/{patient_id}/archive", responses=_ARCHIVE_RESP)
def archive_patient(
    request: Request, user: CurrentWriter, session: SessionDep, patient_id: str = PatientId
) -> store.PatientArchiveState:
    """Archive a patient (owner — who created it — or admin; audited): hidden from the
    default list, still readable by id with every version, plan and simulation; restorable."""
    return _set_archived(request, user, session, patient_id, True)


@router.post("/{patient_id}/restore", responses=_ARCHIVE_RESP)
def restore_patient(
    request: Request, user: CurrentWriter, session: SessionDep, patient_id: str = PatientId
) -> store.PatientArchiveState:
    """Restore an archived patient to the list (owner or admin; audited)."""
    return _set_archived(request, user, session, patient_id, False)


@router.delete(
    "/{patient_id}",
    responses={
        **_RESP,
        403: {"description": "Admins only"},
        409: {"description": "Not archived (archive it first), or a live session runs for it"},
    },
)
def delete_patient_route(
    request: Request, user: CurrentSuperuser, session: SessionDep, patient_id: str = PatientId
) -> dict[str, Any]:
    """Delete an archived patient for good (admins; audited in the same transaction): its
    versions, session records, simulations and recording files. Plans stay (they name no
    patient). Not archived, or a live session running for it: 409, nothing deleted."""
    try:
        done = delete_patient(
            session, request.app.state.settings.data_dir, patient_id, user, request
        )
    except PatientDeleteRefused as exc:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from exc
    with _JSON_CACHE_LOCK:
        for key in [k for k in _JSON_CACHE if k[0] == patient_id]:
            del _JSON_CACHE[key]
    return {
        "deleted": patient_id,
        "code": done.code,
        "versions": done.versions,
        "sessions": done.sessions,
        "simulations": done.simulations,
        "recordings_removed": done.recordings,
    }
