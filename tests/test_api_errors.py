"""Every error path of the planning API: 401, 403, 404, 409, 422 (naming the field and the
allowed range), 429 on repeated failed sign-ins, expiry, CSRF and cookie attributes."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import _service_support as support
import pytest
from _service_support import PASSWORD, PATIENT, PLAN, login_headers
from sqlmodel import Session, select

from app.models import AuthSession

client, auth, settings = support.client, support.auth, support.settings
API = "/api/v1"
PUBLIC = {
    f"{API}/login",
    f"{API}/login/access-token",
    f"{API}/utils/health-check",
    f"{API}/utils/limits",
    f"{API}/login/status",
    # the first-run page (no user yet): public by design, inert once a user exists
    # (test_first_run_routes_are_inert_once_a_user_exists)
    f"{API}/setup/status",
    f"{API}/setup/admin",
}


def _locs(response) -> list[list]:
    return [e["loc"] for e in response.json()["detail"]]


def _msg(response) -> str:
    return " ".join(e["msg"] for e in response.json()["detail"])


def test_first_run_routes_are_inert_once_a_user_exists(client):
    """The two public first-run routes tell nothing and create nothing on a server with users."""
    assert client.get(f"{API}/setup/status").json() == {"needs_admin": False}
    body = {"username": "intruder", "password": "correct horse battery staple 42"}
    r = client.post(f"{API}/setup/admin", json=body)
    assert r.status_code == 409, r.text
    assert "already has users" in r.json()["detail"]


def test_every_protected_endpoint_needs_sign_in(client):
    paths = client.get(f"{API}/openapi.json").json()["paths"]
    checked = 0
    for template, operations in paths.items():
        if template in PUBLIC:
            continue
        path = template.replace("{patient_id}", "x").replace("{plan_id}", "1")
        path = path.replace("{sim_id}", "1")
        for method in operations:
            r = client.request(method.upper(), path, json={})
            assert r.status_code == 401, (method, path, r.status_code)
            assert r.headers["www-authenticate"] == "Bearer"
            checked += 1
    assert checked >= 20
    bad = {"Authorization": "Bearer not-a-token"}
    assert client.get(f"{API}/patients/", headers=bad).status_code == 401


def test_wrong_password_and_rate_limit(client):
    for _ in range(3):
        r = client.post(f"{API}/login", json={"username": "alice", "password": "wrong password"})
        assert r.status_code == 401
    # the fourth attempt is refused even with the right password, for this user + address
    r = client.post(f"{API}/login", json={"username": "alice", "password": PASSWORD})
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    assert "retry in" in r.json()["detail"]
    # another user from the same address is not affected
    assert (
        client.post(f"{API}/login", json={"username": "bob", "password": PASSWORD}).status_code
        == 200
    )
    # unknown users are rate-limited the same way (no user enumeration by status)
    for _ in range(3):
        r = client.post(f"{API}/login", json={"username": "nobody", "password": "x"})
        assert r.status_code == 401
    assert (
        client.post(f"{API}/login", json={"username": "nobody", "password": "x"}).status_code == 429
    )


def test_oauth2_form_login(client):
    r = client.post(f"{API}/login/access-token", data={"username": "bob", "password": PASSWORD})
    assert r.status_code == 200 and r.json()["token_type"] == "bearer"


def test_cookie_session_csrf_and_logout(client):
    assert client.get(f"{API}/login/status").json() == {"signed_in": False, "session": None}
    r = client.post(f"{API}/login", json={"username": "bob", "password": PASSWORD})
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "max-age=" in cookie
    csrf = r.json()["csrf_token"]
    assert client.get(f"{API}/users/me").json()["username"] == "bob"  # cookie only
    session_info = client.get(f"{API}/login/session").json()
    assert session_info["csrf_token"] == csrf
    status = client.get(f"{API}/login/status").json()
    assert status["signed_in"] is True and status["session"]["user"]["username"] == "bob"
    # a cookie-authenticated write without the CSRF header is refused
    r = client.post(f"{API}/plans/", json=PLAN)
    assert r.status_code == 403 and "X-CSRF-Token" in r.json()["detail"]
    r = client.post(f"{API}/plans/", json=PLAN, headers={"X-CSRF-Token": "wrong"})
    assert r.status_code == 403
    assert (
        client.post(f"{API}/plans/", json=PLAN, headers={"X-CSRF-Token": csrf}).status_code == 201
    )
    assert client.post(f"{API}/logout", headers={"X-CSRF-Token": csrf}).status_code == 200
    assert client.get(f"{API}/users/me").status_code == 401


def test_expired_session_is_refused(client):
    headers = login_headers(client, "bob")
    engine = client.app.state.engine
    with Session(engine) as session:
        for row in session.exec(select(AuthSession)).all():
            row.expires_at = datetime.now(UTC) - timedelta(seconds=1)
            session.add(row)
        session.commit()
    r = client.get(f"{API}/users/me", headers=headers)
    assert r.status_code == 401 and "expired" in r.json()["detail"]


def test_superuser_only(client):
    bob = login_headers(client, "bob")
    assert client.get(f"{API}/users/", headers=bob).status_code == 403
    assert client.get(f"{API}/utils/audit", headers=bob).status_code == 403
    body = {"username": "carol", "password": "another password"}
    assert client.post(f"{API}/users/", json=body, headers=bob).status_code == 403
    alice = login_headers(client, "alice")
    assert client.post(f"{API}/users/", json=body, headers=alice).status_code == 201
    assert client.post(f"{API}/users/", json=body, headers=alice).status_code == 409
    assert client.get(f"{API}/users/", headers=alice).json()["count"] == 3


def test_not_found(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    for path in (
        f"{API}/patients/00000000-0000-0000-0000-000000000000",
        f"{API}/patients/nope/history",
        f"{API}/plans/999",
        f"{API}/simulations/999",
        f"{API}/simulations/999/csv",
        f"{API}/simulations/999/report.png",
    ):
        assert client.get(path, headers=auth).status_code == 404, path
    r = client.patch(f"{API}/patients/nope", json={"version": 1, "changes": {}}, headers=auth)
    assert r.status_code == 404
    assert client.patch(f"{API}/plans/999", json={"version": 1}, headers=auth).status_code == 404
    assert client.delete(f"{API}/plans/999", headers=auth).status_code == 404
    r = client.post(
        f"{API}/simulations/", json={"patient_id": "nope", "plan_id": plan["id"]}, headers=auth
    )
    assert r.status_code == 404 and "patient" in r.json()["detail"]
    r = client.post(
        f"{API}/simulations/", json={"patient_id": patient["id"], "plan_id": 999}, headers=auth
    )
    assert r.status_code == 404 and "plan 999" in r.json()["detail"]
    assert client.get(f"{API}/patients/{patient['id']}?version=7", headers=auth).status_code == 404


def test_conflicts(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    url = f"{API}/patients/{patient['id']}"
    ok = client.patch(url, json={"version": 1, "changes": {"hand_length_mm": 190}}, headers=auth)
    assert ok.status_code == 200 and ok.json()["version"] == 2
    stale = client.patch(url, json={"version": 1, "changes": {"hand_length_mm": 200}}, headers=auth)
    assert stale.status_code == 409
    detail = stale.json()["detail"]
    assert detail["expected_version"] == 1 and detail["current_version"] == 2
    assert client.get(url, headers=auth).json()["hand_length_mm"] == 190  # nothing written
    dup = client.post(f"{API}/patients/", json=PATIENT, headers=auth)
    assert dup.status_code == 409 and "P001" in dup.json()["detail"]

    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    purl = f"{API}/plans/{plan['id']}"
    assert client.patch(purl, json={"version": 1, "name": "a"}, headers=auth).status_code == 200
    r = client.patch(purl, json={"version": 1, "name": "b"}, headers=auth)
    assert r.status_code == 409 and r.json()["detail"]["current_version"] == 2
    assert client.get(purl, headers=auth).json()["name"] == "a"


@pytest.mark.parametrize(
    ("body", "loc", "words"),
    [
        (
            {**PATIENT, "hand_length_mm": 400},
            ["body", "hand_length_mm"],
            ["400", "120", "260", "mm"],
        ),
        ({**PATIENT, "code": "Jane Doe"}, ["body", "code"], ["clinic code"]),
        ({**PATIENT, "side": "up"}, ["body", "side"], ["left", "right"]),
        (
            {**PATIENT, "rom": {"mcp": {"min_deg": 0, "max_deg": 200}}},
            ["body", "rom", "mcp", "max_deg"],
            ["200", "130"],
        ),
        (
            {**PATIENT, "limits": {"max_fingertip_force_n": 100}},
            ["body", "limits", "max_fingertip_force_n"],
            ["40"],
        ),
    ],
)
def test_422_patient_fields(client, auth, body, loc, words):
    r = client.post(f"{API}/patients/", json=body, headers=auth)
    assert r.status_code == 422
    assert any(lc[: len(loc)] == loc for lc in _locs(r)), _locs(r)
    for word in words:
        assert word in _msg(r), _msg(r)


def test_422_patient_update_field(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    r = client.patch(
        f"{API}/patients/{patient['id']}",
        json={"version": 1, "changes": {"hand_length_mm": 20}},
        headers=auth,
    )
    assert r.status_code == 422
    assert ["body", "changes", "hand_length_mm"] in _locs(r)


SEG = PLAN["segments"][0]


@pytest.mark.parametrize(
    ("body", "loc", "words"),
    [
        (
            {**PLAN, "segments": [{**SEG, "peak_torque_nm": 3}]},
            ["body", "segments", 0, "peak_torque_nm"],
            ["1"],
        ),
        ({**PLAN, "segments": [{**SEG, "hold_s": -1}]}, ["body", "segments", 0, "hold_s"], ["0"]),
        (
            {**PLAN, "segments": [{**SEG, "ramp_up_s": 31}]},
            ["body", "segments", 0, "ramp_up_s"],
            ["30"],
        ),
        ({**PLAN, "segments": []}, ["body", "segments"], ["1"]),
        ({**PLAN, "segments": [SEG] * 21}, ["body", "segments"], ["20"]),
        ({**PLAN, "repetitions": 0}, ["body", "repetitions"], ["1"]),
        ({**PLAN, "repetitions": 13}, ["body", "repetitions"], ["130", "120 s"]),
        (
            {**PLAN, "contact": {"kind": "magnet"}},
            ["body", "contact"],
            ["free", "elastic", "isometric"],
        ),
        (
            {**PLAN, "contact": {"kind": "elastic", "size_mm": 500, "stiffness_n_per_mm": 1}},
            ["body", "contact", "elastic", "size_mm"],
            ["120"],
        ),
        (
            {**PLAN, "contact": {"kind": "isometric", "stiffness_n_per_mm": 0}},
            ["body", "contact", "isometric", "stiffness_n_per_mm"],
            ["0.01"],
        ),
        ({**PLAN, "extra": 1}, ["body", "extra"], ["not permitted"]),
    ],
)
def test_422_plan_fields(client, auth, body, loc, words):
    r = client.post(f"{API}/plans/", json=body, headers=auth)
    assert r.status_code == 422, r.text
    assert loc in _locs(r), _locs(r)
    for word in words:
        assert word in _msg(r), _msg(r)


def test_422_simulation_bounds(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    long_seg = {
        "peak_torque_nm": 0.05,
        "ramp_up_s": 30,
        "hold_s": 30,
        "ramp_down_s": 30,
        "rest_s": 30,
    }
    long_plan = client.post(
        f"{API}/plans/", json={**PLAN, "segments": [long_seg]}, headers=auth
    ).json()
    base = {"patient_id": patient["id"], "plan_id": long_plan["id"]}
    r = client.post(f"{API}/simulations/", json={**base, "dt_s": 1e-5}, headers=auth)
    assert r.status_code == 422 and ["body", "dt_s"] in _locs(r)
    assert "0.0002" in _msg(r)
    r = client.post(f"{API}/simulations/", json={**base, "dt_s": 0.1}, headers=auth)
    assert r.status_code == 422 and ["body", "dt_s"] in _locs(r) and "0.01" in _msg(r)
    # within the dt range but too many steps for a 120 s plan
    r = client.post(f"{API}/simulations/", json={**base, "dt_s": 3e-4}, headers=auth)
    assert r.status_code == 422 and ["body", "dt_s"] in _locs(r)
    assert "400000 steps" in _msg(r) and "200000" in _msg(r)
    r = client.post(f"{API}/simulations/", json={**base, "output_points": 5}, headers=auth)
    assert r.status_code == 422 and ["body", "output_points"] in _locs(r)
    r = client.post(
        f"{API}/simulations/", json={**base, "initial_crank_angle_deg": 500}, headers=auth
    )
    assert r.status_code == 422 and ["body", "initial_crank_angle_deg"] in _locs(r)
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    r = client.post(
        f"{API}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"], "initial_crank_angle_deg": 109},
        headers=auth,
    )
    assert r.status_code == 422 and ["body", "initial_crank_angle_deg"] in _locs(r)
    assert "crank range" in _msg(r)
    r = client.post(f"{API}/simulations/", json={"plan_id": plan["id"]}, headers=auth)
    assert r.status_code == 422 and ["body", "patient_id"] in _locs(r)


def test_422_when_the_device_cannot_move_the_finger_within_its_rom(client, auth):
    stiff = {**PATIENT, "code": "P009", "rom": {"pip": {"min_deg": 0, "max_deg": 5}}}
    patient = client.post(f"{API}/patients/", json=stiff, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    body = {"patient_id": patient["id"], "plan_id": plan["id"]}
    r = client.post(f"{API}/simulations/", json=body, headers=auth)
    assert r.status_code == 422 and ["body", "patient_id"] in _locs(r)
    assert "range of motion" in _msg(r) and "PIP 0° to 5°" in _msg(r)


def test_422_query_and_path_bounds(client, auth):
    assert client.get(f"{API}/plans/0", headers=auth).status_code == 422
    assert client.get(f"{API}/plans/{2**70}", headers=auth).status_code == 422
    assert client.get(f"{API}/plans/?limit=100000", headers=auth).status_code == 422
    assert client.get(f"{API}/simulations/abc", headers=auth).status_code == 422
