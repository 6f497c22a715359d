"""The JSON document a patient is exported to and imported from (format version 1).

::

    {
      "format": "exotwin.patient",
      "format_version": 1,
      "exported_at": "2026-12-12T20:00:00+00:00",
      "patient_id": "<uuid>",
      "versions": [
        {"version": 1, "created_at": "...", "changed_by": "...", "change_note": null,
         "data": { ...PatientData... }},
        ...
      ]
    }

Every version is validated with the same strict rules as a new profile; the versions must
be numbered 1, 2, … without gaps.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from patients.model import PatientData

__all__ = ["FORMAT", "FORMAT_VERSION", "ExportedVersion", "PatientDocument"]

#: Value of the ``format`` field.
FORMAT = "exotwin.patient"
#: Current value of ``format_version``.
FORMAT_VERSION = 1

_UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


class _Doc(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)


class ExportedVersion(_Doc):
    """One version of the profile as stored."""

    version: int = Field(ge=1, description="version number, 1 = as created")
    created_at: Annotated[AwareDatetime, Field(strict=False)] = Field(
        description="when it was saved (ISO 8601 with time zone)"
    )
    changed_by: str = Field(min_length=1, max_length=200, description="who saved it")
    change_note: str | None = Field(None, max_length=500, description="why")
    data: PatientData = Field(description="the profile")


class PatientDocument(_Doc):
    """A whole patient: every stored version, oldest first."""

    format: Literal["exotwin.patient"] = Field(description="always 'exotwin.patient'")
    format_version: Literal[1] = Field(description="document layout version")
    exported_at: Annotated[AwareDatetime, Field(strict=False)] = Field(
        description="when the file was written"
    )
    patient_id: str = Field(description="patient id (UUID, lower case)")
    versions: list[ExportedVersion] = Field(min_length=1, description="oldest first")

    @field_validator("patient_id")
    @classmethod
    def _uuid(cls, value: str) -> str:
        if not _UUID_RE.fullmatch(value):
            raise PydanticCustomError(
                "patient_id", "'{value}' is not a patient id (a lower-case UUID)", {"value": value}
            )
        return value

    @model_validator(mode="after")
    def _consecutive(self) -> PatientDocument:
        numbers = [v.version for v in self.versions]
        if numbers != list(range(1, len(numbers) + 1)):
            raise PydanticCustomError(
                "version_sequence",
                "versions must be numbered 1, 2, 3, ... in order; the file has {numbers}",
                {"numbers": str(numbers[:20])},
            )
        return self
