"""Medium finding: 61 × 500 on bad input. Non-finite numbers, unpaired surrogates, NUL and
control characters, ``-0.0`` in the ``*_sd`` fields, a corrupt zip, and coercion of
``true``/``"0.5"`` — every one a 422 naming the field (never a 500), with a JSON-safe echo."""

from __future__ import annotations

import io
import zipfile

import _service_support as support
import pytest
from _service_support import PATIENT, PLAN

client, auth, settings = support.client, support.auth, support.settings


@pytest.fixture
def pg_client(tmp_path):
    """The app on a throw-away PostgreSQL database, and alice's bearer header."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    with support.pg_database("exotwin_bad") as url:
        app = create_app(support.make_settings(tmp_path, database_url=url))
        with TestClient(app) as test_client:
            support.add_users(app)
            yield test_client, support.login_headers(test_client)


API = "/api/v1"
JSON = {"Content-Type": "application/json"}


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_are_422_not_500(client, auth, number):
    segment = f'{{"peak_torque_nm": {number}, "ramp_up_s": 1, "hold_s": 1, "ramp_down_s": 1}}'
    raw = '{"name": "x", "segments": [' + segment + '], "repetitions": 1}'
    r = client.post(f"{API}/plans/", content=raw, headers={**JSON, **auth})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"][0]
    assert detail["loc"] == ["body", "segments", 0, "peak_torque_nm"]
    assert "finite" in detail["msg"]


def test_non_finite_number_on_unauthenticated_login_is_422(client):
    r = client.post(f"{API}/login", content='{"username": NaN, "password": "x"}', headers=JSON)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "username"]


def test_lone_surrogate_is_422_with_json_safe_echo(client):
    raw = '{"username": "\\ud800", "password": "x"}'
    r = client.post(f"{API}/login", content=raw, headers=JSON)
    assert r.status_code == 422
    assert "surrogate" in r.json()["detail"][0]["msg"]


@pytest.mark.parametrize("text", ["a\u0000b", "bell\u0007", "esc\u001b[0m"])
def test_control_characters_refused_in_every_text_field(client, auth, text):
    plan = {**PLAN, "name": text}
    r = client.post(f"{API}/plans/", json=plan, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"]
    patient = {**PATIENT, "code": "P9", "notes": text}
    r = client.post(f"{API}/patients/", json=patient, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "notes"]
    # newlines and tabs are text
    assert (
        client.post(f"{API}/plans/", json={**PLAN, "notes": "a\n\tb"}, headers=auth).status_code
        == 201
    )


def test_non_finite_query_value_echo_is_json_safe(client, auth):
    r = client.get(f"{API}/simulations/?plan_id=nan", headers=auth)
    assert r.status_code == 422  # the echo "nan" is rendered, not a 500


@pytest.mark.parametrize(
    ("field", "value"),
    [("repetitions", True), ("repetitions", "2"), ("name", 5)],
)
def test_one_strictness_rule_no_coercion_in_plans(client, auth, field, value):
    r = client.post(f"{API}/plans/", json={**PLAN, field: value}, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == field


def test_no_coercion_in_segments_and_simulations(client, auth):
    seg = {**PLAN["segments"][0], "peak_torque_nm": "0.05"}
    r = client.post(f"{API}/plans/", json={**PLAN, "segments": [seg]}, headers=auth)
    assert r.status_code == 422
    r = client.post(f"{API}/simulations/", json={"patient_id": "x", "plan_id": True}, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "plan_id"]


def test_negative_zero_sd_is_not_a_500(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    body = {
        "patient_id": patient["id"],
        "segments": PLAN["segments"],
        "samples": 20,
        "stiffness_sd_pct": -0.0,
        "rest_shift_sd_deg": -0.0,
        "friction_sd_pct": -0.0,
    }
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 200, r.text


def test_corrupt_zip_to_identify_is_422_without_server_paths(client, auth):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("bag/metadata.yaml", "x" * 5000)
        archive.writestr("bag/bag_0.mcap", b"\x89MCAP0\r\n" + b"y" * 5000)
    raw = bytearray(buffer.getvalue())
    raw[60:90] = b"\xff" * 30  # damage the deflate stream of the first member
    r = client.post(
        f"{API}/patients/{patient['id']}/identify",
        files={"file": ("session.zip", bytes(raw), "application/zip")},
        headers=auth,
    )
    assert r.status_code == 422, r.text
    assert "/tmp" not in r.text and "exotwin-bag-" not in r.text


def test_nul_in_path_query_and_form_login_is_422(client, auth):
    assert client.get(f"{API}/patients/a%00b", headers=auth).status_code == 422
    r = client.get(f"{API}/simulations/?patient_id=x%00y", headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query"]
    r = client.post(f"{API}/login/access-token", data={"username": "a\x00b", "password": "x"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "username"]


@pytest.mark.parametrize("route", ["/mirror/replay", "/mirror/live/replay"])
@pytest.mark.parametrize(
    ("field", "value"),
    [("patient_id", "ab\x00cd"), ("topic", "/joint\x00states"), ("patient_id", "x\x07y")],
)
def test_nul_and_controls_in_multipart_text_fields_are_422(client, auth, route, field, value):
    """Multipart bodies stream past the guard's JSON check: the form fields refuse NUL and
    control characters themselves (a 422 naming the field, before any database is touched)."""
    data = {"patient_id": "P-1", field: value}
    r = client.post(
        f"{API}{route}",
        data=data,
        files={"file": ("session.mcap", b"\x89MCAP0\r\n", "application/octet-stream")},
        headers=auth,
    )
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"] == ["body", field] for e in errors), errors
    assert "control character" in r.text
    r.json()  # the echo is JSON-safe


def test_nul_in_multipart_text_is_422_on_postgresql(pg_client):
    """The same refusal on PostgreSQL, which would raise on a NUL byte in a text column."""
    client, auth = pg_client
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": "ab\x00cd"},
        files={"file": ("session.mcap", b"\x89MCAP0\r\n", "application/octet-stream")},
        headers=auth,
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "patient_id"]
