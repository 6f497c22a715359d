"""Patient profiles: ``patient`` and ``patient_version`` (see patients/tables.py).

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Create the patient tables."""
    op.create_table(
        "patient",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("code", sa.String(length=32), nullable=False),
        sa.Column("current_version", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_patient"),
        sa.UniqueConstraint("code", name="uq_patient_code"),
        sa.CheckConstraint("current_version >= 1", name="ck_patient_current_version"),
    )
    op.create_table(
        "patient_version",
        sa.Column("patient_id", sa.String(length=36), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("changed_by", sa.String(length=200), nullable=False),
        sa.Column("change_note", sa.String(length=500), nullable=True),
        sa.Column("schema_version", sa.Integer(), nullable=False),
        sa.Column("data", sa.JSON().with_variant(JSONB(), "postgresql"), nullable=False),
        sa.PrimaryKeyConstraint("patient_id", "version", name="pk_patient_version"),
        sa.ForeignKeyConstraint(["patient_id"], ["patient.id"], name="fk_patient_version_patient"),
        sa.CheckConstraint("version >= 1", name="ck_patient_version_version"),
    )


def downgrade() -> None:
    """Drop the patient tables."""
    op.drop_table("patient_version")
    op.drop_table("patient")
