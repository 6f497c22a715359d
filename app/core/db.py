"""Database engines and migrations: SQLite by default, PostgreSQL by URL.

* SQLite (``sqlite:///path``): write-ahead log (WAL), ``foreign_keys=ON``,
  ``synchronous=FULL``, a busy timeout, and real transactions: the driver's implicit
  transaction handling is switched off and every transaction starts with an explicit
  ``BEGIN`` (``BEGIN IMMEDIATE`` when the connection has the execution option
  ``sqlite_begin="IMMEDIATE"``, which the patient store uses for writes so that two writers
  queue on the write lock instead of failing on a stale snapshot).
* PostgreSQL (``postgresql+psycopg://user@host:port/db``; ``postgresql://`` and
  ``postgres://`` are read as psycopg 3 too).

:func:`run_migrations` upgrades a database to the newest Alembic revision of
``app/alembic/`` (serialised: an advisory lock on PostgreSQL, an immediate transaction on
SQLite, so two processes starting at once do not both create the tables).
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url

__all__ = [
    "ALEMBIC_INI",
    "SQLITE_BUSY_TIMEOUT_MS",
    "make_engine",
    "normalize_url",
    "run_migrations",
]

#: The Alembic configuration of the service.
ALEMBIC_INI = Path(__file__).resolve().parents[1] / "alembic.ini"
#: How long a SQLite connection waits for the write lock before failing, ms.
SQLITE_BUSY_TIMEOUT_MS = 15_000
#: Arbitrary key of the PostgreSQL advisory lock held while migrating.
_MIGRATION_LOCK_KEY = 0x6578_6F74  # "exot"


def normalize_url(url: str) -> str:
    """Map ``postgresql://`` / ``postgres://`` to the psycopg 3 driver; others unchanged."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def _enable_wal(cursor: Any) -> None:
    """Switch to WAL, retrying while another connection holds the lock.

    Two connections opening a fresh file at once both hold a shared lock and both need the
    exclusive one to change the journal mode; SQLite then answers one of them "database is
    locked" at once, without the busy handler (it would deadlock). Retrying after the
    statement released its lock succeeds once the other has switched.
    """
    deadline = time.monotonic() + SQLITE_BUSY_TIMEOUT_MS / 1000
    delay = 0.005
    while True:
        try:
            cursor.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as error:
            if "locked" not in str(error) or time.monotonic() > deadline:
                raise
        time.sleep(delay)
        delay = min(2 * delay, 0.2)


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    dbapi_connection.isolation_level = None  # we issue BEGIN ourselves (see _sqlite_begin)
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys = ON")
        _enable_wal(cursor)
        cursor.execute("PRAGMA synchronous = FULL")
    finally:
        cursor.close()


def _sqlite_begin(conn: Any) -> None:
    mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
    if mode not in ("DEFERRED", "IMMEDIATE", "EXCLUSIVE"):
        raise ValueError(f"sqlite_begin must be DEFERRED, IMMEDIATE or EXCLUSIVE, not {mode!r}")
    conn.exec_driver_sql(f"BEGIN {mode}")


def make_engine(url: str, **kwargs: Any) -> Engine:
    """Create an engine for ``url`` with the settings this service relies on.

    Args:
        url: SQLAlchemy URL, e.g. ``sqlite:///var/exotwin.db`` or
            ``postgresql+psycopg://postgres@127.0.0.1:5432/exotwin``.
        **kwargs: Passed to :func:`sqlalchemy.create_engine`.

    Returns:
        The engine. For a SQLite file the parent folder is created if missing.
    """
    url = normalize_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, **kwargs)
        event.listen(engine, "connect", _sqlite_on_connect)
        event.listen(engine, "begin", _sqlite_begin)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(url, **kwargs)


def run_migrations(url: str) -> None:
    """Upgrade the database at ``url`` to the newest Alembic revision (``head``).

    Args:
        url: SQLAlchemy URL (see :func:`make_engine`).
    """
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            if engine.dialect.name == "sqlite":
                connection.execution_options(sqlite_begin="IMMEDIATE")
            config = Config(str(ALEMBIC_INI))
            config.set_main_option("script_location", str(ALEMBIC_INI.parent / "alembic"))
            config.attributes["connection"] = connection
            with connection.begin():
                if engine.dialect.name == "postgresql":
                    connection.exec_driver_sql(
                        f"SELECT pg_advisory_xact_lock({_MIGRATION_LOCK_KEY})"
                    )
                command.upgrade(config, "head")
    finally:
        engine.dispose()
