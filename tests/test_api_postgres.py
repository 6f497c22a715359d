"""The API flow on the local PostgreSQL (127.0.0.1:5432, trust auth): migrations 0001 +
0002, sign-in, patient (409 on a stale edit), plan, simulation, audit — in a throw-away
database that is dropped afterwards."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from _service_support import PATIENT, PLAN, add_users, login_headers, make_settings
from fastapi.testclient import TestClient

from app.main import create_app

ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"
API = "/api/v1"


@pytest.fixture
def pg_client(tmp_path: Path) -> Iterator[TestClient]:
    name = f"exotwin_svc_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
        app = create_app(make_settings(tmp_path, database_url=url))
        with TestClient(app) as client:
            add_users(app)
            yield client
    finally:
        with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_flow_on_postgresql(pg_client):
    c = pg_client
    assert c.app.state.engine.dialect.name == "postgresql"
    h = login_headers(c)
    patient = c.post(f"{API}/patients/", json=PATIENT, headers=h).json()
    url = f"{API}/patients/{patient['id']}"
    assert (
        c.patch(url, json={"version": 1, "changes": {"hand_length_mm": 190}}, headers=h).status_code
        == 200
    )
    assert (
        c.patch(url, json={"version": 1, "changes": {"hand_length_mm": 200}}, headers=h).status_code
        == 409
    )
    plan = c.post(f"{API}/plans/", json=PLAN, headers=h).json()
    r = c.post(
        f"{API}/simulations/", json={"patient_id": patient["id"], "plan_id": plan["id"]}, headers=h
    )
    assert r.status_code == 201, r.text
    sim = r.json()
    assert sim["patient_version"] == 2 and len(sim["result"]["series"]["time_s"]) > 900
    got = c.get(f"{API}/simulations/{sim['id']}", headers=h).json()
    assert got["result"] == sim["result"]
    assert (
        c.patch(
            f"{API}/plans/{plan['id']}", json={"version": 1, "name": "x"}, headers=h
        ).status_code
        == 200
    )
    assert (
        c.patch(
            f"{API}/plans/{plan['id']}", json={"version": 1, "name": "y"}, headers=h
        ).status_code
        == 409
    )
    actions = {e["action"] for e in c.get(f"{API}/utils/audit", headers=h).json()}
    assert {"login", "patient.create", "patient.update", "simulation.run"} <= actions
