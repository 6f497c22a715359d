"""Simulations of a stored plan for a patient: run, list, read, CSV, PNG and PDF reports,
3D view.

Simulations run on the planner's thread pool (never on the event loop), in the twin's
tabulated mode with the tabulation cached per patient version and contact scenario.
Bounds (plan duration, Δt, steps, output points) answer 422 naming the field and range.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from sqlmodel import Session, func, select

from app.api.deps import CurrentUser, CurrentWriter, SessionDep
from app.core import audit
from app.models import (
    Plan,
    Simulation,
    SimulationCreate,
    SimulationPublic,
    SimulationsPublic,
    SimulationSummary,
    User,
)
from app.report import csv_text, report_png
from app.report_pdf import report_pdf
from app.simulation_runs import MAX_STEPS, run_simulation, simulation_public
from patients import store

__all__ = ["MAX_STEPS", "router"]

router = APIRouter(prefix="/simulations", tags=["simulations"])

SimId = Path(ge=1, le=2**62, description="Simulation id.")
_RESP: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    404: {"description": "No such simulation"},
}


def _get_or_404(session: Session, sim_id: int) -> Simulation:
    sim = session.get(Simulation, sim_id)
    if sim is None:
        raise HTTPException(status_code=404, detail=f"simulation {sim_id} does not exist")
    return sim


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    response_model=SimulationPublic,
    responses={
        401: {"description": "Not signed in"},
        404: {"description": "No such patient or plan"},
        422: {"description": "Out of bounds (the field and allowed range are named)"},
    },
)
async def create_simulation(
    body: SimulationCreate, request: Request, user: CurrentWriter
) -> Response:
    """Simulate a stored plan for a patient's current version; returns the results.

    The result is serialised on the simulation pool too, never on the event loop (a
    thousand-point series would stall every other request for milliseconds)."""

    def _run() -> bytes:
        return run_simulation(request, body, user).model_dump_json().encode()

    content = await request.app.state.planner.run(_run)
    return Response(
        content=content, status_code=status.HTTP_201_CREATED, media_type="application/json"
    )


@router.get("/", responses={401: {"description": "Not signed in"}})
def read_simulations(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    patient_id: str | None = Query(default=None, min_length=1, max_length=64),
    plan_id: int | None = Query(default=None, ge=1, le=2**62),
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=100, ge=1, le=500),
) -> SimulationsPublic:
    """List simulations (no time series), newest first, optionally by patient/plan."""
    stmt = select(Simulation)
    count_stmt = select(func.count()).select_from(Simulation)
    if patient_id is not None:
        stmt = stmt.where(Simulation.patient_id == patient_id)
        count_stmt = count_stmt.where(Simulation.patient_id == patient_id)
    if plan_id is not None:
        stmt = stmt.where(Simulation.plan_id == plan_id)
        count_stmt = count_stmt.where(Simulation.plan_id == plan_id)
    rows = session.exec(stmt.order_by(Simulation.id.desc()).offset(skip).limit(limit)).all()  # type: ignore[union-attr]
    out = SimulationsPublic(
        data=[SimulationSummary.model_validate(r, from_attributes=True) for r in rows],
        count=session.exec(count_stmt).one(),
    )
    # every listing is audited (the unfiltered one names every patient it showed)
    shown = sorted({r.patient_id for r in rows})
    audit.record(
        session,
        request,
        user,
        "simulation.list",
        patient_id=patient_id,
        detail=f"{len(rows)} simulation(s)"
        + ("" if patient_id is not None else f"; patients {', '.join(shown)}"),
    )
    return out


@router.get("/{sim_id}", responses=_RESP)
def read_simulation(
    request: Request, user: CurrentUser, session: SessionDep, sim_id: int = SimId
) -> SimulationPublic:
    """One simulation with its results."""
    sim = _get_or_404(session, sim_id)
    audit.record(
        session, request, user, "simulation.read", patient_id=sim.patient_id, detail=f"sim {sim_id}"
    )
    return simulation_public(sim)


@router.get(
    "/{sim_id}/csv",
    responses={**_RESP, 200: {"content": {"text/csv": {}}, "description": "CSV"}},
    response_class=Response,
)
def download_csv(
    request: Request, user: CurrentUser, session: SessionDep, sim_id: int = SimId
) -> Response:
    """The time series as CSV (units in the column names)."""
    sim = _get_or_404(session, sim_id)
    audit.record(
        session, request, user, "simulation.csv", patient_id=sim.patient_id, detail=f"sim {sim_id}"
    )
    header = {
        "simulation": sim.id,
        "patient_id": sim.patient_id,
        "patient_version": sim.patient_version,
        "plan_id": sim.plan_id,
        "plan_version": sim.plan_version,
        "dt_s": sim.dt_s,
        "created_at": sim.created_at.isoformat(),
        "note": "spasticity prior = planning prior, not clinical truth",
    }
    return Response(
        csv_text(sim.result, header),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="exotwin-sim-{sim.id}.csv"'},
    )


def _render_report(request: Request, sim_id: int, user: User) -> bytes:
    engine = request.app.state.engine
    with Session(engine) as session:
        sim = _get_or_404(session, sim_id)
        plan = session.get(Plan, sim.plan_id)
        audit.record(
            session,
            request,
            user,
            "simulation.report",
            patient_id=sim.patient_id,
            detail=f"sim {sim_id}",
        )
        patient = store.get_patient(engine, sim.patient_id, sim.patient_version)
        snapshot = sim.summary.get("plan")  # the plan version that ran (renames don't relabel)
        plan_name = snapshot["label"] if snapshot else plan.name if plan else str(sim.plan_id)
        title = f"exotwin plan report — patient {patient.code}, plan {plan_name}"
        lines = [
            f"Simulation #{sim.id}, {sim.created_at:%Y-%m-%d %H:%M} UTC, by {user.username}; "
            f"patient v{sim.patient_version} ({patient.side} {patient.finger}, hand length "
            f"{patient.hand_length_mm:g} mm, Ashworth {patient.ashworth}); "
            f"plan v{sim.plan_version}, "
            f"{sim.duration_s:g} s, dt {sim.dt_s:g} s",
            f"Limits: fingertip {patient.limits.max_fingertip_force_n:g} N, cuff "
            f"{patient.limits.max_cuff_force_n:g} N, crank speed "
            f"{patient.limits.max_crank_speed_deg_s:g} deg/s",
        ]
        return report_png(sim.result, sim.summary, sim.warnings, title, lines)


@router.get(
    "/{sim_id}/report.png",
    responses={**_RESP, 200: {"content": {"image/png": {}}, "description": "PNG"}},
    response_class=Response,
)
async def download_report(request: Request, user: CurrentUser, sim_id: int = SimId) -> Response:
    """A one-page PNG report (plots, limits, warnings)."""
    png = await request.app.state.planner.run(_render_report, request, sim_id, user)
    return Response(
        png,
        media_type="image/png",
        headers={"Content-Disposition": f'attachment; filename="exotwin-report-{sim_id}.png"'},
    )


def _render_pdf(request: Request, sim_id: int, user: User) -> bytes:
    engine = request.app.state.engine
    with Session(engine) as session:
        sim = _get_or_404(session, sim_id)
        audit.record(
            session,
            request,
            user,
            "simulation.report",
            patient_id=sim.patient_id,
            detail=f"sim {sim_id} (pdf)",
        )
        patient = store.get_patient(engine, sim.patient_id, sim.patient_version)
        return report_pdf(sim, patient, user.full_name or user.username)


@router.get(
    "/{sim_id}/report.pdf",
    responses={**_RESP, 200: {"content": {"application/pdf": {}}, "description": "PDF"}},
    response_class=Response,
)
async def download_report_pdf(request: Request, user: CurrentUser, sim_id: int = SimId) -> Response:
    """The printable one-page plan report (PDF): patient code, plan version, predicted
    ranges and forces against the limits, warnings, measured/prior status of each patient
    parameter, disclaimer."""
    pdf = await request.app.state.planner.run(_render_pdf, request, sim_id, user)
    return Response(
        pdf,
        media_type="application/pdf",
        headers={"Content-Disposition": f'attachment; filename="exotwin-report-{sim_id}.pdf"'},
    )


def _show(request: Request, sim_id: int, user: User) -> dict[str, Any]:
    viewer = request.app.state.viewer
    if viewer is None or not viewer.running:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail="the 3D view is not running (EXOTWIN_VIEWER_ENABLED=false)",
        )
    engine = request.app.state.engine
    with Session(engine) as session:
        sim = _get_or_404(session, sim_id)
        result, patient_id, version = sim.result, sim.patient_id, sim.patient_version
        audit.record(
            session, request, user, "simulation.view", patient_id=patient_id, detail=f"sim {sim_id}"
        )
    patient = store.get_patient(engine, patient_id, version)
    scene = request.app.state.planner.viewer_scene(
        patient, result, f"patient {patient.code} · simulation #{sim_id}"
    )
    viewer.show(scene)
    return {"url": viewer.url, "scene_version": viewer.scene_version, "frames": len(scene.time_s)}


@router.post(
    "/{sim_id}/view",
    responses={**_RESP, 409: {"description": "3D view not running"}},
)
async def show_in_viewer(
    request: Request, user: CurrentUser, sim_id: int = SimId
) -> dict[str, Any]:
    """Animate this simulation in the 3D view (the fitted mechanism + fingertip force)."""
    return await request.app.state.planner.run(_show, request, sim_id, user)
