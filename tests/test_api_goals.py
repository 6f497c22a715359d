"""``POST /api/v1/plans/goal``: plan by goal — derive the motor plan, save it, simulate it.

Real app, real SQLite, real Pinocchio-fitted patient and tabulated twin; no mocks.
"""

from __future__ import annotations

from typing import Any

import _service_support as support
from _service_support import PATIENT

client, auth, settings = support.client, support.auth, support.settings

GOAL = "/api/v1/plans/goal"


def _patient(client, auth, **extra: Any) -> dict[str, Any]:
    r = client.post("/api/v1/patients/", json={**PATIENT, **extra}, headers=auth)
    assert r.status_code == 201, r.text
    return r.json()


def _pip_goal(**extra: Any) -> dict[str, Any]:
    return {
        "kind": "joint_angle",
        "joint": "pip",
        "angle_deg": 60,
        "ramp_s": 2,
        "hold_s": 3,
        **extra,
    }


def test_pip_goal_is_derived_saved_and_met_in_the_returned_simulation(client, auth):
    p = _patient(client, auth)
    r = client.post(
        GOAL,
        json={"patient_id": p["id"], "name": "PIP 60", "goals": [_pip_goal()]},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    out = r.json()
    seg = out["plan"]["segments"][0]
    assert 0 < seg["peak_torque_nm"] <= 1  # derived, + = flexion
    assert seg["ramp_up_s"] >= 2 and seg["hold_s"] == 3 and seg["ramp_down_s"] == 2
    assert "PIP to 60°" in out["plan"]["notes"]
    # the simulation is the one the page plots, stored like POST /simulations/
    sim = out["simulation"]
    assert sim["plan_id"] == out["plan"]["id"] and sim["patient_id"] == p["id"]
    pip = sim["result"]["series"]["joint_angles_deg"]["pip"]
    assert abs(max(pip) - 60) <= 2, max(pip)
    assert abs(out["goals"][0]["achieved"] - 60) <= 2 and out["goals"][0]["unit"] == "deg"
    stored = client.get(f"/api/v1/simulations/{sim['id']}", headers=auth).json()
    assert stored["result"]["series"]["joint_angles_deg"]["pip"] == pip
    # re-planning the saved plan updates it (version 2), a stale version is a 409
    body = {"patient_id": p["id"], "name": "PIP 55", "goals": [_pip_goal(angle_deg=55)]}
    r2 = client.post(
        GOAL, json={**body, "plan_id": out["plan"]["id"], "plan_version": 1}, headers=auth
    )
    assert r2.status_code == 201, r2.text
    assert r2.json()["plan"]["version"] == 2 and r2.json()["plan"]["name"] == "PIP 55"
    r3 = client.post(
        GOAL, json={**body, "plan_id": out["plan"]["id"], "plan_version": 1}, headers=auth
    )
    assert r3.status_code == 409 and "PIP 55" in r3.json()["detail"]["message"]


def test_bad_goal_is_422_naming_field_and_range(client, auth):
    p = _patient(client, auth)
    r = client.post(
        GOAL, json={"patient_id": p["id"], "goals": [_pip_goal(angle_deg=200)]}, headers=auth
    )
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "goals", 0, "joint_angle", "angle_deg"]
    assert "130" in err["msg"]
    r = client.post(
        GOAL, json={"patient_id": p["id"], "goals": [_pip_goal(ramp_s=0.1)]}, headers=auth
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "ramp_s"
    assert "0.3" in r.json()["detail"][0]["msg"]


def test_impossible_goal_names_the_binding_limit(client, auth):
    p = _patient(client, auth, rom={"pip": {"min_deg": 0, "max_deg": 70}})
    r = client.post(
        GOAL, json={"patient_id": p["id"], "goals": [_pip_goal(angle_deg=90)]}, headers=auth
    )
    assert r.status_code == 422, r.text
    err = r.json()["detail"][0]
    assert err["type"] == "infeasible" and err["loc"] == ["body", "goals", 0, "angle_deg"]
    assert err["ctx"]["binding"] == "rom:pip" and err["ctx"]["unit"] == "deg"
    assert err["ctx"]["limit"] == 70 and "passive ROM" in err["msg"]
    # a fingertip force in free motion: the contact is what to change
    force = {"kind": "fingertip_force", "force_n": 2}
    r = client.post(GOAL, json={"patient_id": p["id"], "goals": [force]}, headers=auth)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "contact", "kind"]
    assert "object" in r.json()["detail"][0]["msg"]


def test_finger_flexion_percent_and_two_segments(client, auth):
    p = _patient(client, auth)
    goals = [
        {"kind": "finger_flexion", "percent_rom": 40, "ramp_s": 2, "hold_s": 2},
        _pip_goal(angle_deg=50, hold_s=2),
    ]
    r = client.post(GOAL, json={"patient_id": p["id"], "goals": goals}, headers=auth)
    assert r.status_code == 201, r.text
    out = r.json()
    assert len(out["plan"]["segments"]) == 2
    flex, pip = out["goals"]
    assert flex["percent_rom"] == 40 and flex["joint"] in ("mcp", "pip", "dip")
    assert abs(flex["error"]) <= 2, flex
    assert abs(pip["achieved"] - 50) <= 2, pip
    # the finger flexion at the first segment's peak is ≈ 40 % of the patient's ROM
    res = out["simulation"]["result"]
    t = res["series"]["time_s"]
    end = out["plan"]["segments"][0]["ramp_up_s"] + out["plan"]["segments"][0]["hold_s"]
    k = max(i for i, x in enumerate(t) if x <= end)
    rom = res["patient_rom_deg"]
    pct = [
        (res["series"]["joint_angles_deg"][j][k] - rom[j]["min"]) / (rom[j]["max"] - rom[j]["min"])
        for j in ("mcp", "pip", "dip")
    ]
    assert abs(100 * sum(pct) / 3 - 40) <= 3, pct


def test_fingertip_force_goal_against_an_elastic_object(client, auth):
    p = _patient(client, auth)
    # the object beyond the rest pose (~30° crank): a plan starting inside it is refused
    contact = {
        "kind": "elastic",
        "size_mm": 40,
        "stiffness_n_per_mm": 0.5,
        "contact_crank_angle_deg": 45,
    }
    goal = {"kind": "fingertip_force", "force_n": 2, "ramp_s": 2, "hold_s": 2}
    r = client.post(
        GOAL, json={"patient_id": p["id"], "goals": [goal], "contact": contact}, headers=auth
    )
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["goals"][0]["unit"] == "N" and out["goals"][0]["joint"] is None
    assert abs(out["goals"][0]["achieved"] - 2) <= 0.3, out["goals"][0]
    assert out["plan"]["contact"]["kind"] == "elastic"
    # above the patient's fingertip-force limit: refused at the force field, limit named
    goal["force_n"] = 12
    r = client.post(
        GOAL, json={"patient_id": p["id"], "goals": [goal], "contact": contact}, headers=auth
    )
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "goals", 0, "force_n"]
    assert err["ctx"]["binding"] == "max_fingertip_force" and err["ctx"]["limit"] == 10


def test_joint_map_speaks_finger_angles_along_the_crank(client, auth):
    p = _patient(client, auth)
    r = client.get("/api/v1/plans/goal/joint-map", params={"patient_id": p["id"]}, headers=auth)
    assert r.status_code == 200, r.text
    m = r.json()
    crank, pip = m["crank_angle_deg"], m["joint_angles_deg"]["pip"]
    assert len(crank) == len(pip) == 121 and crank == sorted(crank)
    assert max(pip) - min(pip) > 30  # the device moves the PIP through a real range
    assert crank[0] <= m["rest_crank_angle_deg"] <= crank[-1]
    missing = client.get(
        "/api/v1/plans/goal/joint-map", params={"patient_id": "nope"}, headers=auth
    )
    assert missing.status_code == 404
    assert (
        client.get("/api/v1/plans/goal/joint-map", params={"patient_id": p["id"]}).status_code
        == 401
    )
