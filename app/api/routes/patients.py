"""Patients: the versioned profiles of :mod:`patients.store`, behind sign-in and audited.

Every read and change is written to the audit log (who, which patient, when). An edit
names the version it is based on; if someone saved in between the answer is 409 and
nothing is written. Units as in :mod:`patients.model` (mm, deg, N, deg/s).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlmodel import Session

from app.api.deps import CurrentUser, CurrentWriter, SessionDep
from app.core import audit
from patients import store
from patients.model import PatientCreate, PatientPublic, PatientSummary, PatientUpdate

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
) -> PatientsPublic:
    """List patients (latest versions), by clinic code."""
    engine = request.app.state.engine
    rows = store.list_patients(engine, offset=skip, limit=limit)
    count = len(store.list_patients(engine))
    audit.record(session, request, user, "patient.list", detail=f"{len(rows)} patients")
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


@router.get("/{patient_id}", responses=_RESP)
def read_patient(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    patient_id: str = PatientId,
    version: int | None = Query(default=None, ge=1, le=2**31),
) -> PatientPublic:
    """One patient (latest version, or ``version``)."""
    patient = store.get_patient(request.app.state.engine, patient_id, version)
    audit.record(
        session, request, user, "patient.read", patient_id=patient.id, detail=f"v{patient.version}"
    )
    return patient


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
