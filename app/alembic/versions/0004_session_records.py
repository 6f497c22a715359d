"""Session records: a recorded session of a patient with the measures the twin derived.

* ``session_record``: patient (``ON DELETE CASCADE``) and the version it ran against, the
  plan (``ON DELETE SET NULL``; a snapshot of it is kept) and its version, who ran it,
  start/end, the recording file under the data dir (path, sha256, size; the path is cleared
  when the retention removes the file), the measures and the identification (JSON), and
  which profile version accepted its identification.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TZ = sa.DateTime(timezone=True)


def upgrade() -> None:
    """Create ``session_record`` (existing data untouched)."""
    op.create_table(
        "session_record",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.String(length=36), nullable=False),
        sa.Column("patient_version", sa.Integer(), nullable=False),
        sa.Column("plan_id", sa.Integer(), nullable=True),
        sa.Column("plan_version", sa.Integer(), nullable=True),
        sa.Column("plan_snapshot", sa.JSON(), nullable=True),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("started_at", _TZ, nullable=False),
        sa.Column("ended_at", _TZ, nullable=False),
        sa.Column("created_at", _TZ, nullable=False),
        sa.Column("recording_name", sa.String(length=200), nullable=False),
        sa.Column("recording_path", sa.String(length=300), nullable=True),
        sa.Column("recording_sha256", sa.String(length=64), nullable=False),
        sa.Column("recording_bytes", sa.Integer(), nullable=False),
        sa.Column("recording_purged_at", _TZ, nullable=True),
        sa.Column("measures", sa.JSON(), nullable=False),
        sa.Column("identification", sa.JSON(), nullable=True),
        sa.Column("identification_error", sa.String(length=500), nullable=True),
        sa.Column("accepted_version", sa.Integer(), nullable=True),
        sa.Column("accepted_at", _TZ, nullable=True),
        sa.Column("accepted_by", sa.String(length=64), nullable=True),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(["patient_id"], ["patient.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["plan_id"], ["plan.id"], ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["user_id"], ["app_user.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_session_record_patient_id", "session_record", ["patient_id"])


def downgrade() -> None:
    """Drop ``session_record`` (the recording files stay on disk)."""
    op.drop_index("ix_session_record_patient_id", table_name="session_record")
    op.drop_table("session_record")
