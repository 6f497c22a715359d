"""Running a stored plan for a patient (shared by the simulation and goal-planning routes).

Kept out of ``app/api/routes/`` so that no route module imports another one.
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException, Request, status
from sqlmodel import Session

from app.core import audit
from app.core.writes import begin_write
from app.models import LIMITS, Plan, Simulation, SimulationCreate, SimulationPublic, User
from app.planning import TwinInputError
from app.plans_common import plan_duration_s, plan_snapshot
from patients import store
from twin import TwinError

__all__ = ["MAX_STEPS", "field_error", "run_simulation", "simulation_public"]

#: Largest number of integrator steps one request may ask for (duration / dt).
MAX_STEPS = 200_000


def field_error(field: str, msg: str, **ctx: Any) -> HTTPException:
    """A 422 naming ``body.<field>`` with ``msg`` and the allowed range in ``ctx``."""
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": ["body", field], "msg": msg, "type": "value_error", "ctx": ctx}],
    )


def simulation_public(sim: Simulation) -> SimulationPublic:
    """API view of a stored simulation."""
    return SimulationPublic.model_validate(sim, from_attributes=True)


def run_simulation(request: Request, body: SimulationCreate, user: User) -> SimulationPublic:
    """Run a stored plan for a patient's current version and store the result.

    The blocking part of ``POST /simulations`` and ``POST /plans/goal`` (runs on the
    planner pool); bad bounds and twin refusals are 422 naming the field. The stored
    summary's ``plan`` is the plan version that ran (:func:`app.plans_common.plan_snapshot`:
    name, version, label, segments, …), so later renames or versions relabel nothing.
    """
    engine = request.app.state.engine
    planner = request.app.state.planner
    patient = store.get_patient(engine, body.patient_id)  # 404 via PatientNotFound
    with Session(engine) as session:
        plan = session.get(Plan, body.plan_id)
        if plan is None:
            raise HTTPException(status_code=404, detail=f"plan {body.plan_id} does not exist")
        segments, repetitions, contact = plan.segments, plan.repetitions, plan.contact
        plan_version, plan_name = plan.version, plan.name
        snapshot = plan_snapshot(plan)
    duration = plan_duration_s(segments, repetitions)
    if duration > LIMITS["plan_duration_s_max"]:
        raise field_error(
            "plan_id",
            f"plan duration {duration:g} s exceeds the limit: allowed 0 < duration ≤ "
            f"{LIMITS['plan_duration_s_max']:g} s",
            le=LIMITS["plan_duration_s_max"],
        )
    steps = duration / body.dt_s
    if steps > MAX_STEPS:
        raise field_error(
            "dt_s",
            f"dt_s = {body.dt_s:g} s gives {steps:.0f} steps for this {duration:g} s plan; "
            f"allowed ≤ {MAX_STEPS} steps, i.e. dt_s ≥ {duration / MAX_STEPS:.3g} s "
            f"(and {LIMITS['dt_s_min']:g} ≤ dt_s ≤ {LIMITS['dt_s_max']:g} s)",
            ge=duration / MAX_STEPS,
            le=LIMITS["dt_s_max"],
        )
    try:
        outcome = planner.simulate(
            patient,
            segments,
            repetitions,
            contact,
            body.dt_s,
            body.output_points,
            body.initial_crank_angle_deg,
        )
    except TwinInputError as exc:
        raise field_error(exc.field, str(exc)) from exc
    except TwinError as exc:
        raise HTTPException(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[
                {
                    "loc": ["body", "plan_id"],
                    "msg": f"the twin cannot run plan {body.plan_id} ({plan_name}) for this "
                    f"patient: {exc}",
                    "type": "twin_error",
                }
            ],
        ) from exc
    with Session(engine, expire_on_commit=False) as session:
        begin_write(session)
        sim = Simulation(
            patient_id=patient.id,
            patient_version=patient.version,
            plan_id=body.plan_id,
            plan_version=plan_version,
            user_id=user.id or 0,
            dt_s=body.dt_s,
            duration_s=outcome.duration_s,
            compute_ms=outcome.compute_ms,
            # the plan version this run ran (its label survives renames and new versions)
            summary={**outcome.summary, "plan": snapshot},
            warnings=outcome.warnings,
            result=outcome.result,
        )
        session.add(sim)
        audit.record(
            session,
            request,
            user,
            "simulation.run",
            patient_id=patient.id,
            detail=f"patient v{patient.version}, plan {body.plan_id} v{plan_version}",
            commit=False,
        )
        session.commit()  # attributes stay loaded (expire_on_commit=False): no re-read
        return simulation_public(sim)
