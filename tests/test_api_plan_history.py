"""Plan history (issue 12): a version only when something changed, runs keep the label of
the plan version they ran, labels without float noise, conflicts in the clinic's words.

Real app, real SQLite, real fitted patient and twin; no mocks.
"""

from __future__ import annotations

from typing import Any

import _service_support as support
from _service_support import PATIENT, PLAN

client, auth, settings = support.client, support.auth, support.settings

API = "/api/v1"
GOAL = f"{API}/plans/goal"


def _patient(client, auth) -> dict[str, Any]:
    r = client.post(f"{API}/patients/", json=PATIENT, headers=auth)
    assert r.status_code == 201, r.text
    return r.json()


def _goal_body(patient_id: str, **extra: Any) -> dict[str, Any]:
    goal = {"kind": "joint_angle", "joint": "pip", "angle_deg": 50, "ramp_s": 1, "hold_s": 1}
    return {"patient_id": patient_id, "name": "PIP 50", "goals": [goal], **extra}


def test_identical_run_keeps_the_version_and_runs_keep_their_label(client, auth):
    p = _patient(client, auth)
    first = client.post(GOAL, json=_goal_body(p["id"]), headers=auth)
    assert first.status_code == 201, first.text
    plan = first.json()["plan"]
    assert plan["version"] == 1
    # the same goals again: same plan version, a second run of it
    again = client.post(
        GOAL, json=_goal_body(p["id"], plan_id=plan["id"], plan_version=1), headers=auth
    )
    assert again.status_code == 201, again.text
    assert again.json()["plan"]["version"] == 1
    assert again.json()["simulation"]["plan_version"] == 1
    assert again.json()["simulation"]["id"] != first.json()["simulation"]["id"]
    # a changed goal: version 2
    changed = _goal_body(p["id"], plan_id=plan["id"], plan_version=1)
    changed["goals"][0]["angle_deg"] = 45
    r = client.post(GOAL, json=changed, headers=auth)
    assert r.status_code == 201 and r.json()["plan"]["version"] == 2
    # renaming the plan (version 3) relabels none of the old runs
    url = f"{API}/plans/{plan['id']}"
    renamed = client.patch(url, json={"version": 2, "name": "renamed"}, headers=auth)
    assert renamed.status_code == 200 and renamed.json()["version"] == 3
    sims = client.get(f"{API}/simulations/", params={"patient_id": p["id"]}, headers=auth)
    labels = {s["id"]: s["summary"]["plan"] for s in sims.json()["data"]}
    old = labels[first.json()["simulation"]["id"]]
    assert old["name"] == "PIP 50" and old["version"] == 1
    assert old["label"].startswith("PIP 50 · v1 · ") and "renamed" not in old["label"]
    assert "PIP to 50°" in old["notes"]
    assert labels[r.json()["simulation"]["id"]]["notes"].count("45°") == 1
    # a PATCH that changes nothing keeps version 3 (and no new audit entry)
    same = client.patch(url, json={"version": 3, "name": "renamed"}, headers=auth)
    assert same.status_code == 200 and same.json()["version"] == 3


def test_labels_and_durations_have_no_float_noise(client, auth):
    seg = {"peak_torque_nm": 0.05, "ramp_up_s": 0.1, "hold_s": 0.2, "ramp_down_s": 3.2326}
    assert 0.1 + 0.2 + 3.2326 != 3.5326  # the float noise the page once showed
    r = client.post(
        f"{API}/plans/", json={**PLAN, "name": "noisy", "segments": [seg]}, headers=auth
    )
    assert r.status_code == 201, r.text
    assert r.json()["duration_s"] == 3.5326
    p = _patient(client, auth)
    sim = client.post(
        f"{API}/simulations/", json={"patient_id": p["id"], "plan_id": r.json()["id"]}, headers=auth
    )
    assert sim.status_code == 201, sim.text
    assert sim.json()["summary"]["plan"]["label"] == "noisy · v1 · 3.53 s"


def test_stale_plan_edit_names_the_plan_and_keeps_nothing(client, auth):
    r = client.post(f"{API}/plans/", json=PLAN, headers=auth)
    url = f"{API}/plans/{r.json()['id']}"
    assert client.patch(url, json={"version": 1, "repetitions": 2}, headers=auth).status_code == 200
    stale = client.patch(url, json={"version": 1, "repetitions": 3}, headers=auth)
    assert stale.status_code == 409
    detail = stale.json()["detail"]
    assert "“gentle”" in detail["message"] and "your edit is kept" in detail["message"]
    assert detail["current_version"] == 2
    assert client.get(url, headers=auth).json()["repetitions"] == 2
    # archived plans are restored before they are edited
    assert client.post(f"{url}/archive", headers=auth).status_code == 200
    archived = client.patch(url, json={"version": 2, "repetitions": 3}, headers=auth)
    assert archived.status_code == 409 and "restore" in archived.json()["detail"]["message"]


def test_stale_patient_edit_names_the_clinic_code(client, auth):
    p = _patient(client, auth)
    url = f"{API}/patients/{p['id']}"
    ok = client.patch(url, json={"version": 1, "changes": {"hand_length_mm": 190}}, headers=auth)
    assert ok.status_code == 200, ok.text
    stale = client.patch(url, json={"version": 1, "changes": {"hand_length_mm": 200}}, headers=auth)
    assert stale.status_code == 409
    detail = stale.json()["detail"]
    assert detail["message"].startswith("patient P001 was changed by someone else")
    assert p["id"] not in detail["message"] and detail["code"] == "P001"
    assert detail["current_version"] == 2
