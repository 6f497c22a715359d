"""Patients are archived and restored like plans: owner (who created the patient) or admin,
read-only refused, audited in the same transaction, hidden from the default list and shown
with ``archived=true``, still readable by id with their history."""

from __future__ import annotations

import _service_support as support
import pytest
from _service_support import PASSWORD, PATIENT, login_headers
from sqlmodel import Session

from app.core.accounts import create_user
from app.models import UserCreate
from patients import store

client, auth, settings = support.client, support.auth, support.settings
API = "/api/v1"


@pytest.fixture
def others(client):
    """Headers of bob (therapist), dave (another therapist) and carol (read-only)."""
    with Session(client.app.state.engine) as session:
        create_user(session, UserCreate(username="carol", password=PASSWORD, role="readonly"))
        create_user(session, UserCreate(username="dave", password=PASSWORD, role="therapist"))
    return {name: login_headers(client, name) for name in ("bob", "dave", "carol")}


def _codes(client, headers, **params):
    body = client.get(f"{API}/patients/", params=params, headers=headers).json()
    assert body["count"] == len(body["data"])
    return [p["code"] for p in body["data"]]


def test_owner_archives_and_restores_others_refused_and_audited(client, auth, others):
    bob, dave, carol = others["bob"], others["dave"], others["carol"]
    mine = client.post(f"{API}/patients/", json=PATIENT, headers=bob).json()
    client.post(f"{API}/patients/", json={**PATIENT, "code": "P002"}, headers=auth)
    url = f"{API}/patients/{mine['id']}"
    for stranger in (dave, carol):
        r = client.post(f"{url}/archive", headers=stranger)
        assert r.status_code == 403, r.text
    assert "'bob'" in client.post(f"{url}/archive", headers=dave).json()["detail"]
    assert _codes(client, bob) == ["P001", "P002"]

    r = client.post(f"{url}/archive", headers=bob)
    assert r.status_code == 200, r.text
    state = r.json()
    assert state["archived_at"] is not None and state["archived_by"] == "bob"
    assert state["created_by"] == "bob"
    assert _codes(client, carol) == ["P002"]  # hidden from the default list
    assert _codes(client, carol, archived="true") == ["P001"]
    listed = client.get(f"{API}/patients/?archived=true", headers=bob).json()["data"][0]
    assert listed["archived_at"] is not None and listed["created_by"] == "bob"
    assert client.get(url, headers=carol).json()["version"] == 1  # still readable by id
    assert len(client.get(f"{url}/history", headers=carol).json()) == 1

    assert client.post(f"{url}/restore", headers=dave).status_code == 403
    r = client.post(f"{url}/restore", headers=auth)  # an admin may restore anyone's
    assert r.status_code == 200 and r.json()["archived_at"] is None
    assert _codes(client, bob) == ["P001", "P002"]
    assert _codes(client, bob, archived="true") == []

    entries = client.get(
        f"{API}/utils/audit", params={"patient_id": mine["id"], "limit": 100}, headers=auth
    ).json()
    actions = [(e["action"], e["username"]) for e in entries]
    assert ("patient.archive", "bob") in actions
    assert ("patient.restore", "alice") in actions
    all_actions = [
        e["action"]
        for e in client.get(f"{API}/utils/audit", params={"limit": 500}, headers=auth).json()
    ]
    assert all_actions.count("denied.403") >= 4


def test_archive_unknown_patient_is_404(client, auth):
    assert client.post(f"{API}/patients/nope/archive", headers=auth).status_code == 404


def test_archive_and_its_audit_entry_are_one_transaction(client, auth):
    """A refused archive (not the owner) leaves the patient active and writes no
    ``patient.archive`` entry; the store's count follows the flag."""
    bob = login_headers(client, "bob")
    pid = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()["id"]
    assert client.post(f"{API}/patients/{pid}/archive", headers=bob).status_code == 403
    engine = client.app.state.engine
    assert store.archive_state(engine, pid).archived_at is None
    entries = client.get(
        f"{API}/utils/audit", params={"patient_id": pid, "limit": 100}, headers=auth
    ).json()
    assert "patient.archive" not in [e["action"] for e in entries]
    assert client.post(f"{API}/patients/{pid}/archive", headers=auth).status_code == 200
    assert store.count_patients(engine, archived=True) == 1
    assert store.count_patients(engine, archived=False) == 0
    assert store.count_patients(engine) == 1


def test_patient_read_has_an_etag_per_version_and_is_audited(client, auth):
    """A read answers the stored version with ``ETag: "<id>.v<version>"`` (304 on a match);
    after an edit the latest read is the new version (the serialised-version cache follows
    the pointer), an old version stays readable, and every read is audited."""
    p = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    url = f"{API}/patients/{p['id']}"
    first = client.get(url, headers=auth)
    assert first.status_code == 200 and first.json()["version"] == 1
    etag = first.headers["etag"]
    assert etag == f'"{p["id"]}.v1"'
    assert client.get(url, headers={**auth, "If-None-Match": etag}).status_code == 304
    r = client.patch(url, json={"version": 1, "changes": {"hand_length_mm": 192}}, headers=auth)
    assert r.status_code == 200
    latest = client.get(url, headers={**auth, "If-None-Match": etag})
    assert latest.status_code == 200 and latest.json()["hand_length_mm"] == 192
    assert latest.headers["etag"] == f'"{p["id"]}.v2"'
    old = client.get(url, params={"version": 1}, headers=auth).json()
    assert old["version"] == 1 and old["hand_length_mm"] == 185
    assert client.get(f"{API}/patients/nope", headers=auth).status_code == 404
    entries = client.get(
        f"{API}/utils/audit", params={"patient_id": p["id"], "limit": 100}, headers=auth
    ).json()
    details = [e["detail"] for e in entries if e["action"] == "patient.read"]
    assert sorted(details) == ["v1", "v1", "v1", "v2"]
