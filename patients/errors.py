"""Typed errors of the :mod:`patients` library.

Every message is written for the person who will read it: a therapist at the planning
screen or an operator at the command line. The service maps these to HTTP status codes
(404 for :class:`PatientNotFound`, 409 for :class:`VersionConflict` and
:class:`DuplicatePatientCode`, 422 for :class:`InvalidDocument` and
:class:`DeviceFitError`).
"""

from __future__ import annotations

__all__ = [
    "DeviceFitError",
    "DuplicatePatientCode",
    "InvalidDocument",
    "PatientError",
    "PatientNotFound",
    "RomUnreachable",
    "VersionConflict",
]


class PatientError(Exception):
    """Base class of every error raised by :mod:`patients`."""


class PatientNotFound(PatientError, LookupError):
    """No patient (or no such version of a patient) is stored.

    Attributes:
        key: The patient id or clinic code that was looked up.
        version: The requested version, or ``None`` for the latest one.
    """

    def __init__(self, key: str, version: int | None = None) -> None:
        self.key = key
        self.version = version
        what = f"patient {key!r}" if version is None else f"version {version} of patient {key!r}"
        super().__init__(f"{what} does not exist")


class VersionConflict(PatientError):
    """An update was based on a version that is no longer the latest one.

    Someone else saved the profile in the meantime; nothing was written. Reload the
    profile, re-apply the change and save again.

    Attributes:
        patient_id: The patient's id.
        expected_version: The version the caller based its change on.
        current_version: The version stored now (``None`` when unknown).
    """

    def __init__(self, patient_id: str, expected_version: int, current_version: int | None) -> None:
        self.patient_id = patient_id
        self.expected_version = expected_version
        self.current_version = current_version
        now = "" if current_version is None else f" (the stored version is {current_version})"
        super().__init__(
            f"patient {patient_id!r} was changed by someone else: your edit is based on "
            f"version {expected_version}{now}; nothing was saved, reload and try again"
        )


class DuplicatePatientCode(PatientError):
    """Another patient already uses this pseudonymous clinic code.

    Attributes:
        code: The clinic code.
    """

    def __init__(self, code: str) -> None:
        self.code = code
        super().__init__(f"another patient already has the clinic code {code!r}")


class InvalidDocument(PatientError, ValueError):
    """A patient export document could not be imported; nothing was changed."""


class DeviceFitError(PatientError, ValueError):
    """The exoskeleton cannot be fitted to this patient's hand.

    Raised when the fitted linkage does not assemble or is singular. The message says so
    in plain words and gives the phalanx lengths that were used.
    """


class RomUnreachable(DeviceFitError):
    """The fitted exoskeleton cannot move the finger within the patient's passive ROM.

    Attributes:
        crank_range_deg: Reachable crank range ``(min, max)`` in degrees.
        joint_ranges_deg: Joint angle at each end of the crank range, degrees, by joint.
        patient_rom_deg: The patient's passive ROM ``(min, max)`` in degrees, by joint.
    """

    def __init__(
        self,
        message: str,
        *,
        crank_range_deg: tuple[float, float],
        joint_ranges_deg: dict[str, tuple[float, float]],
        patient_rom_deg: dict[str, tuple[float, float]],
    ) -> None:
        self.crank_range_deg = crank_range_deg
        self.joint_ranges_deg = joint_ranges_deg
        self.patient_rom_deg = patient_rom_deg
        super().__init__(message)
