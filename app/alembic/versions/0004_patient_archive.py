"""Patients can be archived and restored: ``patient.archived_at`` / ``patient.archived_by``.

An archived patient is hidden from the default patient list (``GET /patients/``; shown with
``archived=true``) and stays readable by id with all its versions, plans and simulations.

Revision ID: 0004_patient_archive
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_patient_archive"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add the two nullable columns (plain ADD COLUMN: existing patients stay active)."""
    op.add_column("patient", sa.Column("archived_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("patient", sa.Column("archived_by", sa.String(length=200), nullable=True))


def downgrade() -> None:
    """Drop the columns (the archive state is lost; every patient is active again)."""
    with op.batch_alter_table("patient") as batch:
        batch.drop_column("archived_by")
        batch.drop_column("archived_at")
