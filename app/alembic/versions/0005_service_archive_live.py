"""Patient archive and live-session ownership across workers.

* ``patient.archived_at`` / ``patient.archived_by``: an archived patient is hidden from the
  default patient list (``GET /patients/``; shown with ``archived=true``) and stays readable
  by id with all its versions, plans and simulations;
* ``live_owner``: the one live-session slot of the server, shared by every worker (which
  worker runs the session, its id and heartbeat, the session's info for the other workers'
  feeds; see ``app/live/feed.py``).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


_TZ = sa.DateTime(timezone=True)


def upgrade() -> None:
    """Add the archive columns (plain ADD COLUMN: existing patients stay active) and the
    live-session slot table."""
    op.add_column("patient", sa.Column("archived_at", _TZ, nullable=True))
    op.add_column("patient", sa.Column("archived_by", sa.String(length=200), nullable=True))
    op.create_table(
        "live_owner",
        sa.Column("slot", sa.Integer(), nullable=False),
        sa.Column("owner", sa.String(length=200), nullable=True),
        sa.Column("session_id", sa.Integer(), nullable=True),
        sa.Column("patient_id", sa.String(length=64), nullable=True),
        sa.Column("heartbeat_at", _TZ, nullable=True),
        sa.Column("session_json", sa.Text(), nullable=True),
        sa.Column("next_id", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("slot"),
    )


def downgrade() -> None:
    """Drop the table and the columns (the archive state is lost; every patient is active)."""
    op.drop_table("live_owner")
    # A plain ALTER TABLE … DROP COLUMN (SQLite ≥ 3.35 and PostgreSQL): a batch copy of
    # ``patient`` would DROP the table, which the foreign keys of ``session_record`` (0004)
    # refuse on SQLite.
    op.execute("ALTER TABLE patient DROP COLUMN archived_by")
    op.execute("ALTER TABLE patient DROP COLUMN archived_at")
