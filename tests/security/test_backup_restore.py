"""Backups for real: ``pg_dump -Fc`` of a service database in use (users, a patient with two
versions, a plan, a simulation, an archived patient, the audit log), ``pg_restore`` into a
fresh database, then the restored copy holds the same rows, the same audit log in the same
order, the append-only triggers, the Alembic revision — and the service runs on it (sign in
with the old password, read the patient, write a new audit entry)."""

from __future__ import annotations

import shutil
import subprocess

import psycopg
import pytest
from _service_support import PATIENT, PLAN, add_users, login_headers, make_settings, pg_database
from fastapi.testclient import TestClient

from app.main import create_app

API = "/api/v1"
TABLES = (
    "alembic_version",
    "app_user",
    "auth_session",
    "patient",
    "patient_version",
    "plan",
    "simulation",
    "audit_log",
    "login_attempt",
)


def _dsn(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://")


def _snapshot(url: str) -> dict[str, list[tuple]]:
    """Every row of every table, as text, sorted."""
    with psycopg.connect(_dsn(url)) as conn:
        return {
            table: sorted(tuple(map(str, r)) for r in conn.execute(f"SELECT * FROM {table}"))
            for table in TABLES
        }


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is missing: apt-get install -y postgresql-client")
    return path


def test_pg_dump_and_restore_keep_data_audit_log_and_triggers(tmp_path):
    with pg_database("exotwin_bk") as url, pg_database("exotwin_rs") as restored:
        app = create_app(make_settings(tmp_path, database_url=url))
        with TestClient(app) as client:
            add_users(app)
            h = login_headers(client)
            p = client.post(f"{API}/patients/", json=PATIENT, headers=h).json()
            r = client.patch(
                f"{API}/patients/{p['id']}",
                json={"version": 1, "changes": {"hand_length_mm": 190}},
                headers=h,
            )
            assert r.status_code == 200, r.text
            gone = client.post(f"{API}/patients/", json={**PATIENT, "code": "P-OLD"}, headers=h)
            assert client.post(f"{API}/patients/{gone.json()['id']}/archive", headers=h).is_success
            plan = client.post(f"{API}/plans/", json=PLAN, headers=h).json()
            sim = client.post(
                f"{API}/simulations/",
                json={"patient_id": p["id"], "plan_id": plan["id"]},
                headers=h,
            )
            assert sim.status_code == 201, sim.text
            client.post(f"{API}/login", json={"username": "alice", "password": "wrong one"})
            before = _snapshot(url)
            dump = tmp_path / "exotwin.dump"
            # the service is still running: pg_dump takes one consistent snapshot
            subprocess.run(
                [
                    _tool("pg_dump"),
                    "-Fc",
                    "-h",
                    "127.0.0.1",
                    "-U",
                    "postgres",
                    "-f",
                    str(dump),
                    url.rsplit("/", 1)[1],
                ],
                check=True,
                capture_output=True,
                timeout=120,
            )
        subprocess.run(
            [
                _tool("pg_restore"),
                "-h",
                "127.0.0.1",
                "-U",
                "postgres",
                "--no-owner",
                "--exit-on-error",
                "-d",
                restored.rsplit("/", 1)[1],
                str(dump),
            ],
            check=True,
            capture_output=True,
            timeout=120,
        )
        after = _snapshot(restored)
        assert after == before
        assert len(after["audit_log"]) >= 8 and after["patient_version"]
        with psycopg.connect(_dsn(restored)) as conn:
            ids = [r[0] for r in conn.execute("SELECT id FROM audit_log ORDER BY id")]
            assert ids == sorted(ids) and len(set(ids)) == len(ids)
            logged = {r[0] for r in conn.execute("SELECT action FROM audit_log")}
            assert {"patient.create", "patient.update", "patient.archive", "plan.create"} <= logged
            with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                conn.execute("UPDATE audit_log SET detail = 'forged'")
            conn.rollback()
            with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                conn.execute("DELETE FROM audit_log")
            conn.rollback()
            with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                conn.execute("TRUNCATE audit_log")
            conn.rollback()
        # the service runs on the restored copy: old password, same patient, audit continues
        app = create_app(make_settings(tmp_path / "r", database_url=restored))
        with TestClient(app) as client:
            h = login_headers(client)
            got = client.get(f"{API}/patients/{p['id']}", headers=h).json()
            assert got["version"] == 2 and got["hand_length_mm"] == 190
            codes = [x["code"] for x in client.get(f"{API}/patients/", headers=h).json()["data"]]
            assert codes == [PATIENT["code"]]  # the archived one stays archived
            assert client.get(f"{API}/simulations/{sim.json()['id']}", headers=h).is_success
        with psycopg.connect(_dsn(restored)) as conn:
            new_ids = [r[0] for r in conn.execute("SELECT id FROM audit_log ORDER BY id")]
        assert new_ids[: len(ids)] == ids and len(new_ids) > len(ids)
        assert min(new_ids[len(ids) :]) > max(ids)  # the id sequence was restored too
