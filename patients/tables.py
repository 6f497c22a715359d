"""Database tables of patient profiles (SQLModel / SQLAlchemy 2).

Two tables; nothing stored is ever overwritten:

* ``patient`` — one row per patient: id, the current clinic code (unique) and the number
  of its latest version, ``current_version``. Moving ``current_version`` from *v* to *v + 1*
  with ``UPDATE … WHERE current_version = v`` is the optimistic-concurrency check: of two
  writers that both read version *v*, exactly one updates a row.
* ``patient_version`` — one row per saved version, primary key ``(patient_id, version)``
  (so no version number can be written twice), with who saved it, when, why, and the
  validated profile as JSON.

The schema is created by the Alembic migration ``0001`` in ``app/alembic/``, which must be
kept identical to these definitions.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, ClassVar

import sqlalchemy as sa
from sqlalchemy.dialects.postgresql import JSONB
from sqlmodel import Field, SQLModel

__all__ = ["SCHEMA_VERSION", "PatientRow", "PatientVersionRow"]

#: Version of the JSON layout stored in ``patient_version.data``.
SCHEMA_VERSION = 1

_JSON = sa.JSON().with_variant(JSONB(), "postgresql")


class PatientRow(SQLModel, table=True):
    """One patient: identity and the pointer to the latest version."""

    __tablename__: ClassVar[str] = "patient"
    __table_args__: ClassVar[tuple[Any, ...]] = (
        sa.UniqueConstraint("code", name="uq_patient_code"),
        sa.CheckConstraint("current_version >= 1", name="ck_patient_current_version"),
    )

    id: str = Field(primary_key=True, max_length=36, description="UUID")
    code: str = Field(max_length=32, description="pseudonymous clinic code")
    current_version: int = Field(description="number of the latest version")
    created_at: datetime = Field(sa_type=sa.DateTime(timezone=True), description="UTC")
    updated_at: datetime = Field(sa_type=sa.DateTime(timezone=True), description="UTC")
    archived_at: datetime | None = Field(
        default=None,
        sa_type=sa.DateTime(timezone=True),
        description="UTC time the patient was archived (hidden from the list); None = active",
    )
    archived_by: str | None = Field(default=None, max_length=200, description="who archived it")


class PatientVersionRow(SQLModel, table=True):
    """One saved version of a patient's profile (immutable once written)."""

    __tablename__: ClassVar[str] = "patient_version"
    __table_args__: ClassVar[tuple[Any, ...]] = (
        sa.CheckConstraint("version >= 1", name="ck_patient_version_version"),
    )

    patient_id: str = Field(
        primary_key=True,
        max_length=36,
        sa_column_kwargs={"nullable": False},
        foreign_key="patient.id",
    )
    version: int = Field(primary_key=True)
    created_at: datetime = Field(sa_type=sa.DateTime(timezone=True), description="UTC")
    changed_by: str = Field(max_length=200, description="who saved this version")
    change_note: str | None = Field(default=None, max_length=500)
    schema_version: int = Field(default=SCHEMA_VERSION)
    data: dict[str, Any] = Field(sa_type=_JSON, description="validated PatientData")
