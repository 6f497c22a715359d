"""Plan helpers shared by the route modules (kept out of ``app/api/routes/`` so that no route
module imports another one): the API view of a plan and the one version-checked write that
``PATCH /plans/{id}`` and ``POST /plans/goal`` both use.

Plan history rules (issue 12): a new version only when something changed (saving the same
plan again answers the stored version), a stale ``version`` is a 409 that keeps nothing from
the caller's edit (the page keeps it to reapply), and an archived plan is restored before it
is edited.
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException, Request, status
from sqlalchemy import update
from sqlmodel import Session, col

from app.core import audit
from app.core.writes import begin_write, rows_matched
from app.models import Plan, PlanPublic, Segment, User, utcnow

__all__ = [
    "PLAN_FIELDS",
    "check_plan_owner",
    "plan_duration_s",
    "plan_label",
    "plan_public",
    "plan_snapshot",
    "save_plan_edit",
]

#: The stored fields of a plan that make up a version (an edit that changes none of them
#: keeps the version).
PLAN_FIELDS = ("name", "segments", "repetitions", "contact", "notes")


def plan_duration_s(segments: list[dict[str, Any]] | list[Segment], repetitions: int) -> float:
    """Total plan duration [s] (repetitions × Σ segment durations), without float noise
    (rounded to 1 µs: ``3.5326`` and not ``3.5326000000000004``)."""
    total = 0.0
    for seg in segments:
        s = seg if isinstance(seg, Segment) else Segment.model_validate(seg)
        total += s.duration_s
    return round(total * repetitions, 6)


def plan_label(name: str, version: int, duration_s: float) -> str:
    """The label a run keeps of the plan version it ran: ``"PIP 60 · v2 · 9 s"``.

    Args:
        name: Plan name at that version.
        version: Plan version.
        duration_s: Plan duration [s] (shown with at most 2 decimals).
    """
    return f"{name} · v{version} · {float(f'{duration_s:.2f}'):g} s"


def plan_snapshot(plan: Plan) -> dict[str, Any]:
    """What a run stores of the plan version it ran (name, version, label, segments,
    repetitions, contact, notes): renaming or editing the plan later changes none of it."""
    duration = plan_duration_s(plan.segments, plan.repetitions)
    return {
        "id": plan.id,
        "name": plan.name,
        "version": plan.version,
        "label": plan_label(plan.name, plan.version, duration),
        "duration_s": duration,
        "segments": plan.segments,
        "repetitions": plan.repetitions,
        "contact": plan.contact,
        "notes": plan.notes,
    }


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
            "archived_at": plan.archived_at,
        }
    )


def check_plan_owner(plan: Plan, user: User, what: str) -> None:
    """403 unless ``user`` owns ``plan`` or is an admin (``what``: "edit", "archive", …)."""
    if plan.owner_id != user.id and not (user.role == "admin" or user.is_superuser):
        raise HTTPException(
            status_code=status.HTTP_403_FORBIDDEN,
            detail=(
                f"only the plan's owner (user {plan.owner_id}) or an admin may {what} "
                f"plan {plan.id}"
            ),
        )


def _conflict(plan_id: int, name: str, expected: int | None, current: int | None) -> HTTPException:
    now = f"the stored one is version {current}" if current is not None else "it changed"
    return HTTPException(
        status_code=status.HTTP_409_CONFLICT,
        detail={
            "message": f"plan “{name}” was changed by someone else (your edit is based on "
            f"version {expected}, {now}); nothing was saved and your edit is kept: review "
            "it and save again to apply it over the stored version",
            "plan_id": plan_id,
            "expected_version": expected,
            "current_version": current,
        },
    )


def save_plan_edit(
    session: Session,
    request: Request,
    user: User,
    plan_id: int,
    expected_version: int | None,
    values: dict[str, Any],
    how: str = "",
) -> tuple[Plan, bool]:
    """Apply ``values`` to plan ``plan_id`` as a new version, if they change anything.

    Owner or admin only (403), not archived (409), ``expected_version`` must be the stored
    one (409 naming the plan, else a compare-and-set UPDATE so two writers cannot both win).
    Values equal to the stored ones keep the stored version (no new version, no audit entry).

    Args:
        session: A session with no pending changes (the write transaction is begun here).
        request: The request (for the audit entry).
        user: The acting user.
        plan_id: Plan id.
        expected_version: The version the edit is based on.
        values: New field values, a subset of :data:`PLAN_FIELDS` (JSON-ready).
        how: Appended to the audit detail (e.g. ``" (by goal)"``).

    Returns:
        ``(plan, changed)``: the stored plan (refreshed) and whether a version was written.
    """
    begin_write(session)
    plan = session.get(Plan, plan_id)
    if plan is None:
        raise HTTPException(status_code=404, detail=f"plan {plan_id} does not exist")
    check_plan_owner(plan, user, "edit")
    if plan.archived_at is not None:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail={"message": f"plan “{plan.name}” is archived: restore it to edit it"},
        )
    if expected_version is None or expected_version != plan.version:
        raise _conflict(plan_id, plan.name, expected_version, plan.version)
    changed = sorted(k for k, v in values.items() if getattr(plan, k) != v)
    if not changed:
        session.commit()
        return plan, False
    result = session.execute(
        update(Plan)
        .where(col(Plan.id) == plan_id, col(Plan.version) == expected_version)
        .values(**values, version=expected_version + 1, updated_at=utcnow())
    )
    if rows_matched(result) != 1:
        session.rollback()
        raise _conflict(plan_id, plan.name, expected_version, None)
    audit.record(
        session,
        request,
        user,
        "plan.update",
        detail=f"plan {plan_id} v{expected_version} -> v{expected_version + 1}{how}: "
        + ", ".join(changed),
        commit=False,
    )
    session.commit()
    session.refresh(plan)
    return plan, True
