"""Patient profiles: anthropometry, passive stiffness, safety limits, versioned storage.

A library (it never imports :mod:`app`). Importing :mod:`patients` is cheap: the twin
(Pinocchio) is only loaded by :mod:`patients.scaling`.

Modules: :mod:`patients.model` (pydantic models), :mod:`patients.literature` (published
figures), :mod:`patients.anthropometry` (phalanx lengths), :mod:`patients.stiffness`
(passive priors), :mod:`patients.scaling` (profile → twin), :mod:`patients.tables` and
:mod:`patients.store` (database), :mod:`patients.document` (export format),
:mod:`patients.errors`.
"""

from patients.errors import (
    DeviceFitError,
    DuplicatePatientCode,
    InvalidDocument,
    PatientError,
    PatientNotFound,
    RomUnreachable,
    VersionConflict,
)
from patients.model import (
    PatientCreate,
    PatientData,
    PatientPublic,
    PatientSummary,
    PatientUpdate,
    describe_validation_error,
)

__all__ = [
    "DeviceFitError",
    "DuplicatePatientCode",
    "InvalidDocument",
    "PatientCreate",
    "PatientData",
    "PatientError",
    "PatientNotFound",
    "PatientPublic",
    "PatientSummary",
    "PatientUpdate",
    "RomUnreachable",
    "VersionConflict",
    "describe_validation_error",
]
