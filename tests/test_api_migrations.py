"""Alembic revision 0002 creates exactly the tables of app/models.py, and downgrades."""

from __future__ import annotations

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from sqlalchemy import inspect
from sqlmodel import SQLModel

import app.models
import app.session_records  # noqa: F401  (registers session_record, 0004)
import patients.tables  # noqa: F401
from app.core.db import ALEMBIC_INI, make_engine, run_migrations

SERVICE_TABLES = {
    "app_user",
    "auth_session",
    "plan",
    "simulation",
    "audit_log",
    "login_attempt",
    "session_record",
}


def _service_only(obj, name, type_, reflected, compare_to) -> bool:
    """Compare only the service's tables (the patient tables are 0001's business)."""
    table = name if type_ == "table" else getattr(getattr(obj, "table", None), "name", None)
    return table in SERVICE_TABLES


def test_0002_matches_the_models_and_downgrades(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.db'}"
    run_migrations(url)
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert set(inspect(conn).get_table_names()) >= SERVICE_TABLES
            opts = {"compare_type": True, "include_object": _service_only}
            ctx = MigrationContext.configure(conn, opts=opts)
            assert compare_metadata(ctx, SQLModel.metadata) == []
            assert ctx.get_current_revision() == "0004"
        config = Config(str(ALEMBIC_INI))
        config.set_main_option("script_location", str(ALEMBIC_INI.parent / "alembic"))
        config.set_main_option("sqlalchemy.url", url)
        command.downgrade(config, "0001")
        with engine.connect() as conn:
            names = set(inspect(conn).get_table_names())
            assert not SERVICE_TABLES & names and "patient" in names
        run_migrations(url)  # and up again
        with engine.connect() as conn:
            assert set(inspect(conn).get_table_names()) >= SERVICE_TABLES
    finally:
        engine.dispose()
