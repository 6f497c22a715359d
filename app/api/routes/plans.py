"""Plans: ordered ramp–hold–release torque segments, repetitions and a contact scenario.

Times in s, torque in N·m, object size in mm, stiffness in N/mm, crank angles in degrees.
Edits carry the ``version`` they are based on; a stale version answers 409.

Roles: every signed-in user reads every plan (clinic-wide sharing); therapists and admins
create plans; a plan is edited, archived, restored and deleted by its owner or an admin
only; deleting needs the plan archived first (``POST /plans/{id}/archive``; archived plans
are hidden from the list unless ``archived=true`` and can be restored). Every change is
audited in the same transaction.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, status
from sqlmodel import func, select

from app.api.deps import CurrentUser, CurrentWriter, SessionDep
from app.core import audit
from app.core.writes import begin_write
from app.models import (
    LIMITS,
    Message,
    Plan,
    PlanCreate,
    PlanPublic,
    PlansPublic,
    PlanUpdate,
    Segment,
    Simulation,
    User,
    utcnow,
)
from app.plans_common import check_plan_owner, plan_duration_s, plan_public, save_plan_edit

__all__ = ["get_plan_or_404", "plan_public", "router"]

router = APIRouter(prefix="/plans", tags=["plans"])

PlanId = Path(ge=1, le=2**62, description="Plan id.")
_RESP: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    404: {"description": "No such plan"},
}


def _check_duration(segments: list[Segment], repetitions: int) -> None:
    duration = plan_duration_s(segments, repetitions)
    limit = LIMITS["plan_duration_s_max"]
    if duration > limit:
        raise HTTPException(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[
                {
                    "loc": ["body", "repetitions"],
                    "msg": (
                        f"plan duration {duration:.3g} s (repetitions × sum of segment "
                        f"durations) exceeds the limit: allowed 0 < duration ≤ {limit:g} s"
                    ),
                    "type": "value_error.plan_duration",
                    "ctx": {"duration_s": duration, "le": limit},
                }
            ],
        )


def get_plan_or_404(session: SessionDep, plan_id: int) -> Plan:
    """The stored plan, or 404."""
    plan = session.get(Plan, plan_id)
    if plan is None:
        raise HTTPException(
            status_code=status.HTTP_404_NOT_FOUND, detail=f"plan {plan_id} does not exist"
        )
    return plan


def _check_owner(plan: Plan, user: User, what: str) -> None:
    check_plan_owner(plan, user, what)


@router.get("/", responses={401: {"description": "Not signed in"}})
def read_plans(
    _: CurrentUser,
    session: SessionDep,
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=100, ge=1, le=500),
    archived: bool = Query(default=False, description="list the archived plans instead"),
) -> PlansPublic:
    """List plans, newest first (active ones, or the archived ones with ``archived=true``)."""
    where = Plan.archived_at.is_not(None) if archived else Plan.archived_at.is_(None)  # type: ignore[union-attr]
    count = session.exec(select(func.count()).select_from(Plan).where(where)).one()
    rows = session.exec(
        select(Plan).where(where).order_by(Plan.id.desc()).offset(skip).limit(limit)  # type: ignore[union-attr]
    ).all()
    out = PlansPublic(data=[plan_public(p) for p in rows], count=count)
    session.commit()  # end the read transaction: no connection held past the handler
    return out


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    responses={401: {"description": "Not signed in"}, 422: {"description": "Bad plan"}},
)
def create_plan(
    body: PlanCreate, request: Request, user: CurrentWriter, session: SessionDep
) -> PlanPublic:
    """Store a new plan (version 1; therapists and admins)."""
    _check_duration(body.segments, body.repetitions)
    begin_write(session)
    plan = Plan(
        name=body.name,
        segments=[s.model_dump() for s in body.segments],
        repetitions=body.repetitions,
        contact=body.contact.model_dump(),
        notes=body.notes,
        owner_id=user.id or 0,
    )
    session.add(plan)
    session.flush()
    audit.record(session, request, user, "plan.create", detail=f"plan {plan.id} v1", commit=False)
    session.commit()
    session.refresh(plan)
    out = plan_public(plan)
    session.commit()
    return out


@router.get("/{plan_id}", responses=_RESP)
def read_plan(_: CurrentUser, session: SessionDep, plan_id: int = PlanId) -> PlanPublic:
    """One plan."""
    out = plan_public(get_plan_or_404(session, plan_id))
    session.commit()
    return out


@router.patch(
    "/{plan_id}",
    responses={**_RESP, 409: {"description": "Edited by someone else (stale version)"}},
)
def update_plan(
    body: PlanUpdate,
    request: Request,
    user: CurrentWriter,
    session: SessionDep,
    plan_id: int = PlanId,
) -> PlanPublic:
    """Edit a plan (owner or admin); ``version`` must be the stored one. A change gets
    version + 1; an edit that changes nothing answers the stored version unchanged."""
    plan = get_plan_or_404(session, plan_id)
    segments = (
        body.segments
        if body.segments is not None
        else [Segment.model_validate(s) for s in plan.segments]
    )
    repetitions = body.repetitions if body.repetitions is not None else plan.repetitions
    _check_duration(segments, repetitions)
    values: dict[str, Any] = {}
    if body.name is not None:
        values["name"] = body.name
    if body.segments is not None:
        values["segments"] = [s.model_dump() for s in body.segments]
    if body.repetitions is not None:
        values["repetitions"] = body.repetitions
    if body.contact is not None:
        values["contact"] = body.contact.model_dump()
    if body.notes is not None:
        values["notes"] = body.notes
    session.commit()
    plan, _ = save_plan_edit(session, request, user, plan_id, body.version, values)
    out = plan_public(plan)
    session.commit()
    return out


def _set_archived(
    request: Request, user: User, session: SessionDep, plan_id: int, archived: bool
) -> PlanPublic:
    begin_write(session)
    plan = get_plan_or_404(session, plan_id)
    _check_owner(plan, user, "archive" if archived else "restore")
    plan.archived_at = utcnow() if archived else None
    session.add(plan)
    audit.record(
        session,
        request,
        user,
        "plan.archive" if archived else "plan.restore",
        detail=f"plan {plan_id}",
        commit=False,
    )
    session.commit()
    out = plan_public(plan)
    session.commit()
    return out


@router.post("/{plan_id}/archive", responses={**_RESP, 403: {"description": "Not the owner"}})
def archive_plan(
    request: Request, user: CurrentWriter, session: SessionDep, plan_id: int = PlanId
) -> PlanPublic:
    """Archive a plan (owner or admin): hidden from the list, restorable, then deletable."""
    return _set_archived(request, user, session, plan_id, True)


@router.post("/{plan_id}/restore", responses={**_RESP, 403: {"description": "Not the owner"}})
def restore_plan(
    request: Request, user: CurrentWriter, session: SessionDep, plan_id: int = PlanId
) -> PlanPublic:
    """Restore an archived plan (owner or admin)."""
    return _set_archived(request, user, session, plan_id, False)


@router.delete(
    "/{plan_id}",
    responses={
        **_RESP,
        403: {"description": "Not the owner or an admin"},
        409: {"description": "Not archived yet"},
    },
)
def delete_plan(
    request: Request, user: CurrentWriter, session: SessionDep, plan_id: int = PlanId
) -> Message:
    """Delete an archived plan and its simulations (owner or admin; audited)."""
    begin_write(session)
    plan = get_plan_or_404(session, plan_id)
    _check_owner(plan, user, "delete")
    if plan.archived_at is None:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail=f"plan {plan_id} is not archived; archive it first "
            f"(POST /api/v1/plans/{plan_id}/archive), then delete",
        )
    sims = session.exec(select(Simulation).where(Simulation.plan_id == plan_id)).all()
    for sim in sims:
        session.delete(sim)
    session.flush()  # simulations first: they reference the plan
    session.delete(plan)
    audit.record(
        session,
        request,
        user,
        "plan.delete",
        detail=f"plan {plan_id} ({plan.name}) and {len(sims)} simulation(s)",
        commit=False,
    )
    session.commit()
    return Message(message=f"plan {plan_id} deleted")
