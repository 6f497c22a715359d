"""Health check, limits, the 3D-viewer status and the audit log."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query, Request
from sqlmodel import select

from app.api.deps import CurrentSuperuser, CurrentUser, SessionDep
from app.models import LIMITS, AuditLog, AuditLogPublic

__all__ = ["router"]

router = APIRouter(prefix="/utils", tags=["utils"])


@router.get("/health-check")
def health_check() -> bool:
    """``true`` while the service is up (no sign-in needed)."""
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
            "clients": 0,
            "scene_version": 0,
            "live": False,
            "live_frames": 0,
        }
    return {
        "enabled": True,
        "url": viewer.url,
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
    return [AuditLogPublic.model_validate(r) for r in rows]
