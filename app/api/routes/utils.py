"""Health check (database writable), limits, the 3D-viewer status and the audit log
(admins: read, and export as CSV or JSON; nobody can edit it)."""

from __future__ import annotations

import csv
import io
import json
from typing import Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from sqlmodel import Session, select

from app.api.deps import CurrentSuperuser, CurrentUser, SessionDep
from app.models import LIMITS, AuditLog, AuditLogPublic

__all__ = ["router"]

router = APIRouter(prefix="/utils", tags=["utils"])


def database_writable(engine: Any) -> tuple[bool, str]:
    """``(True, "")`` when the database accepts a write (a row inserted and rolled back)."""
    from sqlalchemy import insert

    from app.core.writes import begin_write
    from app.models import LoginAttempt, utcnow

    try:
        with Session(engine) as session:
            begin_write(session)
            session.execute(insert(LoginAttempt).values(key="health-check", at=utcnow()))
            session.rollback()
        return True, ""
    except Exception as exc:  # the message goes to the operator, not a patient record
        return False, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"


@router.get("/health-check", responses={503: {"description": "Database not writable"}})
def health_check(request: Request) -> Any:
    """``true`` while the service is up and its database accepts writes (no sign-in
    needed); 503 with the reason otherwise."""
    ok, reason = database_writable(request.app.state.engine)
    if not ok:
        return JSONResponse(
            status_code=503,
            content={
                "detail": f"database not writable ({reason}); check the data folder "
                "permissions / disk space or the database server"
            },
        )
    return True


@router.get("/limits")
def read_limits() -> dict[str, float]:
    """Hard bounds of plans and simulations (units in the key names)."""
    return dict(LIMITS)


@router.get("/viewer", responses={401: {"description": "Not signed in"}})
def read_viewer(request: Request, _: CurrentUser) -> dict[str, Any]:
    """Status of the viser 3D view: URL to embed, connected browsers, scene version, and
    whether it follows a live session (frames drawn from it so far)."""
    viewer = request.app.state.viewer
    if viewer is None or not viewer.running:
        return {
            "enabled": False,
            "url": None,
            "access_url": None,
            "clients": 0,
            "scene_version": 0,
            "live": False,
            "live_frames": 0,
        }
    return {
        "enabled": True,
        "url": viewer.url,
        # the page to embed, with this server's secret: the 3D view refuses requests without
        # it and websockets from other origins
        "access_url": viewer.access_url,
        "clients": viewer.client_count(),
        "scene_version": viewer.scene_version,
        "live": viewer.live,  # following a live session (app.live)
        "live_frames": viewer.live_frames,
    }


@router.get(
    "/audit",
    responses={401: {"description": "Not signed in"}, 403: {"description": "Not superuser"}},
)
def read_audit(
    _: CurrentSuperuser,
    session: SessionDep,
    patient_id: str | None = Query(default=None, max_length=64),
    limit: int = Query(default=200, ge=1, le=2000),
) -> list[AuditLogPublic]:
    """Newest audit entries first, optionally for one patient (superusers only)."""
    stmt = select(AuditLog)
    if patient_id is not None:
        stmt = stmt.where(AuditLog.patient_id == patient_id)
    rows = session.exec(stmt.order_by(AuditLog.id.desc()).limit(limit)).all()  # type: ignore[union-attr]
    out = [AuditLogPublic.model_validate(r, from_attributes=True) for r in rows]
    session.commit()
    return out


_AUDIT_FIELDS = ("id", "at", "user_id", "username", "action", "patient_id", "detail", "client_ip")


@router.get(
    "/audit/export",
    responses={
        401: {"description": "Not signed in"},
        403: {"description": "Admins only"},
        200: {"content": {"text/csv": {}, "application/json": {}}, "description": "export"},
    },
    response_class=Response,
)
def export_audit(
    request: Request,
    admin: CurrentSuperuser,
    session: SessionDep,
    format: Literal["csv", "json"] = Query(default="csv"),
    patient_id: str | None = Query(default=None, max_length=64),
) -> Response:
    """The whole audit log, oldest first, as CSV or JSON (admins only; the export is
    itself audited)."""
    from app.core import audit

    stmt = select(AuditLog)
    if patient_id is not None:
        stmt = stmt.where(AuditLog.patient_id == patient_id)
    rows = [
        AuditLogPublic.model_validate(r, from_attributes=True).model_dump(mode="json")
        for r in session.exec(stmt.order_by(AuditLog.id)).all()  # type: ignore[arg-type]
    ]
    audit.record(
        session,
        request,
        admin,
        "audit.export",
        patient_id=patient_id,
        detail=f"{len(rows)} entries as {format}",
    )
    if format == "json":
        return Response(
            json.dumps(rows, ensure_ascii=False),
            media_type="application/json",
            headers={"Content-Disposition": 'attachment; filename="exotwin-audit.json"'},
        )
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=_AUDIT_FIELDS)
    writer.writeheader()
    for row in rows:
        # a spreadsheet must not run a cell as a formula
        writer.writerow(
            {k: ("'" + v if isinstance(v, str) and v[:1] in "=+-@" else v) for k, v in row.items()}
        )
    return Response(
        buffer.getvalue(),
        media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="exotwin-audit.csv"'},
    )
