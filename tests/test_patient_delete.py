"""Deleting a patient (issue 15): admins only, archived first, and it takes the patient's
versions, session records, simulations and recording files with it, audited in the same
transaction; other patients' records stay. On SQLite and on PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import _service_support as support
import pytest
from _service_support import PATIENT, login_headers
from fastapi.testclient import TestClient
from sqlmodel import Session, select
from test_course import PLAN, recording, simulate_course

from app.main import create_app
from app.models import Simulation
from app.session_records import SessionRecord

API = "/api/v1"


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    return simulate_course(tmp_path_factory.mktemp("delete-course"), sessions=1)


def _with_sessions(client, auth, course, code: str, plan_id: int) -> tuple[dict, list[dict]]:
    patient = client.post(f"{API}/patients/", json={**PATIENT, "code": code}, headers=auth).json()
    text = recording(course["runs"][0], 1).to_csv_text()
    records = []
    for k in range(2):
        r = client.post(
            f"{API}/patients/{patient['id']}/sessions",
            files={"file": (f"s{k}.csv", text, "text/csv")},
            data={"kind": "upload", "plan_id": str(plan_id)},
            headers=auth,
        )
        assert r.status_code == 201, r.text
        records.append(r.json())
    body = {"patient_id": patient["id"], "plan_id": plan_id, "output_points": 10}
    r = client.post(f"{API}/simulations/", json=body, headers=auth)
    assert r.status_code in (200, 201), r.text
    return patient, records


def _run(client: TestClient, course) -> None:
    support.add_users(client.app)
    admin, bob = login_headers(client), login_headers(client, "bob")
    engine, data_dir = client.app.state.engine, Path(client.app.state.settings.data_dir)
    plan = client.post(f"{API}/plans/", json=PLAN, headers=admin).json()
    gone, _ = _with_sessions(client, admin, course, "P001", plan["id"])
    kept, kept_records = _with_sessions(client, admin, course, "P002", plan["id"])
    url = f"{API}/patients/{gone['id']}"
    folder = data_dir / "recordings" / gone["id"]
    assert len(list(folder.iterdir())) == 2

    r = client.delete(url, headers=bob)  # a therapist, even the one who may archive
    assert r.status_code == 403 and "admins only" in r.text
    r = client.delete(url, headers=admin)  # not archived yet
    assert r.status_code == 409, r.text
    assert "P001" in r.json()["detail"] and "archive it first" in r.json()["detail"]
    assert client.get(url, headers=admin).status_code == 200  # nothing deleted
    assert len(list(folder.iterdir())) == 2

    assert client.post(f"{url}/archive", headers=admin).status_code == 200
    r = client.delete(url, headers=admin)
    assert r.status_code == 200, r.text
    assert r.json() == {
        "deleted": gone["id"],
        "code": "P001",
        "versions": 1,
        "sessions": 2,
        "simulations": 1,
        "recordings_removed": 2,
    }
    assert client.get(url, headers=admin).status_code == 404
    assert client.get(f"{url}/history", headers=admin).status_code == 404
    assert client.get(f"{url}/sessions", headers=admin).status_code == 404
    assert client.delete(url, headers=admin).status_code == 404
    assert not folder.exists()
    with Session(engine) as session:
        rows = session.exec(select(SessionRecord)).all()
        sims = session.exec(select(Simulation)).all()
    assert {r.patient_id for r in rows} == {kept["id"]} and len(rows) == 2
    assert {s.patient_id for s in sims} == {kept["id"]}
    for rec in kept_records:  # the other patient's records and files are untouched
        got = client.get(f"{API}/sessions/{rec['id']}/recording", headers=admin)
        assert got.status_code == 200 and got.content
    assert client.get(f"{API}/plans/{plan['id']}", headers=admin).status_code == 200
    entries = client.get(
        f"{API}/utils/audit", params={"patient_id": gone["id"], "limit": 200}, headers=admin
    ).json()
    (entry,) = [e for e in entries if e["action"] == "patient.delete"]
    assert entry["username"] == "alice" and "P001" in entry["detail"]
    assert "2 session records" in entry["detail"] and "2 recording files" in entry["detail"]
    assert client.get(f"{API}/patients/?archived=true", headers=admin).json()["count"] == 0


def test_delete_patient_sqlite(tmp_path, course):
    with TestClient(create_app(support.make_settings(tmp_path))) as client:
        _run(client, course)


def test_delete_patient_postgresql(tmp_path, course):
    with support.pg_database() as url:
        settings = support.make_settings(tmp_path, database_url=url)
        with TestClient(create_app(settings)) as client:
            _run(client, course)
