"""Beyond the paper: identify a patient from data, plan backwards from a goal, uncertainty.

* ``POST /patients/{id}/identify`` — upload a measured session (CSV, format of
  :mod:`twin.analysis.identify`, or a zipped rosbag2 recording); the fitted passive stiffness is
  stored as a new version of the patient profile (measured fits per joint) with the
  dataset's provenance in the change note; ``store=false`` only previews the fit.
* ``POST /plans/inverse`` — the ramp–hold–release plan that reaches a joint flexion or
  holds a fingertip force within the patient's limits, or 422 ``infeasible`` naming the
  binding limit with numbers.
* ``POST /simulations/uncertainty`` — a plan over ≥ 20 (default 500) parameter samples:
  5/50/95 % bands and the probability of exceeding each limit.

Degrees, N and N·m at this interface; SI inside the twin. Every endpoint needs sign-in.
"""

from __future__ import annotations

import base64
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, HTTPException, Path, Request, UploadFile, status
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from sqlmodel import Session

from app.api.deps import CurrentUser
from app.core import audit
from app.models import LIMITS, ContactScenario, FreeContact, Plan, Segment, User
from app.planning import DEG, FittedPatient, profile_from_plan
from app.uploads import MAX_ZIP_EXPANDED_BYTES, MAX_ZIP_MEMBERS  # noqa: F401  (re-exported)
from app.uploads import dataset_from_upload as _dataset_from_upload
from patients import store
from patients.model import (
    DoubleExponentialFit,
    ExponentialFit,
    PassiveStiffness,
    PatientPublic,
    PatientUpdate,
)

__all__ = [
    "FingertipForceTarget",
    "InverseRequest",
    "JointAngleTarget",
    "UncertaintyRequest",
    "router",
]

router = APIRouter(tags=["analysis"])

#: Largest upload accepted by the identification endpoint, bytes.
MAX_UPLOAD_BYTES = 20_000_000
#: Largest samples × steps of one uncertainty request.
MAX_SAMPLE_STEPS = int(LIMITS["uncertainty_sample_steps_max"])  # θ, θ̇ per sample and step
_IDENTIFIED_CACHE = 32
_identified_lock = threading.Lock()

_AUTH: dict[int | str, dict[str, Any]] = {401: {"description": "Not signed in"}}


def _identified(request: Request) -> OrderedDict[tuple[str, int], Any]:
    """Identifications stored by this app, by (patient id, version) (newest last)."""
    with _identified_lock:
        cache = getattr(request.app.state, "analysis_identified", None)
        if cache is None:
            cache = request.app.state.analysis_identified = OrderedDict()
        return cache


def _unprocessable(field: list[str], msg: str, kind: str = "value_error", **ctx: Any):
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": field, "msg": msg, "type": kind, "ctx": ctx}],
    )


def _initial_crank_angle(angle_deg: float | None, theta_range: tuple[float, float]) -> float | None:
    """A request's ``initial_crank_angle_deg`` [°] as a crank angle [rad] (``None``: the
    plan's rest pose), refused with 422 naming the fitted device's crank range [°]."""
    if angle_deg is None:
        return None
    theta0 = angle_deg / DEG
    low, high = theta_range
    if not low <= theta0 <= high:
        raise _unprocessable(
            ["body", "initial_crank_angle_deg"],
            f"{angle_deg:g}° is outside the fitted device's crank "
            f"range {low * DEG:.1f}° to {high * DEG:.1f}°",
            ge=low * DEG,
            le=high * DEG,
        )
    return theta0


def _limits(patient: PatientPublic, fitted: FittedPatient):
    from twin.analysis.inverse import PlanLimits

    return PlanLimits(
        max_fingertip_force=float(patient.limits.max_fingertip_force_n),
        max_cuff_force=float(patient.limits.max_cuff_force_n),
        max_crank_speed=float(patient.limits.max_crank_speed_deg_s) / DEG,
        rom={j: (lo / DEG, hi / DEG) for j, (lo, hi) in fitted.rom_deg.items()},
        max_motor_torque=float(LIMITS["peak_torque_nm_abs_max"]),
    )


# ---------------------------------------------------------------------------- identify
def _patient_fit(model: Any) -> DoubleExponentialFit | ExponentialFit:
    """The patients-model fit (degrees, N·mm) of an identified twin passive model."""
    from twin import DoubleExponentialPassive

    if isinstance(model, DoubleExponentialPassive):
        return DoubleExponentialFit(
            form="double_exponential",
            a_nmm=model.A * 1e3,
            b_per_deg=model.B / DEG,
            c_nmm=model.C * 1e3,
            d_per_deg=model.D / DEG,
            e_deg=model.E * DEG,
            f_deg=model.F * DEG,
            damping_nms_per_rad=model.damping,
        )
    return ExponentialFit(
        form="exponential",
        stiffness_nmm=model.stiffness * 1e3,
        alpha_per_deg=model.alpha / DEG,
        damping_nms_per_rad=model.damping,
    )


def _provenance(result: Any, user: User) -> str:
    d = result.dataset
    friction = result.friction
    scales = ", ".join(f"{j} x{s:.3g}" for j, s in result.joint_scale.items())
    shifts = ", ".join(f"{j} {math.degrees(v):+.1f}deg" for j, v in result.joint_shift.items())
    note = (
        f"identified (measured) from {d['source']} sha256:{d['sha256'][:16]} "
        f"({d['samples']} samples, {d['duration_s']:.1f} s at {d['rate_hz']:.0f} Hz) by "
        f"{user.username}; friction b={friction.viscous:.3g} N·m·s/rad, "
        f"f_c={friction.coulomb:.3g} N·m; stiffness {scales}; rest shift {shifts}; "
        f"residual RMS {result.residual_rms * 1e3:.2f} mN·m, R² {result.r_squared:.3f}"
    )
    return note[:500]


def _run_identify(
    request: Request,
    user: User,
    patient_id: str,
    raw: bytes,
    filename: str,
    groups: str,
    fit_friction: bool,
    confidence: float,
    save: bool,
    expected_version: int | None,
) -> dict[str, Any]:
    from twin.analysis.identify import DEFAULT_GROUPS, DatasetError, identify

    engine = request.app.state.engine
    patient = store.get_patient(engine, patient_id)
    if expected_version is not None and expected_version != patient.version:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail={
                "message": f"patient {patient_id} is at version {patient.version}, not "
                f"{expected_version}; reload before identifying",
                "expected_version": expected_version,
                "current_version": patient.version,
            },
        )
    planner = request.app.state.planner
    fitted = planner.fitted(patient)
    grouping = (
        dict(DEFAULT_GROUPS) if groups == "default" else {j: j for j in ("mcp", "pip", "dip")}
    )
    try:
        dataset = _dataset_from_upload(raw, filename)
        with fitted.lock:  # building the table uses the mechanism's Pinocchio data
            table, _ = planner.tabulated(fitted, {"kind": "free"})
        result = identify(  # interpolants only: no lock needed
            table,
            dataset,
            passive=fitted.passive,
            groups=grouping,
            fit_friction=fit_friction,
            confidence=confidence,
        )
    except DatasetError as exc:
        raise _unprocessable(
            ["body", "file"],
            str(exc),
            "dataset_" + exc.reason,
            column=exc.column,
            reason=exc.reason,
        ) from exc
    try:
        fits = {m.joint: _patient_fit(m) for m in result.passive}
        passive = PassiveStiffness(**fits)
    except ValidationError as exc:
        errors = [
            {
                "loc": ["body", "file", "passive", *map(str, e["loc"])],
                "msg": "the identified value is outside the patient model's range: " + e["msg"],
                "type": "identified_out_of_range",
            }
            for e in exc.errors()
        ]
        raise HTTPException(status_code=422, detail=errors) from exc
    stored = None
    if save:
        stored = store.update_patient(
            engine,
            patient.id,
            PatientUpdate(passive=passive),
            expected_version=patient.version,
            changed_by=user.username,
            change_note=_provenance(result, user),
        )
        cache = _identified(request)
        with _identified_lock:
            cache[(stored.id, stored.version)] = result
            while len(cache) > _IDENTIFIED_CACHE:
                cache.popitem(last=False)
    with Session(engine) as session:
        audit.record(
            session,
            request,
            user,
            "patient.identify" if save else "patient.identify_preview",
            patient_id=patient.id,
            detail=f"{dataset.source} sha256:{dataset.sha256[:16]}"
            + (f" -> v{stored.version}" if stored else " (not stored)"),
        )
    summary = result.to_dict()
    return {
        "identification": summary,
        "stored": stored is not None,
        "patient": stored.model_dump(mode="json") if stored else None,
        "passive_fits": {j: f.model_dump(mode="json") for j, f in fits.items()},
        "report_png_base64": base64.b64encode(result.report_png()).decode("ascii"),
    }


@router.post(
    "/patients/{patient_id}/identify",
    responses={
        **_AUTH,
        404: {"description": "No such patient"},
        409: {"description": "The patient changed meanwhile"},
        422: {"description": "The dataset cannot identify the parameters (reason named)"},
    },
)
async def identify_patient(
    request: Request,
    user: CurrentUser,
    file: Annotated[
        UploadFile,
        File(
            description="CSV (time_s, crank_angle_rad, motor_torque_Nm[, fingertip_force_N]) "
            "or a .zip of one rosbag2 directory with a JointState topic"
        ),
    ],
    patient_id: str = Path(min_length=1, max_length=64),
    groups: Annotated[Literal["default", "per_joint"], Form()] = "default",
    fit_friction: Annotated[bool, Form()] = True,
    confidence: Annotated[float, Form(ge=0.5, le=0.99)] = 0.95,
    store_result: Annotated[bool, Form(alias="store")] = True,
    expected_version: Annotated[int | None, Form(ge=1, le=2**31)] = None,
) -> dict[str, Any]:
    """Fit friction and passive stiffness to a measured session; store as a new version."""
    raw = await file.read(MAX_UPLOAD_BYTES + 1)
    if len(raw) > MAX_UPLOAD_BYTES:
        raise _unprocessable(
            ["body", "file"],
            f"the file is larger than {MAX_UPLOAD_BYTES} bytes",
            le=MAX_UPLOAD_BYTES,
        )
    return await request.app.state.planner.run(
        _run_identify,
        request,
        user,
        patient_id,
        raw,
        file.filename or "upload.csv",
        groups,
        fit_friction,
        confidence,
        store_result,
        expected_version,
    )


# ---------------------------------------------------------------------------- inverse
class JointAngleTarget(BaseModel):
    """Reach a flexion angle at one joint (its extreme over the run)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: Literal["joint_angle"] = "joint_angle"
    joint: Literal["mcp", "pip", "dip"]
    angle_deg: float = Field(ge=-60.0, le=130.0, description="Target flexion, deg (−60–130).")
    tolerance_deg: float = Field(default=1.0, ge=0.1, le=10.0, description="deg (0.1–10).")


class FingertipForceTarget(BaseModel):
    """Hold a fingertip force at the end of the hold (needs an object or isometric hold)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: Literal["fingertip_force"] = "fingertip_force"
    force_n: float = Field(ge=0.1, le=40.0, description="Target force, N (0.1–40).")
    tolerance_n: float = Field(default=0.1, ge=0.01, le=5.0, description="N (0.01–5).")


class InverseRequest(BaseModel):
    """What to reach, for which patient, in which contact scenario, with which timing."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    patient_id: str = Field(min_length=1, max_length=64)
    target: Annotated[JointAngleTarget | FingertipForceTarget, Field(discriminator="kind")]
    contact: ContactScenario = Field(default_factory=FreeContact)
    hold_s: float = Field(default=2.0, ge=0.2, le=30.0, description="Hold time, s (0.2–30).")
    rest_s: float = Field(default=0.5, ge=0.0, le=30.0, description="Rest after, s (0–30).")
    initial_crank_angle_deg: float | None = Field(
        default=None,
        ge=LIMITS["crank_angle_deg_min"],
        le=LIMITS["crank_angle_deg_max"],
        description="Crank angle at t = 0, deg; null = rest pose.",
    )


def _run_inverse(request: Request, body: InverseRequest, user: User) -> dict[str, Any]:
    from twin.analysis.inverse import Infeasible, Target, plan_inverse

    engine = request.app.state.engine
    patient = store.get_patient(engine, body.patient_id)
    planner = request.app.state.planner
    fitted = planner.fitted(patient)
    contact = body.contact.model_dump()
    if body.target.kind == "joint_angle":
        target = Target.joint_angle(
            body.target.joint, body.target.angle_deg / DEG, body.target.tolerance_deg / DEG
        )
    else:
        target = Target.fingertip_force(body.target.force_n, body.target.tolerance_n)
    limits = _limits(patient, fitted)
    with fitted.lock:
        table, _ = planner.tabulated(fitted, contact)
        theta0 = _initial_crank_angle(body.initial_crank_angle_deg, table.theta_range)
        try:
            plan = plan_inverse(table, target, limits, theta0, hold=body.hold_s, rest=body.rest_s)
        except Infeasible as exc:
            raise _unprocessable(
                ["body", "target"],
                str(exc),
                "infeasible",
                binding=exc.binding,
                value=None if math.isnan(exc.value) else exc.value,
                limit=None if math.isnan(exc.limit) else exc.limit,
                unit=exc.unit,
                best=exc.best,
            ) from exc
    p = plan.profile
    peaks = plan.peaks
    segment = {
        "peak_torque_nm": round(p.peak_torque, 6),
        "ramp_up_s": round(p.ramp_up, 4),
        "hold_s": p.hold,
        "ramp_down_s": round(p.ramp_down, 4),
        "rest_s": p.rest,
    }
    achieved = plan.achieved * DEG if target.kind == "joint_angle" else plan.achieved
    with Session(engine) as session:
        audit.record(
            session,
            request,
            user,
            "plan.inverse",
            patient_id=patient.id,
            detail=f"{target.describe()} -> {p.peak_torque:.4f} N·m",
        )
    return {
        "patient_id": patient.id,
        "patient_version": patient.version,
        "target": body.target.model_dump(),
        "segment": segment,
        "plan": {
            "name": f"inverse: {target.describe()}",
            "segments": [segment],
            "repetitions": 1,
            "contact": contact,
        },
        "achieved": achieved,
        "achieved_unit": "deg" if target.kind == "joint_angle" else "N",
        "initial_crank_angle_deg": plan.theta0 * DEG,
        "peaks": {
            "fingertip_force_n": peaks["fingertip_force"],
            "cuff_force_n": peaks["cuff_force"],
            "crank_speed_deg_s": peaks["crank_speed"] * DEG,
            "joint_range_deg": {
                j: [lo * DEG, hi * DEG] for j, (lo, hi) in peaks["joint_range"].items()
            },
        },
        "limits": dict(fitted.limits),
        "rom_deg": {j: list(r) for j, r in fitted.rom_deg.items()},
        "evaluations": plan.evaluations,
        "compute_ms": plan.compute_s * 1e3,
    }


@router.post(
    "/plans/inverse",
    responses={
        **_AUTH,
        404: {"description": "No such patient"},
        422: {"description": "Bad request, or infeasible (the binding limit is named)"},
    },
)
async def inverse_plan(
    body: InverseRequest,
    request: Request,
    user: CurrentUser,
) -> dict[str, Any]:
    """The ramp–hold–release plan that reaches the target within the patient's limits."""
    return await request.app.state.planner.run(_run_inverse, request, body, user)


# ---------------------------------------------------------------------------- uncertainty
class UncertaintyRequest(BaseModel):
    """A plan (stored, or given inline) over parameter samples."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    patient_id: str = Field(min_length=1, max_length=64)
    plan_id: int | None = Field(default=None, ge=1, le=2**62, description="A stored plan.")
    segments: list[Segment] | None = Field(
        default=None, min_length=1, max_length=int(LIMITS["segments_max"])
    )
    repetitions: int = Field(default=1, ge=1, le=int(LIMITS["repetitions_max"]))
    contact: ContactScenario = Field(default_factory=FreeContact)
    samples: int = Field(default=500, ge=20, le=2000, description="Samples (20–2000).")
    source: Literal["prior", "identified"] = Field(
        default="prior",
        description="prior: the spread below; identified: the covariance of this patient "
        "version's identification (made by this server since it started)",
    )
    stiffness_sd_pct: float = Field(
        default=35.0, ge=0.0, le=200.0, description="σ of the stiffness scale, % (0–200)."
    )
    rest_shift_sd_deg: float = Field(
        default=8.0, ge=0.0, le=30.0, description="σ of the rest angle, deg (0–30)."
    )
    friction_sd_pct: float = Field(default=20.0, ge=0.0, le=100.0, description="% (0–100).")
    seed: int = Field(default=0, ge=0, le=2**31)
    output_points: int = Field(default=200, ge=20, le=1000, description="Band samples.")
    initial_crank_angle_deg: float | None = Field(
        default=None, ge=LIMITS["crank_angle_deg_min"], le=LIMITS["crank_angle_deg_max"]
    )

    @field_validator("stiffness_sd_pct", "rest_shift_sd_deg", "friction_sd_pct")
    @classmethod
    def _no_negative_zero(cls, v: float) -> float:
        return v + 0.0  # -0.0 → 0.0 (a σ has no sign; -0.0 used to reach the twin and 500)

    @model_validator(mode="after")
    def _one_plan(self) -> UncertaintyRequest:
        if (self.plan_id is None) == (self.segments is None):
            raise ValueError("give either plan_id (a stored plan) or segments, not both")
        return self


def _run_uncertainty(
    request: Request,
    body: UncertaintyRequest,
    user: User,
    cancelled: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    from twin import TwinError
    from twin.analysis.uncertainty import (
        PriorSpread,
        identified_samples,
        prior_samples,
        run_uncertainty,
    )
    from twin.exceptions import Cancelled

    engine = request.app.state.engine
    patient = store.get_patient(engine, body.patient_id)
    if body.plan_id is not None:
        with Session(engine) as session:
            plan = session.get(Plan, body.plan_id)
            if plan is None:
                raise HTTPException(status_code=404, detail=f"plan {body.plan_id} does not exist")
            segments, repetitions, contact = plan.segments, plan.repetitions, plan.contact
    else:
        segments = [s.model_dump() for s in body.segments or []]
        repetitions, contact = body.repetitions, body.contact.model_dump()
    profile = profile_from_plan(segments, repetitions)
    duration = float(profile.duration)
    if duration <= 0 or duration > LIMITS["plan_duration_s_max"]:
        raise _unprocessable(
            ["body", "segments" if body.plan_id is None else "plan_id"],
            f"plan duration {duration:g} s: allowed 0 < duration ≤ "
            f"{LIMITS['plan_duration_s_max']:g} s",
            le=LIMITS["plan_duration_s_max"],
        )
    steps = duration / 1e-3
    if body.samples * steps > MAX_SAMPLE_STEPS:
        allowed = int(MAX_SAMPLE_STEPS // steps)
        raise _unprocessable(
            ["body", "samples"],
            f"{body.samples} samples × {steps:.0f} steps exceed {MAX_SAMPLE_STEPS:,} sample-steps;"
            f" for this {duration:g} s plan allowed samples are 20–{allowed}",
            le=allowed,
        )
    planner = request.app.state.planner
    fitted = planner.fitted(patient)
    limits = _limits(patient, fitted)
    with fitted.lock:  # building the table uses the mechanism's Pinocchio data
        table, _ = planner.tabulated(fitted, contact)
    # the batch reads the table's interpolants only: no lock needed
    passive = None
    if body.source == "identified":
        cache = _identified(request)
        with _identified_lock:
            result = cache.get((patient.id, patient.version))
        if result is None:
            raise _unprocessable(
                ["body", "source"],
                f"no identification of patient version {patient.version} on this server: "
                "run POST /patients/{id}/identify first, or use source=prior",
            )
        params, passive = identified_samples(table, result, body.samples, body.seed)
    else:
        spread = PriorSpread(
            stiffness_log_sd=math.log1p(body.stiffness_sd_pct / 100.0),
            rest_shift_sd=body.rest_shift_sd_deg / DEG,
            friction_rel_sd=body.friction_sd_pct / 100.0,
        )
        params = prior_samples(table, body.samples, spread, body.seed)
    theta0 = _initial_crank_angle(body.initial_crank_angle_deg, table.theta_range)
    try:
        result = run_uncertainty(
            table,
            profile,
            params,
            limits,
            duration,
            theta0,
            output_points=body.output_points,
            passive=passive,
            cancelled=cancelled,
        )
    except Cancelled:
        raise  # the client left: nobody is told (Planner.run_background answers None)
    except TwinError as exc:
        raise _unprocessable(["body", "plan_id"], f"the twin cannot run this plan: {exc}") from exc
    with Session(engine) as session:
        audit.record(
            session,
            request,
            user,
            "simulation.uncertainty",
            patient_id=patient.id,
            detail=f"{body.samples} samples ({body.source}), {duration:g} s",
        )
    out = result.to_dict()
    out.update(
        patient_id=patient.id,
        patient_version=patient.version,
        source=body.source,
        duration_s=duration,
        limits=dict(fitted.limits),
        note="the spasticity prior is a planning prior, not clinical truth",
    )
    return out


@router.post(
    "/simulations/uncertainty",
    responses={
        **_AUTH,
        404: {"description": "No such patient or plan"},
        422: {"description": "Out of bounds (the field and allowed range are named)"},
    },
)
async def uncertainty(
    body: UncertaintyRequest,
    request: Request,
    user: CurrentUser,
) -> dict[str, Any]:
    """Bands (5/50/95 %) and limit-exceedance probabilities of a plan over the uncertainty."""
    # on the background pool: the page runs it after every run, it must not delay the next
    out = await request.app.state.planner.run_background(
        _run_uncertainty, request, body, user, gone=request.is_disconnected, cancellable=True
    )
    if out is None:  # the client left (the page ran another plan): skipped or stopped
        raise HTTPException(status_code=499, detail="the client closed the request")
    return out
