"""Phalanx lengths from hand length (Buchholz, Armstrong & Goldstein 1992), in mm.

L_i = r_i · HL with HL the hand length (wrist crease to the tip of the middle finger) and
r_i the ratios of :data:`patients.literature.BUCHHOLZ_RATIOS` (index 0.265/0.143/0.097,
middle 0.277/0.170/0.108, ring 0.259/0.165/0.107, little 0.206/0.117/0.093). A measured
length overrides its prediction.
"""

from __future__ import annotations

from typing import Protocol

from patients.literature import BUCHHOLZ_RATIOS, Finger

__all__ = ["HandMeasurements", "phalanx_lengths_mm", "predicted_phalanx_lengths_mm"]


class _MeasuredLengths(Protocol):
    @property
    def proximal_mm(self) -> float | None: ...
    @property
    def middle_mm(self) -> float | None: ...
    @property
    def distal_mm(self) -> float | None: ...


class HandMeasurements(Protocol):
    """What :func:`phalanx_lengths_mm` reads from a profile (``patients.model.PatientData``).

    A structural type, so this module depends on the literature only and
    ``patients.model`` can use the predictions without an import cycle.
    """

    @property
    def hand_length_mm(self) -> float: ...
    @property
    def finger(self) -> Finger: ...
    @property
    def phalanx_lengths(self) -> _MeasuredLengths: ...


def predicted_phalanx_lengths_mm(
    hand_length_mm: float, finger: Finger
) -> tuple[float, float, float]:
    """Predicted (proximal, middle, distal) phalanx lengths, mm.

    Args:
        hand_length_mm: Hand length HL, mm.
        finger: ``index``, ``middle``, ``ring`` or ``little``.

    Returns:
        ``(L1, L2, L3)`` in mm from the Buchholz et al. 1992 ratios.
    """
    r1, r2, r3 = BUCHHOLZ_RATIOS[finger]
    return (r1 * hand_length_mm, r2 * hand_length_mm, r3 * hand_length_mm)


def phalanx_lengths_mm(data: HandMeasurements) -> tuple[float, float, float]:
    """Phalanx lengths used for the device fit, mm: measured where given, else predicted.

    Args:
        data: The patient profile (a ``patients.model.PatientData``).

    Returns:
        ``(L1, L2, L3)`` in mm.
    """
    predicted = predicted_phalanx_lengths_mm(data.hand_length_mm, data.finger)
    measured = (
        data.phalanx_lengths.proximal_mm,
        data.phalanx_lengths.middle_mm,
        data.phalanx_lengths.distal_mm,
    )
    l1, l2, l3 = (p if m is None else m for m, p in zip(measured, predicted, strict=True))
    return (l1, l2, l3)
