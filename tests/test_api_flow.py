"""The planning API end to end on a real SQLite database: sign in → patient → plan →
simulate → results, the downloads and the audit log."""

from __future__ import annotations

import math

import _service_support as support
import numpy as np
import pytest
from _service_support import PATIENT, PLAN

from app.planning import fit_patient
from patients.model import PatientPublic
from twin import ReducedDynamics

client, auth, settings = support.client, support.auth, support.settings

API = "/api/v1"


def test_whole_flow(client, auth):
    # patient
    r = client.post(f"{API}/patients/", json=PATIENT, headers=auth)
    assert r.status_code == 201, r.text
    patient = r.json()
    assert patient["version"] == 1 and patient["changed_by"] == "alice"
    assert len(patient["phalanx_lengths_used_mm"]) == 3
    r = client.get(f"{API}/patients/", headers=auth)
    assert r.json()["count"] == 1 and r.json()["data"][0]["code"] == "P001"
    assert client.get(f"{API}/patients/{patient['id']}", headers=auth).json()["id"] == patient["id"]

    # plan
    r = client.post(f"{API}/plans/", json=PLAN, headers=auth)
    assert r.status_code == 201, r.text
    plan = r.json()
    assert plan["duration_s"] == 10.0 and plan["version"] == 1

    # simulate (first: tabulation built; second: cached)
    body = {"patient_id": patient["id"], "plan_id": plan["id"]}
    r = client.post(f"{API}/simulations/", json=body, headers=auth)
    assert r.status_code == 201, r.text
    sim = r.json()
    assert sim["summary"]["mode"] == "tabulated"
    assert sim["summary"]["tabulation_cache_hit"] is False
    assert sim["duration_s"] == 10.0 and sim["summary"]["termination"] is None
    res = sim["result"]
    series = res["series"]
    n = len(series["time_s"])
    assert 900 <= n <= 1001
    assert series["time_s"][0] == 0.0 and abs(series["time_s"][-1] - 10.0) < 1e-9
    for key in ("motor_torque_nm", "crank_angle_deg", "crank_velocity_deg_s", "fingertip_force_n"):
        assert len(series[key]) == n
    assert set(series["joint_angles_deg"]) == {"mcp", "pip", "dip"}
    assert list(series["cuff_force_n"]) == ["proximal", "middle", "distal"]
    assert max(series["motor_torque_nm"]) == 0.05
    fam = res["force_angle_map"]
    assert len(fam["crank_angle_deg"]) == len(fam["fingertip_force_n"]) == n
    assert len(fam["cuff_force_n"]) == len(fam["crank_velocity_deg_s"]) == n
    # the largest cuff force is the direct model's loop multiplier at that state
    k = max(range(n), key=lambda i: fam["cuff_force_n"][i])
    fitted = fit_patient(PatientPublic.model_validate(patient))
    state = ReducedDynamics(fitted.mechanism, passive=fitted.passive).evaluate(
        math.radians(series["crank_angle_deg"][k]),
        math.radians(series["crank_velocity_deg_s"][k]),
        series["motor_torque_nm"][k],
    )
    direct = [float(np.linalg.norm(f)) for f in state.cuff_forces]
    assert fam["cuff_force_n"][k] == pytest.approx(max(direct), rel=1e-3, abs=1e-3)
    assert [series["cuff_force_n"][c][k] for c in series["cuff_force_n"]] == pytest.approx(
        direct, rel=1e-3, abs=1e-3
    )
    assert max(direct) > 0.1  # N: the linkage does press on the finger
    rom = {"mcp": (0.0, 90.0), "pip": (0.0, 100.0), "dip": (0.0, 90.0)}  # AAOS defaults
    for joint, rng in res["joint_ranges_deg"].items():
        assert rng["min"] <= rng["max"]
        assert (res["patient_rom_deg"][joint]["min"], res["patient_rom_deg"][joint]["max"]) == (
            rom[joint]
        )
        assert rom[joint][0] - 1.0 <= rng["min"] and rng["max"] <= rom[joint][1] + 1.0
    # the gentle plan stays inside every limit and the ROM: the true answer is no warning
    limits, summary = res["limits"], sim["summary"]
    assert summary["peak_fingertip_force_n"] <= limits["max_fingertip_force_n"]
    assert summary["peak_cuff_force_n"] <= limits["max_cuff_force_n"]
    assert summary["peak_crank_speed_deg_s"] <= limits["max_crank_speed_deg_s"]
    assert sim["warnings"] == []

    r = client.post(f"{API}/simulations/", json=body, headers=auth)
    assert r.json()["summary"]["tabulation_cache_hit"] is True

    # results again, list, downloads
    got = client.get(f"{API}/simulations/{sim['id']}", headers=auth).json()
    assert got["result"]["series"]["time_s"] == series["time_s"]
    listing = client.get(f"{API}/simulations/?patient_id={patient['id']}", headers=auth).json()
    assert listing["count"] == 2 and "result" not in listing["data"][0]
    r = client.get(f"{API}/simulations/{sim['id']}/csv", headers=auth)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    lines = [ln for ln in r.text.splitlines() if not ln.startswith("#")]
    assert lines[0].startswith("time_s,motor_torque_nm,crank_angle_deg")
    assert "mcp_angle_deg" in lines[0] and len(lines) == n + 1
    r = client.get(f"{API}/simulations/{sim['id']}/report.png", headers=auth)
    assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"

    # audit: who read / changed / simulated which patient
    audit = client.get(f"{API}/utils/audit?patient_id={patient['id']}", headers=auth).json()
    actions = {entry["action"] for entry in audit}
    assert {"patient.create", "patient.read", "simulation.run", "simulation.csv"} <= actions
    assert all(entry["username"] == "alice" for entry in audit)


def test_patient_edit_makes_new_version_and_new_tabulation(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    body = {"patient_id": patient["id"], "plan_id": plan["id"]}
    first = client.post(f"{API}/simulations/", json=body, headers=auth).json()
    r = client.patch(
        f"{API}/patients/{patient['id']}",
        json={"version": 1, "change_note": "re-measured", "changes": {"hand_length_mm": 200}},
        headers=auth,
    )
    assert r.status_code == 200, r.text
    assert r.json()["version"] == 2 and r.json()["hand_length_mm"] == 200
    second = client.post(f"{API}/simulations/", json=body, headers=auth).json()
    assert second["patient_version"] == 2
    assert second["summary"]["tabulation_cache_hit"] is False
    assert (
        first["result"]["series"]["crank_angle_deg"]
        != second["result"]["series"]["crank_angle_deg"]
    )
    history = client.get(f"{API}/patients/{patient['id']}/history", headers=auth).json()
    assert [v["version"] for v in history] == [1, 2]


def test_contact_scenarios_and_warnings(client, auth):
    strict = {
        **PATIENT,
        "code": "P002",
        "rom": {"mcp": {"min_deg": 0, "max_deg": 30}},
        "limits": {
            "max_fingertip_force_n": 0.5,
            "max_cuff_force_n": 1.0,
            "max_crank_speed_deg_s": 5,
        },
    }
    patient = client.post(f"{API}/patients/", json=strict, headers=auth).json()
    seg = {
        "peak_torque_nm": 0.2,
        "ramp_up_s": 0.5,
        "hold_s": 1.0,
        "ramp_down_s": 0.5,
        "rest_s": 0.5,
    }
    codes = {}
    for contact in (
        {"kind": "free"},
        {
            "kind": "elastic",
            "size_mm": 40,
            "stiffness_n_per_mm": 0.5,
            "contact_crank_angle_deg": 50,
        },
        {"kind": "isometric", "crank_angle_deg": 50, "stiffness_n_per_mm": 20},
    ):
        plan = client.post(
            f"{API}/plans/", json={**PLAN, "segments": [seg], "contact": contact}, headers=auth
        ).json()
        r = client.post(
            f"{API}/simulations/",
            json={"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.002},
            headers=auth,
        )
        assert r.status_code == 201, r.text
        sim = r.json()
        codes[contact["kind"]] = {w["code"] for w in sim["warnings"]}
        for w in sim["warnings"]:
            assert (w["message"] and w["value"] > w["limit"]) or w["code"] in (
                "rom_exceeded",
                "end_stop",
            )
        if contact["kind"] != "free":
            # above the 0.5 N limit, and the warning reports exactly that peak
            peak = sim["summary"]["peak_fingertip_force_n"]
            assert peak > 0.5
            (tip,) = [w for w in sim["warnings"] if w["code"] == "fingertip_force_exceeded"]
            assert tip["limit"] == 0.5 and tip["value"] == pytest.approx(peak, rel=1e-6)
    assert "rom_exceeded" in codes["free"]  # MCP flexes beyond the 30° measured ROM
    assert "crank_speed_exceeded" in codes["free"]
    assert "cuff_force_exceeded" in codes["free"]
    assert "fingertip_force_exceeded" in codes["isometric"]
    assert "fingertip_force_exceeded" in codes["elastic"]


def test_3d_view_endpoints_without_viewer(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    sim = client.post(
        f"{API}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"]},
        headers=auth,
    ).json()
    assert client.get(f"{API}/utils/viewer", headers=auth).json()["enabled"] is False
    r = client.post(f"{API}/patients/{patient['id']}/view", headers=auth)
    assert r.status_code == 409 and "not running" in r.json()["detail"]
    assert client.post(f"{API}/simulations/{sim['id']}/view", headers=auth).status_code == 409


def test_plan_update_and_delete(client, auth):
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    r = client.patch(
        f"{API}/plans/{plan['id']}", json={"version": 1, "repetitions": 3}, headers=auth
    )
    assert r.status_code == 200 and r.json()["version"] == 2 and r.json()["duration_s"] == 30.0
    assert client.get(f"{API}/plans/", headers=auth).json()["count"] == 1
    # archive before delete (owner or admin)
    assert client.delete(f"{API}/plans/{plan['id']}", headers=auth).status_code == 409
    assert client.post(f"{API}/plans/{plan['id']}/archive", headers=auth).status_code == 200
    assert client.delete(f"{API}/plans/{plan['id']}", headers=auth).status_code == 200
    assert client.get(f"{API}/plans/{plan['id']}", headers=auth).status_code == 404


def test_page_and_vendored_plotly(client):
    r = client.get("/")
    assert r.status_code == 200 and "spasticity prior is a planning prior" in r.text
    assert "cdn" not in r.text.lower()
    assert "default-src 'self'" in r.headers["content-security-policy"]
    js = client.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000
    assert client.get("/static/app.js").status_code == 200
    assert client.get(f"{API}/openapi.json").json()["info"]["title"] == "exotwin planning service"
    assert client.get("/docs").status_code == 200


def test_rest_pose_is_the_default_start(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    still = {**PLAN, "segments": [{**PLAN["segments"][0], "peak_torque_nm": 0.0}]}
    plan = client.post(f"{API}/plans/", json=still, headers=auth).json()
    body = {"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.002}
    rest = client.post(f"{API}/simulations/", json=body, headers=auth).json()
    speeds = [abs(v) for v in rest["result"]["series"]["crank_velocity_deg_s"]]
    assert max(speeds) < 1.0  # no torque, starting at rest: the finger stays put
    straight = client.post(
        f"{API}/simulations/", json={**body, "initial_crank_angle_deg": 0.0}, headers=auth
    ).json()
    series = straight["result"]["series"]
    assert series["crank_angle_deg"][0] == 0.0
    # released from the straight pose, the passive finger settles into its rest pose
    assert abs(series["crank_angle_deg"][-1] - rest["result"]["series"]["crank_angle_deg"][0]) < 2.0
