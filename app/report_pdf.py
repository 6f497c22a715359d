"""The printable one-page plan report (PDF, A4 portrait) of one simulation.

What a therapist files with the session plan: the patient's clinic code and version, the
plan version that ran in clinical words, the predicted joint ranges and peak forces against
the patient's limits, the warnings (STOP / CAUTION), whether each patient parameter was
measured or comes from a prior, a joint-angle plot with the ROM bands, and the disclaimer.

Drawn with fpdf2 (text, tables) and matplotlib's object API (the plot, as a PNG; no pyplot
state, so it is safe in worker threads). The fonts are the DejaVu fonts that ship with
matplotlib (Unicode: °, –, ·), embedded, so ``pdftotext`` reads the words back.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["DISCLAIMER", "parameter_status", "report_pdf", "warning_line"]

#: Printed at the foot of every report.
DISCLAIMER = (
    "Disclaimer: exotwin is a planning aid, not a medical device and not a substitute for "
    "clinical judgement. Predictions come from a model of the exoskeleton and of the finger; "
    "the spasticity prior is a planning prior, not clinical truth. Parameters marked 'prior' "
    "were not measured on this patient: measure them before relying on predicted forces. "
    "Watch the patient during every session and stop at any sign of discomfort."
)

_JOINTS = {"mcp": "MCP", "pip": "PIP", "dip": "DIP"}
_AAOS = {"mcp": "0–90°", "pip": "0–100°", "dip": "0–90°"}
_RAD = re.compile(r"\[(-?[\d.]+), (-?[\d.]+)\] rad")


def _n(x: float | None, digits: int = 1) -> str:
    """A number for people: at most ``digits`` decimals, no trailing zeros or float noise."""
    if x is None:
        return "–"
    text = f"{float(x):.{digits}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def warning_line(w: dict[str, Any], planned_s: float | None = None) -> str:
    """One warning in the page's words, with its severity: ``"STOP: PIP reaches 72°…"``.

    Args:
        w: A stored warning (``code``, ``value``, ``limit``, ``time_s``, ``joint``/``cuff``).
        planned_s: The plan's duration [s] (for a run cut short).
    """
    code, value, limit = w.get("code"), w.get("value"), w.get("limit")
    at = f" at {_n(w['time_s'], 2)} s" if w.get("time_s") is not None else ""
    severity = w.get("severity")
    if code == "rom_exceeded" and value is not None and limit is not None:
        over = abs(value - limit)
        severity = severity or ("caution" if over < 5 else "stop")
        text = (
            f"{_JOINTS.get(w.get('joint', ''), w.get('joint', ''))} reaches {_n(value)}°{at}, "
            f"{_n(over)}° beyond the patient's passive ROM"
        )
    elif code == "fingertip_force_exceeded":
        text = f"Fingertip force reaches {_n(value, 2)} N{at}, above the limit {_n(limit)} N"
    elif code == "cuff_force_exceeded":
        text = (
            f"Cuff force on the {w.get('cuff') or 'cuff'} reaches {_n(value, 2)} N{at}, above "
            f"the limit {_n(limit)} N"
        )
    elif code == "crank_speed_exceeded":
        text = f"Movement speed reaches {_n(value, 0)}°/s{at}, above the limit {_n(limit, 0)}°/s"
    elif code == "end_stop":
        planned = planned_s if planned_s is not None else limit
        text = (
            f"Stopped at {_n(value)} s of {_n(planned)} s: the plan drives the device into its "
            "mechanical end stop (the run ends there; lower the target or the torque)"
        )
    else:
        text = _RAD.sub(
            lambda m: (
                f"{float(m[1]) * 57.29577951308232:.0f}° to {float(m[2]) * 57.29577951308232:.0f}°"
            ),
            str(w.get("message", code)),
        )
    return f"{(severity or 'stop').upper()}: {text}."


def parameter_status(patient: Any) -> list[tuple[str, str, str]]:
    """Each patient parameter the twin uses: ``(parameter, value, "measured" | "prior …")``.

    Args:
        patient: A ``patients.PatientPublic`` (the version the run used).
    """
    rows = [("Hand length", f"{_n(patient.hand_length_mm)} mm", "measured")]
    used = patient.phalanx_lengths_used_mm
    for name, key, value in zip(
        ("proximal", "middle", "distal"),
        ("proximal_mm", "middle_mm", "distal_mm"),
        used,
        strict=True,
    ):
        measured = getattr(patient.phalanx_lengths, key) is not None
        rows.append(
            (
                f"Phalanx length, {name}",
                f"{_n(value)} mm",
                "measured" if measured else "prior: predicted from the hand length",
            )
        )
    rom = patient.rom.resolved_deg()
    for joint, label in _JOINTS.items():
        lo, hi = rom[joint]
        measured = getattr(patient.rom, joint) is not None
        rows.append(
            (
                f"{label} passive ROM",
                f"{_n(lo, 0)}–{_n(hi, 0)}°",
                "measured" if measured else f"prior: AAOS normal {_AAOS[joint]}",
            )
        )
    for joint, label in _JOINTS.items():
        measured = getattr(patient.passive, joint) is not None
        rows.append(
            (
                f"{label} passive stiffness",
                "fitted curve" if measured else f"Modified Ashworth {patient.ashworth}",
                "measured" if measured else "prior: literature (PMC7775510) scaled by Ashworth",
            )
        )
    limits = patient.limits
    rows.append(
        (
            "Safety limits",
            f"fingertip {_n(limits.max_fingertip_force_n)} N, cuff "
            f"{_n(limits.max_cuff_force_n)} N, speed {_n(limits.max_crank_speed_deg_s, 0)}°/s",
            "set by the therapist",
        )
    )
    return rows


def _plan_lines(plan: dict[str, Any] | None) -> list[str]:
    if not plan:
        return ["(the plan version of this run was not recorded)"]
    notes = plan.get("notes") or ""
    if notes.startswith("Planned by goal:"):
        lines = [x.strip() for x in re.split(r";\s*(?=\d+\. )", notes[16:]) if x.strip()]
    else:
        lines = [
            f"{i + 1}. motor {_n(s['peak_torque_nm'], 3)} N·m "
            f"({'flexion' if s['peak_torque_nm'] >= 0 else 'extension'}), ramp "
            f"{_n(s['ramp_up_s'], 2)} s, hold {_n(s['hold_s'], 2)} s, release "
            f"{_n(s['ramp_down_s'], 2)} s, rest {_n(s.get('rest_s', 0), 2)} s"
            for i, s in enumerate(plan.get("segments", []))
        ]
    contact = plan.get("contact") or {"kind": "free"}
    meets = {
        "free": "nothing (free motion)",
        "elastic": f"an elastic object ({_n(contact.get('size_mm', 0), 0)} mm, "
        f"{_n(contact.get('stiffness_n_per_mm', 0), 2)} N/mm)",
        "isometric": "an isometric hold",
    }.get(contact.get("kind", "free"), str(contact.get("kind")))
    lines.append(
        f"× {plan.get('repetitions', 1)} repetition(s), {_n(plan.get('duration_s', 0), 2)} s in "
        f"all; the fingertip meets {meets}"
    )
    return lines


def _joint_plot_png(result: dict[str, Any]) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = result["series"]
    fig = Figure(figsize=(7.2, 2.1), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colors = {"mcp": "tab:blue", "pip": "tab:green", "dip": "tab:red"}
    for joint, values in s["joint_angles_deg"].items():
        rom = result["patient_rom_deg"].get(joint)
        c = colors.get(joint, "k")
        if rom:
            ax.axhspan(rom["min"], rom["max"], color=c, alpha=0.06)
            ax.axhline(rom["max"], color=c, lw=0.7, ls=":")
        ax.plot(s["time_s"], values, color=c, label=_JOINTS.get(joint, joint))
    ax.set_xlabel("time (s)", fontsize=7)
    ax.set_ylabel("flexion (°)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.legend(fontsize=6, loc="upper right", ncols=3)
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def report_pdf(sim: Any, patient: Any, user_name: str) -> bytes:
    """The one-page PDF report of a stored simulation.

    Args:
        sim: The stored ``app.models.Simulation``.
        patient: The ``patients.PatientPublic`` version the run used.
        user_name: Who printed it.

    Returns:
        The PDF bytes (one A4 page).
    """
    from fpdf import FPDF
    from matplotlib import get_data_path

    fonts = Path(get_data_path()) / "fonts" / "ttf"
    pdf = FPDF(orientation="P", unit="mm", format="A4")
    pdf.set_auto_page_break(False)
    pdf.set_margins(14, 12, 14)
    pdf.add_font("DejaVu", "", str(fonts / "DejaVuSans.ttf"))
    pdf.add_font("DejaVu", "B", str(fonts / "DejaVuSans-Bold.ttf"))
    pdf.add_page()
    width = pdf.epw
    summary, result = sim.summary, sim.result
    plan = summary.get("plan")
    label = plan["label"] if plan else f"plan {sim.plan_id} v{sim.plan_version}"

    def heading(text: str) -> None:
        pdf.set_font("DejaVu", "B", 10)
        pdf.cell(width, 6, text, new_x="LMARGIN", new_y="NEXT")
        pdf.set_font("DejaVu", "", 8)

    pdf.set_font("DejaVu", "B", 14)
    pdf.cell(
        width, 7, f"exotwin plan report — patient {patient.code}", new_x="LMARGIN", new_y="NEXT"
    )
    pdf.set_font("DejaVu", "", 8)
    pdf.multi_cell(
        width,
        4,
        f"Patient {patient.code}, version {patient.version} ({patient.side} {patient.finger}, "
        f"hand length {_n(patient.hand_length_mm)} mm, Modified Ashworth {patient.ashworth}). "
        f"Plan: {label}. Run #{sim.id} on {sim.created_at:%Y-%m-%d %H:%M} UTC; printed by "
        f"{user_name}.",
        new_x="LMARGIN",
        new_y="NEXT",
    )
    heading("Plan")
    for line in _plan_lines(plan):
        pdf.multi_cell(width, 4, line, new_x="LMARGIN", new_y="NEXT")

    planned = summary.get("planned_duration_s")
    warnings = list(sim.warnings)
    if summary.get("termination") and not any(w.get("code") == "end_stop" for w in warnings):
        warnings.insert(
            0, {"code": "end_stop", "value": sim.duration_s, "limit": planned, "unit": "s"}
        )
    heading("Predicted against the patient's limits")
    limits = result.get("limits") or {}
    rows = [("", "predicted", "limit", "")]
    for joint, rng in result["joint_ranges_deg"].items():
        rom = result["patient_rom_deg"][joint]
        inside = rng["min"] >= rom["min"] - 0.5 and rng["max"] <= rom["max"] + 0.5
        rows.append(
            (
                f"{_JOINTS.get(joint, joint)} range",
                f"{_n(rng['min'], 0)}–{_n(rng['max'], 0)}°",
                f"ROM {_n(rom['min'], 0)}–{_n(rom['max'], 0)}°",
                "within" if inside else "EXCEEDS",
            )
        )
    for name, key, lim_key, unit, digits in (
        ("Peak fingertip force", "peak_fingertip_force_n", "max_fingertip_force_n", "N", 2),
        ("Peak cuff force", "peak_cuff_force_n", "max_cuff_force_n", "N", 2),
        ("Peak movement speed", "peak_crank_speed_deg_s", "max_crank_speed_deg_s", "°/s", 0),
    ):
        value, lim = summary.get(key), limits.get(lim_key)
        rows.append(
            (
                name,
                f"{_n(value, digits)} {unit}",
                f"≤ {_n(lim, 1)} {unit}" if lim is not None else "–",
                "within" if lim is None or value <= lim else "EXCEEDS",
            )
        )
    rows.append(
        (
            "Simulated",
            f"{_n(sim.duration_s, 2)} s",
            f"of {_n(planned if planned is not None else sim.duration_s, 2)} s planned",
            "cut short" if summary.get("termination") else "complete",
        )
    )
    _table(pdf, rows, (52, 40, 52, width - 144))

    heading(f"Warnings ({len(warnings)})")
    if not warnings:
        pdf.multi_cell(
            width,
            4,
            "None: within the patient's ROM and force/speed limits.",
            new_x="LMARGIN",
            new_y="NEXT",
        )
    for w in warnings[:10]:
        pdf.multi_cell(width, 4, "• " + warning_line(w, planned), new_x="LMARGIN", new_y="NEXT")
    if len(warnings) > 10:
        pdf.multi_cell(width, 4, f"… and {len(warnings) - 10} more (see the page).")

    heading("Joint angles (bands: the patient's passive ROM)")
    pdf.image(io.BytesIO(_joint_plot_png(result)), w=width, h=width * 2.1 / 7.2)

    heading("Patient parameters: measured or prior")
    _table(
        pdf, [("parameter", "value", "status"), *parameter_status(patient)], (52, 62, width - 114)
    )

    pdf.ln(2)
    pdf.set_font("DejaVu", "", 7)
    pdf.multi_cell(width, 3.4, DISCLAIMER, border=1, new_x="LMARGIN", new_y="NEXT")
    out = pdf.output()
    return bytes(out)


def _table(pdf: Any, rows: Sequence[tuple[str, ...]], widths: tuple[float, ...]) -> None:
    for i, row in enumerate(rows):
        pdf.set_font("DejaVu", "B" if i == 0 else "", 7.5)
        for text, w in zip(row, widths, strict=True):
            pdf.cell(w, 4.2, text, border="B" if i == 0 else 0)
        pdf.ln(4.2)
    pdf.set_font("DejaVu", "", 8)
