"""Plans: ordered ramp–hold–release torque segments, repetitions and a contact scenario.

Times in s, torque in N·m, object size in mm, stiffness in N/mm, crank angles in degrees.
Edits carry the ``version`` they are based on; a stale version answers 409.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, status
from sqlalchemy import update
from sqlmodel import func, select

from app.api.deps import CurrentUser, SessionDep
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
    utcnow,
)
from app.plans_common import plan_duration_s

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


def plan_public(plan: Plan) -> PlanPublic:
    """API view of a stored plan."""
    return PlanPublic.model_validate(
        {
            "id": plan.id,
            "name": plan.name,
            "segments": plan.segments,
            "repetitions": plan.repetitions,
            "contact": plan.contact,
            "notes": plan.notes,
            "version": plan.version,
            "owner_id": plan.owner_id,
            "duration_s": plan_duration_s(plan.segments, plan.repetitions),
            "created_at": plan.created_at,
            "updated_at": plan.updated_at,
        }
    )


def get_plan_or_404(session: SessionDep, plan_id: int) -> Plan:
    """The stored plan, or 404."""
    plan = session.get(Plan, plan_id)
    if plan is None:
        raise HTTPException(
            status_code=status.HTTP_404_NOT_FOUND, detail=f"plan {plan_id} does not exist"
        )
    return plan


@router.get("/", responses={401: {"description": "Not signed in"}})
def read_plans(
    _: CurrentUser,
    session: SessionDep,
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=100, ge=1, le=500),
) -> PlansPublic:
    """List plans, newest first."""
    count = session.exec(select(func.count()).select_from(Plan)).one()
    rows = session.exec(select(Plan).order_by(Plan.id.desc()).offset(skip).limit(limit)).all()  # type: ignore[union-attr]
    return PlansPublic(data=[plan_public(p) for p in rows], count=count)


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    responses={401: {"description": "Not signed in"}, 422: {"description": "Bad plan"}},
)
def create_plan(body: PlanCreate, user: CurrentUser, session: SessionDep) -> PlanPublic:
    """Store a new plan (version 1)."""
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
    session.commit()
    session.refresh(plan)
    return plan_public(plan)


@router.get("/{plan_id}", responses=_RESP)
def read_plan(_: CurrentUser, session: SessionDep, plan_id: int = PlanId) -> PlanPublic:
    """One plan."""
    return plan_public(get_plan_or_404(session, plan_id))


@router.patch(
    "/{plan_id}",
    responses={**_RESP, 409: {"description": "Edited by someone else (stale version)"}},
)
def update_plan(
    body: PlanUpdate, _: CurrentUser, session: SessionDep, plan_id: int = PlanId
) -> PlanPublic:
    """Edit a plan; ``version`` must be the stored one, the result gets version + 1."""
    begin_write(session)
    plan = get_plan_or_404(session, plan_id)
    if body.version != plan.version:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail={
                "message": (
                    f"plan {plan_id} was changed by someone else: your edit is based on "
                    f"version {body.version}, the stored version is {plan.version}; reload"
                ),
                "expected_version": body.version,
                "current_version": plan.version,
            },
        )
    segments = (
        body.segments
        if body.segments is not None
        else [Segment.model_validate(s) for s in plan.segments]
    )
    repetitions = body.repetitions if body.repetitions is not None else plan.repetitions
    _check_duration(segments, repetitions)
    # Compare-and-set on the version so two concurrent writers cannot both win.
    updates: dict[str, Any] = {"version": plan.version + 1, "updated_at": utcnow()}
    if body.name is not None:
        updates["name"] = body.name
    if body.segments is not None:
        updates["segments"] = [s.model_dump() for s in body.segments]
    if body.repetitions is not None:
        updates["repetitions"] = body.repetitions
    if body.contact is not None:
        updates["contact"] = body.contact.model_dump()
    if body.notes is not None:
        updates["notes"] = body.notes
    result = session.execute(
        update(Plan).where(Plan.id == plan_id, Plan.version == body.version).values(**updates)
    )
    if result.rowcount != 1:
        session.rollback()
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail={
                "message": f"plan {plan_id} was changed concurrently; reload",
                "expected_version": body.version,
                "current_version": None,
            },
        )
    session.commit()
    session.refresh(plan)
    return plan_public(plan)


@router.delete("/{plan_id}", responses=_RESP)
def delete_plan(_: CurrentUser, session: SessionDep, plan_id: int = PlanId) -> Message:
    """Delete a plan and its simulations."""
    begin_write(session)
    plan = get_plan_or_404(session, plan_id)
    for sim in session.exec(select(Simulation).where(Simulation.plan_id == plan_id)).all():
        session.delete(sim)
    session.flush()  # simulations first: they reference the plan
    session.delete(plan)
    session.commit()
    return Message(message=f"plan {plan_id} deleted")
