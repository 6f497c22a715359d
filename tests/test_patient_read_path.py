"""The patient read's one-query path (``GET /patients/{id}``: sign-in check and version
pointer in one statement, no transaction on PostgreSQL, audit entry group-committed and
awaited on the event loop) keeps every promise of the full path, on SQLite and PostgreSQL:
the answer, its audit entry with the reader's name, 404 audited with the reader, 401 for an
unknown, expired (deleted) or deactivated session, and an older version on a cache miss."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from _service_support import (
    ADMIN,
    PASSWORD,
    PATIENT,
    USER,
    add_users,
    login_headers,
    make_settings,
    pg_database,
)
from fastapi.testclient import TestClient
from sqlmodel import Session, select

from app.api.routes import patients as patient_routes
from app.core.security import hash_token
from app.main import create_app
from app.models import AuditLog, AuthSession, User

API = "/api/v1"


@pytest.fixture(params=["sqlite", "postgresql"])
def client(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TestClient]:
    def _run(url: str | None) -> Iterator[TestClient]:
        settings = make_settings(tmp_path, **({"database_url": url} if url else {}))
        app = create_app(settings)
        with TestClient(app) as c:
            add_users(app)
            yield c

    if request.param == "sqlite":
        yield from _run(None)
    else:
        with pg_database("exotwin_read") as url:
            yield from _run(url)


def _entries(c: TestClient, action: str) -> list[AuditLog]:
    with Session(c.app.state.engine) as session:
        return list(session.exec(select(AuditLog).where(AuditLog.action == action)).all())


def _answers_the_stored_version_audited_with_the_reader(
    c: TestClient, admin: dict[str, str], bob: dict[str, str]
) -> None:
    patient = c.post(f"{API}/patients/", json=PATIENT, headers=admin).json()
    url = f"{API}/patients/{patient['id']}"
    r = c.get(url, headers=bob)
    assert r.status_code == 200 and r.json() == patient
    assert r.headers["etag"] == f'"{patient["id"]}.v1"'
    assert r.headers["cache-control"] == "no-store"
    edit = {"version": 1, "changes": {"hand_length_mm": 190}}
    assert c.patch(url, json=edit, headers=admin).status_code == 200
    patient_routes._JSON_CACHE.clear()  # version 1 from the database again (cache miss)
    old = c.get(url, params={"version": 1}, headers=bob).json()
    new = c.get(url, headers=bob).json()
    assert (old["version"], old["hand_length_mm"]) == (1, 185)
    assert (new["version"], new["hand_length_mm"]) == (2, 190)
    reads = [(e.username, e.patient_id, e.detail) for e in _entries(c, "patient.read")]
    assert reads == [(USER, patient["id"], f"v{v}") for v in (1, 1, 2)]
    with Session(c.app.state.engine) as session:
        bob_id = session.exec(select(User.id).where(User.username == USER)).one()
    assert {e.user_id for e in _entries(c, "patient.read")} == {bob_id}


def _an_unknown_patient_is_404_audited_with_the_reader(c: TestClient, bob: dict[str, str]) -> None:
    r = c.get(f"{API}/patients/no-such-patient", headers=bob)
    assert r.status_code == 404 and "no-such-patient" in r.text
    (entry,) = _entries(c, "denied.404")
    assert entry.username == USER and "GET /api/v1/patients/no-such-patient" in entry.detail
    assert _entries(c, "patient.read") == []


def _unknown_expired_and_deactivated_sessions_are_refused(
    c: TestClient, patient: dict, admin: dict[str, str], bob: dict[str, str]
) -> None:
    reads_before = len(_entries(c, "patient.read"))
    url = f"{API}/patients/{patient['id']}"
    for headers, detail in (
        ({}, "Not signed in"),
        ({"Authorization": "Bearer " + "a" * 257}, "Not signed in"),
        ({"Authorization": "Bearer not-a-session"}, "Session not found or signed out"),
    ):
        r = c.get(url, headers=headers)
        assert r.status_code == 401 and r.json()["detail"] == detail
    engine = c.app.state.engine
    token = bob["Authorization"].removeprefix("Bearer ")
    with Session(engine) as session:
        row = session.exec(
            select(AuthSession).where(AuthSession.token_hash == hash_token(token))
        ).one()
        row.expires_at = datetime.now(UTC) - timedelta(seconds=1)
        session.add(row)
        session.commit()
        stale_id = row.id
    r = c.get(url, headers=bob)
    assert r.status_code == 401 and r.json()["detail"] == "Session expired; sign in again"
    with Session(engine) as session:
        assert session.get(AuthSession, stale_id) is None  # the stale row is deleted
    with Session(engine) as session:  # the admin's session is live, the admin deactivated
        user = session.exec(select(User).where(User.username == ADMIN)).one()
        user.is_active = False
        session.add(user)
        session.commit()
    r = c.get(url, headers=admin)
    assert r.status_code == 401 and r.json()["detail"] == "User inactive"
    assert len(_entries(c, "patient.read")) == reads_before  # no refused read is audited a read


def _a_cookie_session_reads_without_a_csrf_header(c: TestClient, patient: dict) -> None:
    r = c.post(f"{API}/login", json={"username": USER, "password": PASSWORD})
    assert r.status_code == 200 and c.cookies
    got = c.get(f"{API}/patients/{patient['id']}")
    assert got.status_code == 200 and got.json()["code"] == PATIENT["code"]
    c.cookies.clear()


def test_the_one_query_read_keeps_the_promises_of_the_full_check(client):
    c = client
    admin = login_headers(c)
    bob = login_headers(c, USER)
    _an_unknown_patient_is_404_audited_with_the_reader(c, bob)
    _answers_the_stored_version_audited_with_the_reader(c, admin, bob)
    patient = c.get(f"{API}/patients/", headers=admin).json()["data"][0]
    _a_cookie_session_reads_without_a_csrf_header(c, patient)
    _unknown_expired_and_deactivated_sessions_are_refused(c, patient, admin, bob)
