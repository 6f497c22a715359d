"""Alembic 0004 (session records) and 0006 (measures off the request path) on a database with
data in it, on SQLite and the local PostgreSQL: the table matches the model, existing rows
stay (0006: they read ``ready``), a session record follows its patient on delete (cascade)
and outlives its plan (set null), and both downgrade."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime

import psycopg
from _service_support import PATIENT
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text
from sqlmodel import Session, SQLModel

import app.models  # noqa: F401  (registers the service tables)
from app.core.db import ALEMBIC_INI, make_engine, run_migrations
from app.session_records import SessionRecord, delete_patient_recordings, store_recording
from patients import store
from patients.model import PatientCreate

ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"
NOW = datetime(2026, 12, 12, 10, 0, tzinfo=UTC)


def _config(url: str) -> Config:
    config = Config(str(ALEMBIC_INI))
    config.set_main_option("script_location", str(ALEMBIC_INI.parent / "alembic"))
    config.set_main_option("sqlalchemy.url", url)
    return config


def _head() -> str | None:
    """The newest revision of the migration scripts (what ``run_migrations`` reaches)."""
    return ScriptDirectory.from_config(_config("sqlite://")).get_current_head()


def _only_session_record(obj, name, type_, reflected, compare_to) -> bool:
    table = name if type_ == "table" else getattr(getattr(obj, "table", None), "name", None)
    return table == "session_record"


def _upgrade_with_data(url: str, data_dir) -> None:
    command.upgrade(_config(url), "0003")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO app_user (id, username, is_active, is_superuser, role, "
                    "hashed_password, created_at) VALUES (1, 'ther', true, false, 'therapist', "
                    "'h', :t)"
                ),
                {"t": NOW},
            )
            conn.execute(
                text(
                    "INSERT INTO plan (id, name, segments, repetitions, contact, version, "
                    "owner_id, created_at, updated_at) VALUES (1, 'p', '[]', 1, '{}', 1, 1, :t, :t)"
                ),
                {"t": NOW},
            )
        patient = store.create_patient(engine, PatientCreate(**PATIENT), changed_by="ther")
        other = store.create_patient(
            engine, PatientCreate(**{**PATIENT, "code": "P002"}), changed_by="ther"
        )
        run_migrations(url)  # 0003 -> head, as `exotwin serve` does
        with engine.connect() as conn:
            ctx = MigrationContext.configure(
                conn, opts={"compare_type": True, "include_object": _only_session_record}
            )
            assert compare_metadata(ctx, SQLModel.metadata) == []
            assert ctx.get_current_revision() == _head()
            assert conn.execute(text("SELECT count(*) FROM plan")).scalar() == 1
            assert conn.execute(text("SELECT count(*) FROM patient")).scalar() == 2
        rows = []
        for pid, plan_id in ((patient.id, 1), (other.id, None)):
            relative, digest = store_recording(data_dir, pid, "s.csv", b"time_s\n", 1000)
            rows.append(
                SessionRecord(
                    patient_id=pid,
                    patient_version=1,
                    plan_id=plan_id,
                    kind="upload",
                    user_id=1,
                    username="ther",
                    started_at=NOW,
                    ended_at=NOW,
                    recording_name="s.csv",
                    recording_path=relative,
                    recording_sha256=digest,
                    recording_bytes=7,
                    measures={"rom": {}},
                    identification={"parameters": []},
                )
            )
        with Session(engine) as session:
            session.add_all(rows)
            session.commit()
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM plan WHERE id = 1"))  # the record outlives its plan
            conn.execute(
                text("DELETE FROM patient_version WHERE patient_id = :p"), {"p": patient.id}
            )
            conn.execute(text("DELETE FROM patient WHERE id = :p"), {"p": patient.id})
        assert delete_patient_recordings(data_dir, patient.id) == 1
        assert not (data_dir / "recordings" / patient.id).exists()
        with engine.connect() as conn:
            left = conn.execute(text("SELECT patient_id, plan_id, measures FROM session_record"))
            left = left.all()
            assert [(r[0], r[1]) for r in left] == [(other.id, None)]
        command.downgrade(_config(url), "0003")
        with engine.connect() as conn:
            names = set(inspect(conn).get_table_names())
            assert "session_record" not in names and {"patient", "plan"} <= names
            assert conn.execute(text("SELECT count(*) FROM patient")).scalar() == 1
        run_migrations(url)  # and up again
        with engine.connect() as conn:
            assert "session_record" in set(inspect(conn).get_table_names())
    finally:
        engine.dispose()


def test_0004_upgrade_with_data_on_sqlite(tmp_path):
    _upgrade_with_data(f"sqlite:///{tmp_path / 'old.db'}", tmp_path)


def test_0004_upgrade_with_data_on_postgresql(tmp_path):
    name = f"exotwin_mig_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        _upgrade_with_data(f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", tmp_path)
    finally:
        with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _upgrade_0006(url: str) -> None:
    """0005 -> 0006 with a session record in it: it reads ``ready`` (its measures were derived
    when it was stored), its acceptance means the stiffness; 0006 downgrades, the row stays."""
    command.upgrade(_config(url), "0005")
    engine = make_engine(url)
    try:
        patient = store.create_patient(engine, PatientCreate(**PATIENT), changed_by="ther")
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO app_user (id, username, is_active, is_superuser, role, "
                    "hashed_password, created_at) VALUES (1, 'ther', true, false, 'therapist', "
                    "'h', :t)"
                ),
                {"t": NOW},
            )
            conn.execute(
                text(
                    "INSERT INTO session_record (id, patient_id, patient_version, kind, user_id, "
                    "username, started_at, ended_at, created_at, recording_name, "
                    "recording_sha256, recording_bytes, measures, accepted_version) VALUES "
                    "(5, :p, 1, 'upload', 1, 'ther', :t, :t, :t, 's.csv', 'ab', 7, "
                    "'{\"rom\": {}}', 2)"
                ),
                {"p": patient.id, "t": NOW},
            )
        run_migrations(url)
        with engine.connect() as conn:
            ctx = MigrationContext.configure(
                conn, opts={"compare_type": True, "include_object": _only_session_record}
            )
            assert compare_metadata(ctx, SQLModel.metadata) == []
        with Session(engine) as session:
            row = session.get(SessionRecord, 5)
            assert row is not None and row.measures_state == "ready"
            assert row.measures_error is None and row.accepted_parts is None
            from app.session_records import accepted_parts

            assert accepted_parts(row) == {"stiffness"}
        command.downgrade(_config(url), "0005")
        with engine.connect() as conn:
            columns = {c["name"] for c in inspect(conn).get_columns("session_record")}
            assert "measures_state" not in columns and "accepted_parts" not in columns
            assert conn.execute(text("SELECT count(*) FROM session_record")).scalar() == 1
    finally:
        engine.dispose()


def test_0006_upgrade_with_data_on_sqlite(tmp_path):
    _upgrade_0006(f"sqlite:///{tmp_path / 'old6.db'}")


def test_0006_upgrade_with_data_on_postgresql():
    name = f"exotwin_mig6_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        _upgrade_0006(f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}")
    finally:
        with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
