"""The patient's course: measures over sessions, a narrative per session, FHIR R4 and CSV.

:func:`course_view` turns a patient's :class:`app.session_records.SessionRecord` rows
(oldest first) into the course: per session the achieved range per joint, the identified
stiffness scales with their intervals, peak forces, limit events and the plan, plus one
narrative line ("PIP active range 12→58°, +6° vs session 3 (7 days earlier); no limit
exceeded"); and per stiffness group a weighted linear trend over the sessions.

:func:`fhir_bundle` exports the measures as HL7 FHIR R4 ``Observation`` resources in a
``collection`` Bundle, validated with ``fhir.resources`` (its R4B models: ``Observation``
and ``Bundle`` are unchanged from R4). Codes: the range of motion per joint has SNOMED CT
``364564000`` "Range of joint movement (observable entity)"; the other measures (peak
forces, stiffness scale, crank friction) have no LOINC or SNOMED CT code and use the local
system :data:`LOCAL_SYSTEM`. Units in UCUM (``deg``, ``N``, ``1``, ``N.m``, ``N.m.s/rad``).

:func:`course_csv` writes one row per session and measure (:data:`CSV_COLUMNS`);
:func:`read_course_csv` reads it back.
"""

from __future__ import annotations

import csv
import io
import math
from datetime import UTC, datetime
from typing import Any

__all__ = [
    "CSV_COLUMNS",
    "LOCAL_SYSTEM",
    "SNOMED",
    "UCUM",
    "course_csv",
    "course_view",
    "fhir_bundle",
    "measure_rows",
    "read_course_csv",
]

SNOMED = "http://snomed.info/sct"
UCUM = "http://unitsofmeasure.org"
#: Code system of the measures that have no standard code.
LOCAL_SYSTEM = "urn:exotwin:measure"
_ROM_CODE = ("364564000", "Range of joint movement (observable entity)")
_JOINT_NAMES = {
    "mcp": "metacarpophalangeal joint",
    "pip": "proximal interphalangeal joint",
    "dip": "distal interphalangeal joint",
}
#: Columns of the CSV export.
CSV_COLUMNS = (
    "session_id",
    "started_at",
    "patient_version",
    "plan_id",
    "plan_name",
    "measure",
    "joint",
    "value",
    "low",
    "high",
    "unit",
)
_UCUM_UNIT = {"deg": "deg", "N": "N", "1": "1", "N.m": "N.m", "N.m.s/rad": "N.m.s/rad"}


def _aware(value: datetime) -> datetime:
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


def _plan_name(record: Any) -> str | None:
    snap = record.plan_snapshot or {}
    return snap.get("name")


def measure_rows(record: Any) -> list[dict[str, Any]]:
    """The measures of one session as flat rows (measure, joint, value, low, high, unit).

    A record whose measures are not ready (pending, refused, failed) has none.
    """
    if not _ready(record):
        return []
    m = record.measures
    rows: list[dict[str, Any]] = []

    def add(measure, joint, value, unit, low=None, high=None):
        rows.append(
            {
                "measure": measure,
                "joint": joint,
                "value": value,
                "low": low,
                "high": high,
                "unit": unit,
            }
        )

    for joint, r in m.get("rom", {}).items():
        add("active_range", joint, r["active_range_deg"], "deg", r["min_deg"], r["max_deg"])
    peaks = m.get("peaks", {})
    add("peak_fingertip_force", "", peaks.get("fingertip_force_n"), "N")
    for cuff, value in (peaks.get("cuff_force_n") or {}).items():
        add("peak_cuff_force", cuff, value, "N")
    add("limit_events", "", len(m.get("limit_events", [])), "1")
    ident = record.identification
    if ident:
        groups: dict[str, list[str]] = {}
        for joint, group in ident.get("groups", {}).items():
            groups.setdefault(group, []).append(joint)
        for p in ident["parameters"]:
            name = p["name"]
            if name.startswith("scale_"):
                add("stiffness_scale", name[6:], p["value"], "1", p["low"], p["high"])
            elif name == "viscous":
                add("crank_viscous_friction", "", p["value"], "N.m.s/rad", p["low"], p["high"])
            elif name == "coulomb":
                add("crank_coulomb_friction", "", p["value"], "N.m", p["low"], p["high"])
    return rows


# ---------------------------------------------------------------------------- course
def _stiffness(record: Any) -> dict[str, dict[str, float]]:
    ident = record.identification or {}
    out = {}
    for p in ident.get("parameters", []):
        if p["name"].startswith("scale_"):
            out[p["name"][6:]] = {
                "value": p["value"],
                "low": p["low"],
                "high": p["high"],
                "standard_error": p["standard_error"],
            }
    return out


def _accepted(record: Any) -> set[str]:
    from app.session_records import accepted_parts

    return accepted_parts(record)


def _friction(record: Any) -> dict[str, Any] | None:
    """The identified crank friction with its intervals (N·m·s/rad, N·m), or ``None``."""
    ident = record.identification or {}
    params = {p["name"]: p for p in ident.get("parameters", [])}
    if "viscous" not in params or "coulomb" not in params:
        return None
    return {
        key: {k: params[name][k] for k in ("value", "low", "high")}
        for key, name in (("viscous_nms_per_rad", "viscous"), ("coulomb_nm", "coulomb"))
    }


def _ready(record: Any) -> bool:
    return getattr(record, "measures_state", "ready") == "ready" and "rom" in record.measures


def _not_ready_line(record: Any) -> str:
    state = getattr(record, "measures_state", "pending")
    if state == "pending":
        return "measures pending (the twin is deriving them)"
    error = getattr(record, "measures_error", None) or "no reason recorded"
    return f"measures {state}: {error}"


def _narrative(record: Any, previous: Any | None, joint: str) -> str:
    if not _ready(record):
        return _not_ready_line(record)
    m = record.measures
    parts = []
    r = m["rom"].get(joint)
    if r is not None:
        text = (
            f"{joint.upper()} active range {r['min_deg']:.0f}→{r['max_deg']:.0f}° "
            f"({r['active_range_deg']:.0f}°)"
        )
        if previous is not None and joint in previous.measures["rom"]:
            delta = r["active_range_deg"] - previous.measures["rom"][joint]["active_range_deg"]
            days = (_aware(record.started_at) - _aware(previous.started_at)).days
            text += f", {delta:+.0f}° vs session {previous.id} ({days} days earlier)"
        parts.append(text)
    stiff = _stiffness(record)
    if stiff:
        group = next((g for g in stiff if joint in g), next(iter(stiff)))
        s = stiff[group]
        label = group.upper().replace("_", "+")
        text = (
            f"stiffness {label} ×{s['value']:.2f} [{s['low']:.2f}, {s['high']:.2f}] "
            f"of v{record.patient_version}"
        )
        if previous is not None and group in _stiffness(previous):
            text += f" ({s['value'] - _stiffness(previous)[group]['value']:+.2f} vs last)"
        parts.append(text)
    elif record.identification_error:
        parts.append("stiffness not identified (see the session)")
    events = m.get("limit_events", [])
    if not events:
        parts.append("no limit exceeded")
    else:
        names = sorted({e["quantity"].replace("_", " ") for e in events})
        parts.append(f"{len(events)} limit event(s): " + ", ".join(names))
    return "; ".join(parts)


def _trend(sessions: list[dict[str, Any]], group: str) -> dict[str, Any] | None:
    """Weighted least-squares line of a stiffness scale over days since the first session."""
    pts = [
        (s["days"], s["stiffness"][group]["value"], s["stiffness"][group]["standard_error"])
        for s in sessions
        if group in s["stiffness"] and s["stiffness"][group]["standard_error"] > 0
    ]
    if len(pts) < 2:
        return None
    sw = sx = sy = sxx = sxy = 0.0
    for x, y, se in pts:
        w = 1.0 / se**2
        sw, sx, sy = sw + w, sx + w * x, sy + w * y
        sxx, sxy = sxx + w * x * x, sxy + w * x * y
    det = sw * sxx - sx * sx
    if det <= 0:
        return None
    slope = (sw * sxy - sx * sy) / det
    intercept = (sxx * sy - sx * sxy) / det
    return {
        "slope_per_week": slope * 7.0,
        "slope_per_week_se": math.sqrt(sw / det) * 7.0,
        "intercept": intercept,
        "sessions": len(pts),
    }


def course_view(patient: Any, records: list[Any], joint: str = "pip") -> dict[str, Any]:
    """The course of one patient (records oldest first), JSON-ready.

    Args:
        patient: The patient's current ``PatientPublic``.
        records: Its session records.
        joint: The joint the narrative leads with.
    """
    records = sorted(records, key=lambda r: (_aware(r.started_at), r.id or 0))
    first = _aware(records[0].started_at) if records else None
    sessions = []
    previous = None
    for record in records:
        m = record.measures
        sessions.append(
            {
                "id": record.id,
                "kind": record.kind,
                "started_at": _aware(record.started_at).isoformat(),
                "ended_at": _aware(record.ended_at).isoformat(),
                "days": (_aware(record.started_at) - first).total_seconds() / 86400.0
                if first
                else 0.0,
                "username": record.username,
                "patient_version": record.patient_version,
                "plan": {
                    "id": record.plan_id,
                    "version": record.plan_version,
                    "name": _plan_name(record),
                },
                "measures_state": getattr(record, "measures_state", "ready"),
                "measures_error": getattr(record, "measures_error", None),
                "rom": m.get("rom", {}),
                "stiffness": _stiffness(record),
                "identification_error": record.identification_error,
                "peaks": m.get("peaks", {}),
                "limit_events": len(m.get("limit_events", [])),
                "limits_exceeded": m.get("limits_exceeded", []),
                "planned_error": m.get("planned_error"),
                "accepted_version": record.accepted_version,
                "accepted_parts": sorted(_accepted(record)),
                "crank_friction": _friction(record),
                "recording_kept": record.recording_path is not None,
                "narrative": _narrative(record, previous, joint),
            }
        )
        if _ready(record):
            previous = record
    groups = sorted({g for s in sessions for g in s["stiffness"]})
    return {
        "patient_id": str(patient.id),
        "patient_code": patient.code,
        "patient_version": patient.version,
        "sessions": sessions,
        "trends": {g: _trend(sessions, g) for g in groups},
        "note": "stiffness scales are relative to the profile version each session ran "
        "against (shown); the spasticity prior is a planning prior, not clinical truth",
    }


# ---------------------------------------------------------------------------- FHIR
def _quantity(value: float, unit: str) -> dict[str, Any]:
    return {"value": value, "unit": unit, "system": UCUM, "code": _UCUM_UNIT[unit]}


def _observation(patient: Any, record: Any, row: dict[str, Any], k: int) -> dict[str, Any]:
    side = getattr(patient, "side", "")
    finger = getattr(patient, "finger", "")
    measure, joint = row["measure"], row["joint"]
    if measure == "active_range":
        code = {
            "coding": [{"system": SNOMED, "code": _ROM_CODE[0], "display": _ROM_CODE[1]}],
            "text": f"Active range of motion, {_JOINT_NAMES.get(joint, joint)} (flexion)",
        }
    else:
        code = {
            "coding": [{"system": LOCAL_SYSTEM, "code": measure, "display": measure}],
            "text": measure.replace("_", " ") + (f" ({joint})" if joint else ""),
        }
    obs: dict[str, Any] = {
        "resourceType": "Observation",
        "id": f"s{record.id}-{k}",
        "status": "final",
        "category": [
            {
                "coding": [
                    {
                        "system": "http://terminology.hl7.org/CodeSystem/observation-category",
                        "code": "exam",
                        "display": "Exam",
                    }
                ]
            }
        ],
        "code": code,
        "subject": {"reference": f"Patient/{patient.id}", "display": patient.code},
        "effectivePeriod": {
            "start": _aware(record.started_at).isoformat(),
            "end": _aware(record.ended_at).isoformat(),
        },
        "method": {"text": f"exotwin session {record.id} ({record.kind}), derived by the twin"},
        "valueQuantity": _quantity(float(row["value"]), row["unit"]),
    }
    if joint and measure in ("active_range", "stiffness_scale"):
        obs["bodySite"] = {"text": f"{_JOINT_NAMES.get(joint, joint)}, {side} {finger} finger"}
    if measure == "active_range":
        obs["component"] = [
            {
                "code": {"coding": [{"system": LOCAL_SYSTEM, "code": f"flexion_{end}"}]},
                "valueQuantity": _quantity(float(row[key]), "deg"),
            }
            for end, key in (("min", "low"), ("max", "high"))
        ]
    elif row["low"] is not None:
        obs["referenceRange"] = [
            {
                "low": _quantity(float(row["low"]), row["unit"]),
                "high": _quantity(float(row["high"]), row["unit"]),
                "text": "confidence interval of the identification",
            }
        ]
    return obs


def fhir_bundle(patient: Any, records: list[Any]) -> dict[str, Any]:
    """A FHIR R4 ``collection`` Bundle of the patient's measures, validated.

    Raises:
        pydantic.ValidationError: a resource does not validate (a bug, never user input).
    """
    from fhir.resources.R4B.bundle import Bundle

    entries = []
    for record in sorted(records, key=lambda r: (_aware(r.started_at), r.id or 0)):
        for k, row in enumerate(measure_rows(record)):
            if row["value"] is None:
                continue
            obs = _observation(patient, record, row, k)
            entries.append({"fullUrl": f"urn:uuid:exotwin-{obs['id']}", "resource": obs})
    bundle = {
        "resourceType": "Bundle",
        "type": "collection",
        "timestamp": datetime.now(UTC).isoformat(),
        "entry": entries,
    }
    Bundle.model_validate(bundle)  # fhir.resources: the R4 structure, types and cardinalities
    return bundle


# ---------------------------------------------------------------------------- CSV
def course_csv(records: list[Any]) -> str:
    """One row per session and measure (:data:`CSV_COLUMNS`)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for record in sorted(records, key=lambda r: (_aware(r.started_at), r.id or 0)):
        for row in measure_rows(record):
            writer.writerow(
                {
                    "session_id": record.id,
                    "started_at": _aware(record.started_at).isoformat(),
                    "patient_version": record.patient_version,
                    "plan_id": "" if record.plan_id is None else record.plan_id,
                    "plan_name": _plan_name(record) or "",
                    **{k: ("" if v is None else v) for k, v in row.items()},
                }
            )
    return buffer.getvalue()


def read_course_csv(text: str) -> list[dict[str, Any]]:
    """Rows of :func:`course_csv` with numbers as numbers and empty cells as ``None``."""
    out = []
    for row in csv.DictReader(io.StringIO(text)):
        parsed: dict[str, Any] = {}
        for key in CSV_COLUMNS:
            value = row[key]
            if key in ("session_id", "patient_version", "plan_id"):
                parsed[key] = int(value) if value else None
            elif key in ("value", "low", "high"):
                parsed[key] = float(value) if value else None
            else:
                parsed[key] = value
        out.append(parsed)
    return out
