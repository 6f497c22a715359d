"""Downloads of a simulation: the CSV of the time series and a one-page PNG report.

The report is drawn server-side with matplotlib's object API (``Figure`` + Agg canvas, no
pyplot state, so it is safe in worker threads).
"""

from __future__ import annotations

import csv
import io
import textwrap
from typing import Any

__all__ = ["csv_text", "report_png"]

_NOTICE = "Spasticity prior = planning prior, not clinical truth."


def csv_text(result: dict[str, Any], header: dict[str, Any] | None = None) -> str:
    """The decimated series as CSV (one column per quantity, units in the names).

    Args:
        result: ``Simulation.result``.
        header: ``key: value`` pairs written first as ``# key: value`` comment lines.
    """
    s = result["series"]
    columns: list[tuple[str, list[float]]] = [
        ("time_s", s["time_s"]),
        ("motor_torque_nm", s["motor_torque_nm"]),
        ("crank_angle_deg", s["crank_angle_deg"]),
        ("crank_velocity_deg_s", s["crank_velocity_deg_s"]),
        ("fingertip_force_n", s["fingertip_force_n"]),
        ("fingertip_force_x_n", s["fingertip_force_x_n"]),
        ("fingertip_force_z_n", s["fingertip_force_z_n"]),
    ]
    columns += [(f"cuff_{k}_force_n", v) for k, v in s["cuff_force_n"].items()]
    columns += [(f"{k}_angle_deg", v) for k, v in s["joint_angles_deg"].items()]
    buf = io.StringIO()
    for key, value in (header or {}).items():
        buf.write(f"# {key}: {value}\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([name for name, _ in columns])
    for row in zip(*(values for _, values in columns), strict=True):
        writer.writerow(row)
    return buf.getvalue()


def report_png(
    result: dict[str, Any],
    summary: dict[str, Any],
    warnings: list[dict[str, Any]],
    title: str,
    lines: list[str],
) -> bytes:
    """A one-page (A4 portrait, 100 dpi) PNG: header, torque, forces, force–angle map,
    joint angles with the ROM band, and the warnings.

    Args:
        result: ``Simulation.result``.
        summary: ``Simulation.summary``.
        warnings: ``Simulation.warnings``.
        title: first line (patient code, plan name).
        lines: further header lines.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = result["series"]
    fig = Figure(figsize=(8.27, 11.69), dpi=100)
    FigureCanvasAgg(fig)
    fig.text(0.06, 0.975, title, fontsize=13, weight="bold", va="top")
    header = [textwrap.fill(line, 125) for line in [*lines, _NOTICE]]
    fig.text(0.06, 0.952, "\n".join(header), fontsize=8, va="top")
    grid = fig.add_gridspec(
        4, 2, left=0.09, right=0.95, top=0.88, bottom=0.2, hspace=0.55, wspace=0.3
    )
    t = s["time_s"]

    ax = fig.add_subplot(grid[0, 0])
    ax.plot(t, s["motor_torque_nm"], color="0.3")
    ax.set(title="Torque profile", xlabel="time (s)", ylabel="crank torque (N·m)")

    ax = fig.add_subplot(grid[0, 1])
    ax.plot(t, s["fingertip_force_n"], label="fingertip")
    for name, values in s["cuff_force_n"].items():
        ax.plot(t, values, label=f"cuff {name}", lw=0.9)
    ax.set(title="Forces vs time", xlabel="time (s)", ylabel="force (N)")
    ax.legend(fontsize=6)

    ax = fig.add_subplot(grid[1:3, 0])
    fam = result["force_angle_map"]
    sc = ax.scatter(
        fam["crank_angle_deg"],
        fam["fingertip_force_n"],
        c=fam["crank_velocity_deg_s"],
        s=4,
        cmap="viridis",
        label="fingertip",
    )
    ax.scatter(
        fam["crank_angle_deg"],
        fam["cuff_force_n"],
        c=fam["crank_velocity_deg_s"],
        s=4,
        cmap="viridis",
        marker="^",
        label="largest cuff",
    )
    fig.colorbar(sc, ax=ax, label="crank velocity (deg/s)")
    ax.set(title="Force–angle map", xlabel="crank angle (deg)", ylabel="force (N)")
    ax.legend(fontsize=6)

    ax = fig.add_subplot(grid[1:3, 1])
    colors = {"mcp": "tab:blue", "pip": "tab:green", "dip": "tab:red"}
    for joint, values in s["joint_angles_deg"].items():
        rom = result["patient_rom_deg"].get(joint)
        c = colors.get(joint, "k")
        if rom:
            ax.axhline(rom["min"], color=c, lw=0.6, ls=":")
            ax.axhline(rom["max"], color=c, lw=0.6, ls=":")
            ax.axhspan(rom["min"], rom["max"], color=c, alpha=0.04)
        ax.plot(t, values, color=c, label=joint.upper())
    ax.set(title="Joint angles (band: patient ROM)", xlabel="time (s)", ylabel="flexion (deg)")
    ax.legend(fontsize=6)

    ax = fig.add_subplot(grid[3, :])
    ax.axis("off")
    text = [
        f"Peak fingertip force {summary['peak_fingertip_force_n']:.2f} N · peak cuff force "
        f"{summary['peak_cuff_force_n']:.2f} N · peak crank speed "
        f"{summary['peak_crank_speed_deg_s']:.0f} deg/s",
        _accuracy_line(summary),
        "Predicted ranges: "
        + ", ".join(
            f"{j.upper()} {r['min']:.0f}–{r['max']:.0f}°"
            for j, r in result["joint_ranges_deg"].items()
        ),
        "",
        "Warnings:" if warnings else "No warnings: within the patient's ROM and limits.",
        *[f"• {w['message']}" for w in warnings[:12]],
    ]
    wrapped = [textwrap.fill(line, 120, subsequent_indent="   ") for line in text]
    ax.text(0.0, 1.0, "\n".join(wrapped), fontsize=8, va="top")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _accuracy_line(summary: dict[str, Any]) -> str:
    """The run's accuracy evidence in one line (older stored runs have none)."""
    accuracy = summary.get("accuracy") or {}
    if not accuracy:
        return "Accuracy evidence: not recorded for this run (simulated before it was added)."
    relative = accuracy.get("energy_balance_relative")
    share = f" ({relative:.1e} of the peak kinetic energy)" if relative is not None else ""
    impact = accuracy.get("impact_loss_J") or 0.0
    return (
        f"Accuracy: largest local error {accuracy.get('max_local_error_rad') or 0.0:.1e} rad "
        f"(tolerance {accuracy.get('tolerance_rad_per_s') or 0.0:.0e} rad/s); energy balance "
        f"residual {accuracy.get('energy_balance_residual_J') or 0.0:.1e} J{share}; "
        f"impact loss at the hold {impact * 1e3:.3g} mJ"
    )
