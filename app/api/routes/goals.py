"""Plan by goal: ``POST /plans/goal`` derives the motor plan from goals, saves, simulates.

One action for the page's default editor: the goals (a joint flexion in degrees, a finger
flexion in % of ROM, or a fingertip force in N, each with ramp / hold / release / rest
times) become ramp–hold–release motor segments (:mod:`app.goal_planning`), the plan is
saved (new, or an update of ``plan_id`` at ``plan_version``, 409 when stale) and simulated
for the patient's current version exactly like ``POST /simulations/``. The answer holds the
saved plan, the simulation (the shape ``GET /simulations/{id}`` returns) and per goal the
achieved value on that run.

A goal that cannot be met is a 422 ``type: infeasible`` at ``["body", "goals", i, field]``
(``i`` 0-based like every validation error) whose ``msg`` names the binding limit in degrees
or N and whose ``ctx`` carries ``{binding, value, limit, unit, best}``.
"""

from __future__ import annotations

import copy
import json
import threading
import time
from collections import OrderedDict
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request, status
from sqlmodel import Session

from app.api.deps import CurrentUser, CurrentWriter
from app.core import audit
from app.core.writes import begin_write
from app.goal_planning import (
    GoalInfeasible,
    GoalPlanRequest,
    achieved_on_run,
    derive_segments,
    describe_goal,
    joint_map,
)
from app.models import LIMITS, Plan, SimulationCreate, User
from app.plans_common import plan_duration_s, plan_public, save_plan_edit
from app.simulation_runs import run_simulation
from patients import store

__all__ = ["router"]

router = APIRouter(tags=["plans"])


def _unprocessable(loc: list[Any], msg: str, kind: str, **ctx: Any) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": loc, "msg": msg, "type": kind, "ctx": ctx}],
    )


def _save_plan(request: Request, body: GoalPlanRequest, segments: list[dict], user: User) -> Plan:
    """A new plan, or the goals applied to ``plan_id`` (a new version only when they change
    something; :func:`app.plans_common.save_plan_edit`)."""
    notes = "Planned by goal: " + "; ".join(
        f"{i + 1}. {describe_goal(g)}" for i, g in enumerate(body.goals)
    )
    values: dict[str, Any] = {
        "name": body.name,
        "segments": segments,
        "repetitions": body.repetitions,
        "contact": body.contact.model_dump(),
        "notes": notes[:2000],
    }
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        if body.plan_id is not None:
            plan, _ = save_plan_edit(
                session, request, user, body.plan_id, body.plan_version, values, " (by goal)"
            )
            return plan
        begin_write(session)
        plan = Plan(**values, owner_id=user.id or 0)
        session.add(plan)
        session.flush()
        audit.record(
            session,
            request,
            user,
            "plan.create",
            detail=f"plan {plan.id} v1 (by goal)",
            commit=False,
        )
        session.commit()
        session.refresh(plan)
        return plan


#: Derived plans kept per app (patient version, goals, contact, speed cap → segments): the
#: derivation is a deterministic function of them, and running the same goals again (or
#: alternating between two targets) is what a therapist does most.
_DERIVED_CACHE = 64
_derived_lock = threading.Lock()


def _derive_cached(request: Request, patient: Any, body: GoalPlanRequest, contact: dict) -> list:
    key = json.dumps(
        [
            patient.id,
            patient.version,
            [g.model_dump(mode="json") for g in body.goals],
            contact,
            body.speed_cap_deg_s,
        ],
        sort_keys=True,
    )
    planner = request.app.state.planner
    with _derived_lock:
        cache = getattr(request.app.state, "goal_derivations", None)
        if cache is None:
            cache = request.app.state.goal_derivations = OrderedDict()
        if key in cache:
            cache.move_to_end(key)
            return copy.deepcopy(cache[key])
    derived = derive_segments(planner, patient, body.goals, contact, body.speed_cap_deg_s)
    with _derived_lock:
        cache[key] = copy.deepcopy(derived)
        while len(cache) > _DERIVED_CACHE:
            cache.popitem(last=False)
    return derived


def _derive(request: Request, body: GoalPlanRequest) -> tuple[Any, list[Any]]:
    """The patient and the derived segments of ``body``'s goals (422 at an infeasible goal)."""
    patient = store.get_patient(request.app.state.engine, body.patient_id)  # 404
    contact = body.contact.model_dump()
    try:
        derived = _derive_cached(request, patient, body, contact)
    except GoalInfeasible as exc:
        loc: list[Any] = (
            ["body", "contact", "kind"]
            if exc.field == "contact"
            else ["body", "goals", exc.index, exc.field]
        )
        raise _unprocessable(
            loc,
            str(exc),
            "infeasible",
            binding=exc.binding,
            value=exc.value,
            limit=exc.limit,
            unit=exc.unit,
            best=exc.best,
        ) from exc
    return patient, derived


def _run_goal_plan(request: Request, body: GoalPlanRequest, user: User) -> dict[str, Any]:
    started = time.perf_counter()
    patient, derived = _derive(request, body)
    segments = [d.segment for d in derived]
    duration = plan_duration_s(segments, body.repetitions)
    if duration > LIMITS["plan_duration_s_max"]:
        raise _unprocessable(
            ["body", "repetitions"],
            f"plan duration {duration:.1f} s (repetitions × the goals' ramp, hold, release and "
            f"rest times) exceeds the limit: allowed ≤ {LIMITS['plan_duration_s_max']:g} s",
            "value_error.plan_duration",
            duration_s=duration,
            le=LIMITS["plan_duration_s_max"],
        )
    plan = _save_plan(request, body, segments, user)
    assert plan.id is not None  # stored: the database assigned it
    sim = run_simulation(request, SimulationCreate(patient_id=patient.id, plan_id=plan.id), user)
    return {
        "plan": plan_public(plan).model_dump(mode="json"),
        "simulation": sim.model_dump(mode="json"),
        "goals": achieved_on_run(derived, sim.result),
        "compute_ms": (time.perf_counter() - started) * 1e3,
    }


@router.post(
    "/plans/goal",
    status_code=status.HTTP_201_CREATED,
    responses={
        401: {"description": "Not signed in"},
        404: {"description": "No such patient or plan"},
        409: {"description": "The plan was changed by someone else (stale plan_version)"},
        422: {"description": "Bad goal (field and range named), or infeasible (binding limit)"},
    },
)
async def plan_by_goal(
    body: GoalPlanRequest, request: Request, user: CurrentWriter
) -> dict[str, Any]:
    """Derive the motor plan from the goals, save it, simulate it; plan + run + goals met."""
    return await request.app.state.planner.run(_run_goal_plan, request, body, user)


def _derive_only(request: Request, body: GoalPlanRequest) -> dict[str, Any]:
    _, derived = _derive(request, body)
    segments = [d.segment for d in derived]
    return {"segments": segments, "duration_s": plan_duration_s(segments, body.repetitions)}


@router.post(
    "/plans/goal/derive",
    responses={
        401: {"description": "Not signed in"},
        404: {"description": "No such patient"},
        422: {"description": "Bad goal (field and range named), or infeasible (binding limit)"},
    },
)
async def derive_goal_plan(
    body: GoalPlanRequest, request: Request, _: CurrentUser
) -> dict[str, Any]:
    """The motor segments the goals give for the patient, without saving or simulating
    anything (the page checks a lowered target over the uncertainty with them)."""
    return await request.app.state.planner.run(_derive_only, request, body)


def _joint_map(request: Request, patient_id: str) -> dict[str, Any]:
    patient = store.get_patient(request.app.state.engine, patient_id)  # 404 when unknown
    return joint_map(request.app.state.planner, patient)


@router.get(
    "/plans/goal/joint-map",
    responses={401: {"description": "Not signed in"}, 404: {"description": "No such patient"}},
)
async def goal_joint_map(
    request: Request,
    _: CurrentUser,
    patient_id: str = Query(min_length=1, max_length=64),
) -> dict[str, Any]:
    """MCP/PIP/DIP flexion (deg) along the patient's fitted crank range (deg), free motion."""
    return await request.app.state.planner.run(_joint_map, request, patient_id)
