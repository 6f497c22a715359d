"""Medium/roles findings: any user could delete any plan, unaudited; no read-only role; the
audit log lacked refusals and was editable. Now: owner-or-admin, archive before delete
(restorable), a read-only role, refusals (403/404/429/CSRF/cross-origin) audited, changes
audited in the same transaction, the log append-only in the database and exportable."""

from __future__ import annotations

import csv
import io
import json

import _service_support as support
import pytest
from _service_support import PASSWORD, PATIENT, PLAN, login_headers
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError
from sqlmodel import Session

from app.core.accounts import create_user
from app.models import UserCreate

client, auth, settings = support.client, support.auth, support.settings
API = "/api/v1"


def _audit(client, auth, **params):
    return client.get(f"{API}/utils/audit", params={"limit": 2000, **params}, headers=auth).json()


@pytest.fixture
def carol(client):
    with Session(client.app.state.engine) as session:
        create_user(session, UserCreate(username="carol", password=PASSWORD, role="readonly"))
    return login_headers(client, "carol")


def test_plan_delete_owner_or_admin_archive_first_and_audited(client, auth):
    bob = login_headers(client, "bob")
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()  # alice's plan
    pid = plan["id"]
    assert client.delete(f"{API}/plans/{pid}", headers=bob).status_code == 403
    assert client.post(f"{API}/plans/{pid}/archive", headers=bob).status_code == 403
    assert (
        client.patch(
            f"{API}/plans/{pid}", json={"version": 1, "name": "x"}, headers=bob
        ).status_code
        == 403
    )
    assert client.delete(f"{API}/plans/{pid}", headers=auth).status_code == 409  # not archived
    r = client.post(f"{API}/plans/{pid}/archive", headers=auth)
    assert r.status_code == 200 and r.json()["archived_at"] is not None
    assert client.get(f"{API}/plans/", headers=auth).json()["count"] == 0
    assert client.get(f"{API}/plans/?archived=true", headers=auth).json()["count"] == 1
    assert client.post(f"{API}/plans/{pid}/restore", headers=auth).json()["archived_at"] is None
    assert client.get(f"{API}/plans/", headers=auth).json()["count"] == 1
    client.post(f"{API}/plans/{pid}/archive", headers=auth)
    assert client.delete(f"{API}/plans/{pid}", headers=auth).status_code == 200
    actions = [e["action"] for e in _audit(client, auth)]
    for action in ("plan.create", "plan.archive", "plan.restore", "plan.delete", "denied.403"):
        assert action in actions, action


def test_bob_owns_his_plan_and_admin_may_delete_it(client, auth):
    bob = login_headers(client, "bob")
    pid = client.post(f"{API}/plans/", json=PLAN, headers=bob).json()["id"]
    assert client.post(f"{API}/plans/{pid}/archive", headers=bob).status_code == 200
    assert client.post(f"{API}/plans/{pid}/restore", headers=auth).status_code == 200  # admin
    assert client.post(f"{API}/plans/{pid}/archive", headers=auth).status_code == 200
    assert client.delete(f"{API}/plans/{pid}", headers=auth).status_code == 200


def test_readonly_reads_everything_and_changes_nothing(client, auth, carol):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    assert client.get(f"{API}/patients/{patient['id']}", headers=carol).status_code == 200
    assert client.get(f"{API}/plans/{plan['id']}", headers=carol).status_code == 200
    assert client.post(f"{API}/plans/", json=PLAN, headers=carol).status_code == 403
    r = client.post(f"{API}/patients/", json={**PATIENT, "code": "P2"}, headers=carol)
    assert r.status_code == 403 and "read-only" in r.json()["detail"]
    edit = {"version": 1, "changes": {"notes": "x"}}
    assert (
        client.patch(f"{API}/patients/{patient['id']}", json=edit, headers=carol).status_code == 403
    )
    sim = {"patient_id": patient["id"], "plan_id": plan["id"]}
    assert client.post(f"{API}/simulations/", json=sim, headers=carol).status_code == 403
    assert client.get(f"{API}/utils/audit", headers=carol).status_code == 403
    denied = [e for e in _audit(client, auth) if e["action"] == "denied.403"]
    assert {e["username"] for e in denied} == {"carol"} and len(denied) >= 5


def test_refusals_are_audited(client, auth):
    client.get(f"{API}/plans/987654", headers=auth)
    client.get(f"{API}/patients/nope", headers=auth)
    client.post(
        f"{API}/login",
        json={"username": "alice", "password": "x"},
        headers={"Origin": "http://evil.example"},
    )
    r = client.post(f"{API}/login", json={"username": "alice", "password": PASSWORD})
    client.cookies.set("exotwin_session", r.json()["access_token"])
    assert client.post(f"{API}/plans/", json=PLAN).status_code == 403  # cookie, no CSRF
    client.cookies.clear()
    entries = _audit(client, auth)
    actions = [e["action"] for e in entries]
    assert actions.count("denied.404") >= 2
    assert any("Origin" in (e["detail"] or "") for e in entries if e["action"] == "denied.403")
    assert any("CSRF" in (e["detail"] or "") for e in entries if e["action"] == "denied.403")


def test_patient_change_and_its_entry_are_one_transaction(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    edit = {"version": 1, "changes": {"notes": "new"}}
    assert (
        client.patch(f"{API}/patients/{patient['id']}", json=edit, headers=auth).status_code == 200
    )
    entries = _audit(client, auth, patient_id=patient["id"])
    assert {"patient.create", "patient.update"} <= {e["action"] for e in entries}
    stale = client.patch(f"{API}/patients/{patient['id']}", json=edit, headers=auth)
    assert stale.status_code == 409
    after = _audit(client, auth, patient_id=patient["id"])
    assert [e["action"] for e in after].count("patient.update") == 1  # no entry for a failure


def test_unfiltered_simulation_listing_is_audited(client, auth):
    client.get(f"{API}/simulations/", headers=auth)
    assert "simulation.list" in [e["action"] for e in _audit(client, auth)]


def test_audit_log_is_append_only_in_the_database(client, auth):
    client.get(f"{API}/plans/5555", headers=auth)
    with client.app.state.engine.connect() as conn:
        for statement in ("UPDATE audit_log SET action = 'x'", "DELETE FROM audit_log"):
            with pytest.raises(DBAPIError, match="append-only"):
                conn.execute(text(statement))
            conn.rollback()
    paths = client.get(f"{API}/openapi.json").json()["paths"]
    for path, ops in paths.items():
        if "audit" in path:
            assert set(ops) == {"get"}, path


def test_audit_export_csv_and_json_admin_only(client, auth):
    bob = login_headers(client, "bob")
    assert client.get(f"{API}/utils/audit/export", headers=bob).status_code == 403
    r = client.get(f"{API}/utils/audit/export?format=json", headers=auth)
    assert r.status_code == 200
    rows = json.loads(r.text)
    assert rows and {"id", "at", "action", "username"} <= set(rows[0])
    r = client.get(f"{API}/utils/audit/export?format=csv", headers=auth)
    table = list(csv.DictReader(io.StringIO(r.text)))
    assert len(table) >= len(rows) and table[0]["action"]
