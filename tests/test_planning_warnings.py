"""Plan warnings (app/planning.py): every code, both ROM bounds, exact values (issue 16).

Unit cases on hand-made series (the value, limit and time of each warning are known), then
the extension (lower ROM bound) warning end to end through the API with a real simulation.
"""

from __future__ import annotations

import _service_support as support
import numpy as np
import pytest
from _service_support import PATIENT, PLAN

from app.planning import compute_warnings

client, auth, settings = support.client, support.auth, support.settings

API = "/api/v1"
LIMITS = {"max_fingertip_force_n": 5.0, "max_cuff_force_n": 10.0, "max_crank_speed_deg_s": 90.0}
ROM = {"mcp": (20.0, 70.0), "pip": (0.0, 100.0)}
TIME = np.arange(11) / 10.0  # s (exact tenths)


def _warnings(mcp, tip=None, cuffs=None, speed=None, pip=None):
    return compute_warnings(
        {"mcp": np.asarray(mcp, float), "pip": np.asarray(pip or [50.0] * 11, float)},
        TIME,
        np.asarray(tip if tip is not None else np.zeros(11), float),
        np.asarray(cuffs if cuffs is not None else np.zeros((11, 2)), float),
        np.asarray(speed if speed is not None else np.zeros(11), float),
        ROM,
        LIMITS,
        ["proximal", "middle"],
    )


def test_inside_everything_no_warning():
    assert _warnings([20.4, 30, 40, 50, 60, 69.6, 70.5, 60, 50, 40, 30]) == []


def test_extension_below_the_rom_lower_bound_is_warned():
    """MCP extends to 15° (ROM 20–70°) at t = 0.3 s: one warning at the minimum."""
    mcp = [30, 25, 20, 15, 18, 22, 30, 40, 50, 60, 65]
    (warning,) = _warnings(mcp)
    assert warning["code"] == "rom_exceeded" and warning["joint"] == "mcp"
    assert warning["value"] == 15.0 and warning["limit"] == 20.0
    assert warning["time_s"] == pytest.approx(0.3) and warning["unit"] == "deg"
    assert warning["message"] == (
        "MCP extends to 15.0° at t = 0.30 s, beyond the patient's passive ROM 20–70°"
    )


def test_flexion_above_the_rom_upper_bound_is_warned():
    mcp = [30, 40, 50, 60, 70, 75, 80, 72, 60, 50, 40]
    (warning,) = _warnings(mcp)
    assert (warning["value"], warning["limit"], warning["time_s"]) == (80.0, 70.0, 0.6)
    assert warning["message"].startswith("MCP reaches 80.0° flexion at t = 0.60 s")


def test_both_bounds_in_one_run_give_two_warnings():
    mcp = [30, 10, 30, 50, 71, 90, 50, 30, 25, 21, 20]
    codes = [(w["code"], w["limit"], w["value"]) for w in _warnings(mcp)]
    assert codes == [("rom_exceeded", 70.0, 90.0), ("rom_exceeded", 20.0, 10.0)]


def test_rom_tolerance_is_half_a_degree():
    assert _warnings([19.6] + [30] * 10) == []
    (low,) = _warnings([19.4] + [30] * 10)
    assert low["value"] == 19.4


def test_force_and_speed_warnings_report_the_peak():
    tip = [0, 1, 2, 6, 7.5, 3, 0, 0, 0, 0, 0]  # N, limit 5
    cuffs = np.zeros((11, 2))
    cuffs[8] = (4.0, 12.5)  # the middle cuff passes 10 N at t = 0.8 s
    speed = [0, -100, -120, 0, 50, 0, 0, 0, 0, 0, 0]  # deg/s, |−120| > 90
    out = {w["code"]: w for w in _warnings([40] * 11, tip, cuffs, speed)}
    assert set(out) == {"fingertip_force_exceeded", "cuff_force_exceeded", "crank_speed_exceeded"}
    tip_w = out["fingertip_force_exceeded"]
    assert (tip_w["value"], tip_w["limit"], tip_w["time_s"]) == (7.5, 5.0, 0.4)
    cuff_w = out["cuff_force_exceeded"]
    assert (cuff_w["cuff"], cuff_w["value"], cuff_w["time_s"]) == ("middle", 12.5, 0.8)
    assert "cuff force on the middle reaches 12.50 N" in cuff_w["message"]
    speed_w = out["crank_speed_exceeded"]
    assert (speed_w["value"], speed_w["limit"], speed_w["time_s"]) == (120.0, 90.0, 0.2)
    # exactly at a limit is not above it
    assert _warnings([40] * 11, [5.0] * 11, np.full((11, 2), 10.0), [90.0] * 11) == []


def test_extension_warning_end_to_end(client, auth):
    """A plan that extends the finger past a measured MCP minimum of 30° is warned about."""
    patient = client.post(
        f"{API}/patients/",
        json={**PATIENT, "code": "P-EXT", "rom": {"mcp": {"min_deg": 30, "max_deg": 90}}},
        headers=auth,
    ).json()
    segment = {"peak_torque_nm": -0.05, "ramp_up_s": 0.5, "hold_s": 1.0, "ramp_down_s": 0.5}
    plan = client.post(f"{API}/plans/", json={**PLAN, "segments": [segment]}, headers=auth).json()
    r = client.post(
        f"{API}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.002},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    sim = r.json()
    lowest = sim["result"]["joint_ranges_deg"]["mcp"]["min"]
    assert lowest < 29.5  # the extension torque does take the MCP below 30°
    rom = [w for w in sim["warnings"] if w["code"] == "rom_exceeded" and w["joint"] == "mcp"]
    assert len(rom) == 1
    assert rom[0]["limit"] == 30.0 and rom[0]["value"] == pytest.approx(lowest, abs=1e-3)
    assert rom[0]["message"].startswith("MCP extends to")
