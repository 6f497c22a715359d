"""Alembic 0003 upgrades a database at 0002 with data in it: superusers become admins, the
others therapists, plans stay (not archived), the audit log becomes append-only; on SQLite
and on the local PostgreSQL."""

from __future__ import annotations

import uuid

import psycopg
import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from app.core.db import ALEMBIC_INI, make_engine, run_migrations

ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"
NOW = "2026-12-12 10:00:00+00:00"


def _upgrade_0002_with_data_then_head(url: str) -> None:
    config = Config(str(ALEMBIC_INI))
    config.set_main_option("script_location", str(ALEMBIC_INI.parent / "alembic"))
    config.set_main_option("sqlalchemy.url", url)
    command.upgrade(config, "0002")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            for uid, name, su in ((1, "old-admin", True), (2, "old-user", False)):
                conn.execute(
                    text(
                        "INSERT INTO app_user (id, username, is_active, is_superuser, "
                        "hashed_password, created_at) VALUES (:i, :n, true, :s, 'h', :t)"
                    ),
                    {"i": uid, "n": name, "s": su, "t": NOW},
                )
            conn.execute(
                text(
                    "INSERT INTO plan (id, name, segments, repetitions, contact, version, "
                    "owner_id, created_at, updated_at) VALUES "
                    "(1, 'kept', '[]', 1, '{}', 3, 2, :t, :t)"
                ),
                {"t": NOW},
            )
            conn.execute(
                text("INSERT INTO audit_log (at, username, action) VALUES (:t, 'old-user', 'x')"),
                {"t": NOW},
            )
        run_migrations(url)  # 0002 -> head, as `exotwin serve` does
        with engine.connect() as conn:
            roles = dict(conn.execute(text("SELECT username, role FROM app_user")).all())
            assert roles == {"old-admin": "admin", "old-user": "therapist"}
            plan = conn.execute(text("SELECT name, version, archived_at FROM plan")).one()
            assert tuple(plan) == ("kept", 3, None)
            assert conn.execute(text("SELECT count(*) FROM audit_log")).scalar() == 1
            assert conn.execute(text("SELECT count(*) FROM login_attempt")).scalar() == 0
            with pytest.raises(DBAPIError, match="append-only"):
                conn.execute(text("UPDATE audit_log SET action = 'forged'"))
            conn.rollback()
            with pytest.raises(DBAPIError, match="append-only"):
                conn.execute(text("DELETE FROM audit_log"))
            conn.rollback()
    finally:
        engine.dispose()


def test_0003_upgrade_keeps_data_on_sqlite(tmp_path):
    _upgrade_0002_with_data_then_head(f"sqlite:///{tmp_path / 'old.db'}")


def test_0003_upgrade_keeps_data_on_postgresql():
    name = f"exotwin_mig_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        _upgrade_0002_with_data_then_head(f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}")
    finally:
        with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
