"""Roles, account lifecycle, plan archive, shared sign-in limiter, append-only audit log.

* ``app_user.role`` (admin / therapist / readonly; existing superusers become admins, every
  other existing account a therapist) and ``app_user.password_changed_at``;
* ``plan.archived_at`` (archive before delete, restorable);
* ``login_attempt``: failed sign-ins in the database, shared by every worker, surviving a
  restart;
* triggers that refuse ``UPDATE`` and ``DELETE`` on ``audit_log`` (SQLite and PostgreSQL).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TZ = sa.DateTime(timezone=True)

_SQLITE_TRIGGERS = (
    "CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log "
    "BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END",
    "CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log "
    "BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END",
)
_PG_TRIGGERS = (
    "CREATE OR REPLACE FUNCTION audit_log_append_only() RETURNS trigger AS $$ "
    "BEGIN RAISE EXCEPTION 'audit_log is append-only'; END; $$ LANGUAGE plpgsql",
    "CREATE TRIGGER audit_log_no_change BEFORE UPDATE OR DELETE ON audit_log "
    "FOR EACH ROW EXECUTE FUNCTION audit_log_append_only()",
    "CREATE TRIGGER audit_log_no_truncate BEFORE TRUNCATE ON audit_log "
    "FOR EACH STATEMENT EXECUTE FUNCTION audit_log_append_only()",
)


def upgrade() -> None:
    """Add the columns, the limiter table and the audit-log triggers (data kept)."""
    # Plain ADD COLUMN (SQLite supports it): a batch rebuild would drop app_user, which the
    # foreign keys of existing sessions, plans and simulations refuse.
    op.add_column(
        "app_user",
        sa.Column(
            "role", sa.String(length=16), nullable=False, server_default=sa.text("'therapist'")
        ),
    )
    op.add_column("app_user", sa.Column("password_changed_at", _TZ, nullable=True))
    op.execute("UPDATE app_user SET role = 'admin' WHERE is_superuser")
    op.add_column("plan", sa.Column("archived_at", _TZ, nullable=True))
    op.create_table(
        "login_attempt",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("at", _TZ, nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_login_attempt_key", "login_attempt", ["key"])
    op.create_index("ix_login_attempt_at", "login_attempt", ["at"])
    dialect = op.get_bind().dialect.name
    for statement in _PG_TRIGGERS if dialect == "postgresql" else _SQLITE_TRIGGERS:
        op.execute(statement)


def downgrade() -> None:
    """Drop what :func:`upgrade` added."""
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS audit_log_no_change ON audit_log")
        op.execute("DROP TRIGGER IF EXISTS audit_log_no_truncate ON audit_log")
        op.execute("DROP FUNCTION IF EXISTS audit_log_append_only()")
    else:
        op.execute("DROP TRIGGER IF EXISTS audit_log_no_update")
        op.execute("DROP TRIGGER IF EXISTS audit_log_no_delete")
    op.drop_table("login_attempt")
    op.drop_column("plan", "archived_at")  # SQLite ≥ 3.35 drops columns in place
    op.drop_column("app_user", "password_changed_at")
    op.drop_column("app_user", "role")
