"""app/api/deps.py: every branch of the session dependency, its exact answers.

(The inactive-user check and the password change are covered with the account lifecycle.)
"""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta, timezone

import _service_support as support
import anyio
import pytest
from _service_support import PASSWORD, PATIENT, PLAN, login_headers
from fastapi import FastAPI, HTTPException
from fastapi.security import HTTPAuthorizationCredentials
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event
from sqlmodel import Session, select
from starlette.requests import Request

from app.api.deps import (
    as_utc,
    authenticate_reader,
    client_ip,
    get_current_auth,
    get_current_superuser,
    get_current_writer,
    get_db,
    is_admin,
)
from app.main import create_app
from app.models import AuthSession, User

client, settings = support.client, support.settings

API = "/api/v1"


def test_as_utc_marks_naive_times_utc_and_keeps_aware_ones():
    naive = datetime(2026, 1, 2, 3, 4, 5)
    assert as_utc(naive) == datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    aware = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone(timedelta(hours=2)))
    assert as_utc(aware) is aware


def test_missing_overlong_and_unknown_tokens_are_401_with_their_reason(client):
    for headers, detail in (
        ({}, "Not signed in"),
        ({"Authorization": "Bearer " + "a" * 257}, "Not signed in"),
        ({"Authorization": "Bearer " + "a" * 256}, "Session not found or signed out"),
        ({"Authorization": "Bearer not-a-session"}, "Session not found or signed out"),
    ):
        r = client.get(f"{API}/users/me", headers=headers)
        assert r.status_code == 401 and r.json()["detail"] == detail, (headers, r.text)
        assert r.headers["www-authenticate"] == "Bearer"


def test_an_expired_session_is_refused_and_deleted(client):
    headers = login_headers(client, "bob")
    engine = client.app.state.engine
    with Session(engine) as session:
        (row,) = session.exec(select(AuthSession)).all()
        row.expires_at = datetime.now(UTC) - timedelta(seconds=1)
        session.add(row)
        session.commit()
    r = client.get(f"{API}/users/me", headers=headers)
    assert r.status_code == 401 and r.json()["detail"] == "Session expired; sign in again"
    with Session(engine) as session:
        assert session.exec(select(AuthSession)).all() == []  # the stale row is gone
    r = client.get(f"{API}/users/me", headers=headers)
    assert r.json()["detail"] == "Session not found or signed out"


def test_a_live_session_authenticates_and_reports_the_user(client):
    headers = login_headers(client, "bob")
    me = client.get(f"{API}/users/me", headers=headers)
    assert me.status_code == 200 and me.json()["username"] == "bob"
    status = client.get(f"{API}/login/status", headers=headers).json()
    assert status["signed_in"] is True and status["session"]["user"]["username"] == "bob"
    bad = client.get(f"{API}/login/status", headers={"Authorization": "Bearer nope"}).json()
    assert bad == {"signed_in": False, "session": None}


def test_cookie_writes_need_the_exact_csrf_token_and_bearer_writes_do_not(client):
    r = client.post(f"{API}/login", json={"username": "bob", "password": PASSWORD})
    csrf = r.json()["csrf_token"]
    detail = "Missing or wrong X-CSRF-Token header for a cookie-authenticated write"
    for headers in ({}, {"X-CSRF-Token": ""}, {"X-CSRF-Token": csrf[:-1]}):
        refused = client.post(f"{API}/plans/", json=PLAN, headers=headers)
        assert refused.status_code == 403 and refused.json()["detail"] == detail
    assert client.get(f"{API}/plans/").status_code == 200  # a cookie read needs no token
    assert (
        client.post(f"{API}/plans/", json=PLAN, headers={"X-CSRF-Token": csrf}).status_code == 201
    )
    token = r.json()["access_token"]
    client.cookies.clear()
    bearer = {"Authorization": f"Bearer {token}"}
    assert client.post(f"{API}/plans/", json=PLAN, headers=bearer).status_code == 201


def test_superuser_only_is_403_with_its_reason(client):
    bob = login_headers(client, "bob")
    r = client.get(f"{API}/users/", headers=bob)
    assert r.status_code == 403
    assert r.json()["detail"] == "admins only (you are 'bob', role 'therapist')"
    assert client.get(f"{API}/users/", headers=login_headers(client, "alice")).status_code == 200


def _user(role: str, is_superuser: bool = False) -> User:
    return User(username="carol", role=role, is_superuser=is_superuser, hashed_password="-")


def test_roles_admin_writer_and_the_legacy_superuser_flag():
    admin, therapist, reader = _user("admin"), _user("therapist"), _user("read-only")
    legacy = _user("read-only", is_superuser=True)  # a legacy superuser row counts as admin
    assert [is_admin(u) for u in (admin, therapist, reader, legacy)] == [True, False, False, True]
    for user in (admin, legacy):
        assert get_current_superuser(user) is user
    with pytest.raises(HTTPException) as info:
        get_current_superuser(therapist)
    assert info.value.status_code == 403
    assert info.value.detail == "admins only (you are 'carol', role 'therapist')"
    for user in (admin, therapist, legacy):
        assert get_current_writer(user) is user
    with pytest.raises(HTTPException) as info:
        get_current_writer(reader)
    assert info.value.status_code == 403
    assert info.value.detail == (
        "role 'read-only' is read-only: it may read patients, plans and simulations but not "
        "change them (ask an admin for the therapist role)"
    )


def test_client_ip_is_the_peer_or_unknown():
    scope = {"type": "http", "method": "GET", "path": "/", "headers": [], "query_string": b""}
    assert client_ip(Request({**scope, "client": ("203.0.113.7", 5151)})) == "203.0.113.7"
    assert client_ip(Request({**scope, "client": None})) == "unknown"


def test_a_cookie_session_reads_a_patient_on_the_one_thread_route(client):
    """GET /patients/{id} authenticates in its worker thread (``authenticate_reader``): the
    session cookie alone signs the read in, as on every other route."""
    created = client.post(f"{API}/patients/", json=PATIENT, headers=login_headers(client, "bob"))
    assert created.status_code == 201, created.text
    patient_id = created.json()["id"]
    assert client.get(f"{API}/patients/{patient_id}").status_code == 401  # no cookie yet
    r = client.post(f"{API}/login", json={"username": "bob", "password": PASSWORD})
    assert r.status_code == 200 and client.cookies.get("exotwin_session")
    read = client.get(f"{API}/patients/{patient_id}")  # cookie only, no bearer header
    assert read.status_code == 200, read.text
    assert read.json()["id"] == patient_id and read.json()["code"] == PATIENT["code"]


def test_sign_in_transactions_on_postgresql(tmp_path):
    """On PostgreSQL the dependency ends its read transaction (the route runs on another
    thread: no connection is held across the switch, issue 11), while the one-thread
    reader keeps it. GET /patients/{id} itself reads on an AUTOCOMMIT connection (the
    sign-in check and the version pointer in one statement): no BEGIN/COMMIT from the
    request at all (the audit thread's own commit not counted)."""
    with (
        support.pg_database("exotwin_deps") as url,
        TestClient(create_app(support.make_settings(tmp_path, database_url=url))) as c,
    ):
        support.add_users(c.app)
        headers = login_headers(c, "bob")
        token = headers["Authorization"].removeprefix("Bearer ")
        bearer = HTTPAuthorizationCredentials(scheme="Bearer", credentials=token)
        scope = {"type": "http", "method": "GET", "path": "/", "headers": [], "query_string": b""}
        engine = c.app.state.engine
        with Session(engine, expire_on_commit=False) as session:
            assert get_current_auth(Request(dict(scope)), session, bearer, None).user.username == (
                "bob"
            )
            assert not session.in_transaction()
        with Session(engine, expire_on_commit=False) as session:
            assert authenticate_reader(Request(dict(scope)), session, bearer, None).username == (
                "bob"
            )
            assert session.in_transaction()
        created = c.post(f"{API}/patients/", json=PATIENT, headers=headers)
        assert created.status_code == 201, created.text
        commits: list[str] = []

        def count(conn) -> None:
            if threading.current_thread().name != "exotwin-audit":
                commits.append(threading.current_thread().name)

        event.listen(engine, "commit", count)
        try:
            read = c.get(f"{API}/patients/{created.json()['id']}", headers=headers)
        finally:
            event.remove(engine, "commit", count)
        assert read.status_code == 200, read.text
        assert commits == [], commits


def test_the_auth_context_says_how_the_request_signed_in(client):
    """get_current_auth on a real request and session: the user, the session row of the
    token, and ``via_cookie`` True for the cookie, False for the bearer header."""
    token = client.post(f"{API}/login", json={"username": "bob", "password": PASSWORD}).json()[
        "access_token"
    ]
    scope = {"type": "http", "method": "GET", "path": "/", "headers": [], "query_string": b""}
    bearer = HTTPAuthorizationCredentials(scheme="Bearer", credentials=token)
    with Session(client.app.state.engine, expire_on_commit=False) as session:
        by_cookie = get_current_auth(Request(dict(scope)), session, None, token)
        by_bearer = get_current_auth(Request(dict(scope)), session, bearer, None)
        (row,) = session.exec(select(AuthSession)).all()
    assert by_cookie.via_cookie is True and by_bearer.via_cookie is False
    for context in (by_cookie, by_bearer):
        assert context.user.username == "bob" and context.auth_session.id == row.id
    # on SQLite both end the read transaction (no stale snapshot for a later write)
    with Session(client.app.state.engine, expire_on_commit=False) as session:
        assert authenticate_reader(Request(dict(scope)), session, bearer, None).username == "bob"
        assert not session.in_transaction()
        get_current_auth(Request(dict(scope)), session, bearer, None)
        assert not session.in_transaction()


def test_request_sessions_close_even_when_every_handler_thread_is_busy(tmp_path):
    """get_db closes its session on a thread pool of its own: with every token of anyio's
    default thread limiter taken (every handler thread waiting, issue 11), the close
    still finishes (on the default pool it would wait forever; a 30 s bound)."""
    app = FastAPI()
    app.state.engine = create_engine(
        f"sqlite:///{tmp_path / 'close.db'}", connect_args={"check_same_thread": False}
    )
    request = Request({"type": "http", "app": app, "method": "GET", "path": "/", "headers": []})

    async def main() -> bool:
        default = anyio.to_thread.current_default_thread_limiter()
        holders = [object() for _ in range(int(default.total_tokens))]
        for holder in holders:
            await default.acquire_on_behalf_of(holder)
        try:
            dependency = get_db(request)
            session = await dependency.__anext__()
            session.connection()  # a connection checked out, to be given back by the close
            with anyio.move_on_after(30) as scope:  # a liveness bound, not a timing check
                await dependency.aclose()
            return not scope.cancelled_caught
        finally:
            for holder in holders:
                default.release_on_behalf_of(holder)

    assert anyio.run(main) is True
    assert app.state.engine.pool.checkedout() == 0
