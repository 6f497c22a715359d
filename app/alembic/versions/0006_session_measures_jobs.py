"""Session records whose measures are derived off the request path; measured crank friction.

* ``session_record.measures_state``: ``ready`` (every row before this revision: its measures
  were derived when it was stored), ``pending`` (a replay or a live stop stored the record
  and its recording; the background job derives the measures and the identification),
  ``refused`` (the twin cannot measure this recording — too short, crank outside the
  device's range …; the reason in ``measures_error``) or ``failed`` (the job failed; the
  reason in words);
* ``accepted_parts``: what a therapist accepted from the session into a new profile version
  (``stiffness``, ``crank_friction`` or both, comma-separated; ``null`` with an
  ``accepted_version`` — every row before this revision — means the stiffness);
* ``measures_error`` (the reason, ≤ 500 chars), ``measures_owner`` / ``measures_claimed_at``
  (which server process took the job and when: a pending record of a process that is gone
  is finished by the next start), ``measures_ready_at`` (when the job finished).

The measured crank friction of a patient (``crank_friction``: viscous N·m·s/rad, Coulomb
N·m, provenance) is a field of the profile version's JSON document
(``patient_version.data``): no column is needed, and every earlier version reads as
``null`` (the device's nominal friction).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TZ = sa.DateTime(timezone=True)
_COLUMNS = (
    "accepted_parts",
    "measures_ready_at",
    "measures_claimed_at",
    "measures_owner",
    "measures_error",
    "measures_state",
)


def upgrade() -> None:
    """Add the job columns (existing records are ``ready``)."""
    op.add_column(
        "session_record",
        sa.Column("measures_state", sa.String(length=16), nullable=False, server_default="ready"),
    )
    op.add_column("session_record", sa.Column("measures_error", sa.String(500), nullable=True))
    op.add_column("session_record", sa.Column("measures_owner", sa.String(200), nullable=True))
    op.add_column("session_record", sa.Column("measures_claimed_at", _TZ, nullable=True))
    op.add_column("session_record", sa.Column("measures_ready_at", _TZ, nullable=True))
    op.add_column("session_record", sa.Column("accepted_parts", sa.String(64), nullable=True))
    op.create_index(
        "ix_session_record_measures_state", "session_record", ["measures_state"], unique=False
    )


def downgrade() -> None:
    """Drop the job columns (a record still pending keeps empty measures)."""
    op.drop_index("ix_session_record_measures_state", table_name="session_record")
    for name in _COLUMNS:  # plain DROP COLUMN (SQLite ≥ 3.35, PostgreSQL); see 0005
        op.execute(f"ALTER TABLE session_record DROP COLUMN {name}")
