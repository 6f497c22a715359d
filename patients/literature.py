"""Published figures the patient model is built on (degrees, mm, N·mm at this interface).

Sources:

* **Phalanx lengths** — Buchholz B, Armstrong TJ, Goldstein SA. *Anthropometric data for
  describing the kinematics of the human hand.* Ergonomics 1992;35(3):261–273. Segment
  length as a fraction of hand length HL (wrist crease to the tip of the middle finger),
  joint centre to joint centre, the distal segment to the fingertip.
* **Range of motion** — American Academy of Orthopaedic Surgeons, *Joint Motion: Method of
  Measuring and Recording* (AAOS 1965; Greene & Heckman 1994): MCP 0–90°, PIP 0–100°,
  DIP 0–90°. Functional range for activities of daily living: Bain GI et al., *The
  functional range of motion of the finger joints*, J Hand Surg Eur 2015;40(4):406–411:
  MCP 19–71°, PIP 23–87°, DIP 10–64°.
* **Passive elastic moment** — double-exponential fits of the Kuo & Deshpande type
  (Kuo PH, Deshpande AD, BioRob 2012, index finger MCP; PIP fit of the same form), in the
  form of docs/model/literature.md with θ in degrees and τ in N·mm::

      τ(θ) = A·(exp(−B·(θ − E)) − 1) − C·(exp(D·(θ − F)) − 1)

  Rest angle (τ = 0) ≈ 33° MCP / 27° PIP; stiffness at rest ≈ 0.045 / 0.011 N·m/rad.
* **DIP** — no published fit was found. *Assumption* (documented, replace with a
  measurement when one exists): the PIP shape (same exponents B, D) with both amplitudes
  halved, giving about half the PIP stiffness (the DIP is the smaller joint, crossed by the
  smaller distal tendon insertions and collateral ligaments, and its passive moment arm is
  shorter), and E, F shifted by −7° so the rest angle is ≈ 20° flexion (the relaxed-hand
  posture, where the DIP rests less flexed than the PIP).
* **Spasticity prior** — a small study (n = 4 stroke + 4 healthy), Front. Bioeng.
  Biotechnol. 2020, PMC7775510: MCP passive stiffness ≈ 2× healthy at Modified Ashworth
  1+, ≈ 12–16× at MAS 2–3, rest angles shifted to 35–64° flexion. Used *only* as a planning
  prior when nothing was measured, never as clinical truth. MAS 1 (no value published) is
  interpolated at 1.5×; MAS 4 (rigid in flexion) reuses the MAS 3 prior and is flagged,
  because a rigid joint is outside what the prior describes. The MCP factors are applied
  to PIP and DIP as well, and their rest angles are shifted by the same number of degrees
  as the MCP's (an extrapolation: flexor spasticity flexes the whole finger).
* **Damping** — ~1e-3–1e-2 N·m·s/rad per joint (weakly sourced; a parameter, default
  5e-3 N·m·s/rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

__all__ = [
    "AAOS_ROM_DEG",
    "ASHWORTH_GRADES",
    "ASHWORTH_PRIOR",
    "BUCHHOLZ_RATIOS",
    "DEFAULT_DAMPING_NMS_PER_RAD",
    "FINGERS",
    "FUNCTIONAL_ROM_DEG",
    "HAND_LENGTH_PLAUSIBLE_MM",
    "HAND_LENGTH_TYPICAL_MM",
    "HEALTHY_PASSIVE",
    "JOINTS",
    "SIDES",
    "AshworthGrade",
    "AshworthPrior",
    "DoubleExponentialParams",
    "Finger",
    "Joint",
    "Side",
    "double_exponential_torque_nmm",
    "rest_angle_deg",
    "stiffness_nm_per_rad",
]

Finger = Literal["index", "middle", "ring", "little"]
Side = Literal["left", "right"]
Joint = Literal["mcp", "pip", "dip"]
AshworthGrade = Literal["0", "1", "1+", "2", "3", "4"]

FINGERS: Final[tuple[Finger, ...]] = ("index", "middle", "ring", "little")
SIDES: Final[tuple[Side, ...]] = ("left", "right")
JOINTS: Final[tuple[Joint, ...]] = ("mcp", "pip", "dip")
ASHWORTH_GRADES: Final[tuple[AshworthGrade, ...]] = ("0", "1", "1+", "2", "3", "4")

#: Buchholz, Armstrong & Goldstein 1992 (Ergonomics 35:261): (proximal, middle, distal)
#: phalanx length as a fraction of hand length.
BUCHHOLZ_RATIOS: Final[dict[Finger, tuple[float, float, float]]] = {
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}

#: Hand lengths accepted at all, mm (outside this the number is almost surely a typo).
HAND_LENGTH_PLAUSIBLE_MM: Final[tuple[float, float]] = (120.0, 260.0)
#: Adult range (≈ 5th-percentile women 165 mm … 95th-percentile men 210 mm, with margin);
#: outside it the profile is accepted with a warning.
HAND_LENGTH_TYPICAL_MM: Final[tuple[float, float]] = (150.0, 230.0)

#: AAOS normal active/passive ROM, degrees of flexion (min = full extension).
AAOS_ROM_DEG: Final[dict[Joint, tuple[float, float]]] = {
    "mcp": (0.0, 90.0),
    "pip": (0.0, 100.0),
    "dip": (0.0, 90.0),
}

#: Bain et al. 2015 functional ROM for activities of daily living, degrees.
FUNCTIONAL_ROM_DEG: Final[dict[Joint, tuple[float, float]]] = {
    "mcp": (19.0, 71.0),
    "pip": (23.0, 87.0),
    "dip": (10.0, 64.0),
}

#: Default joint damping, N·m·s/rad (docs/model/literature.md: ~1e-3–1e-2).
DEFAULT_DAMPING_NMS_PER_RAD: Final[float] = 5e-3


@dataclass(frozen=True, slots=True)
class DoubleExponentialParams:
    """Parameters of the published double-exponential passive moment (degrees, N·mm).

    ``τ(θ) = A·(exp(−B·(θ − E)) − 1) − C·(exp(D·(θ − F)) − 1)``, θ in degrees, τ in N·mm.

    Attributes:
        a_nmm: A, N·mm.
        b_per_deg: B, 1/deg.
        c_nmm: C, N·mm.
        d_per_deg: D, 1/deg.
        e_deg: E, degrees.
        f_deg: F, degrees.
    """

    a_nmm: float
    b_per_deg: float
    c_nmm: float
    d_per_deg: float
    e_deg: float
    f_deg: float

    def scaled(self, factor: float, shift_deg: float = 0.0) -> DoubleExponentialParams:
        """Multiply the moment (and stiffness) by ``factor`` and shift it ``shift_deg``.

        Args:
            factor: Stiffness multiplier (dimensionless, > 0); the rest angle is unchanged.
            shift_deg: Rest-angle shift in degrees (positive = more flexed).

        Returns:
            New parameters with ``τ'(θ) = factor · τ(θ − shift_deg)``.
        """
        return DoubleExponentialParams(
            a_nmm=self.a_nmm * factor,
            b_per_deg=self.b_per_deg,
            c_nmm=self.c_nmm * factor,
            d_per_deg=self.d_per_deg,
            e_deg=self.e_deg + shift_deg,
            f_deg=self.f_deg + shift_deg,
        )


#: Healthy passive moments (index finger). MCP and PIP: published fits (docs/model/literature.md).
#: DIP: the documented assumption of this module's docstring (PIP shape, half stiffness,
#: rest ≈ 20°).
HEALTHY_PASSIVE: Final[dict[Joint, DoubleExponentialParams]] = {
    "mcp": DoubleExponentialParams(1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": DoubleExponentialParams(0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
    "dip": DoubleExponentialParams(0.6992 / 2, 0.05, 2.3469 / 2, 0.05, 36.30 - 7.0, 23.31 - 7.0),
}


@dataclass(frozen=True, slots=True)
class AshworthPrior:
    """Planning prior for one Modified Ashworth grade (PMC7775510; see module docstring).

    Attributes:
        stiffness_factor: Multiplier on the healthy passive moment (dimensionless).
        mcp_rest_deg: MCP rest angle in degrees, or ``None`` to keep the healthy one.
        note: One sentence for the UI saying where the numbers come from.
    """

    stiffness_factor: float
    mcp_rest_deg: float | None
    note: str


ASHWORTH_PRIOR: Final[dict[AshworthGrade, AshworthPrior]] = {
    "0": AshworthPrior(1.0, None, "MAS 0: healthy published fits"),
    "1": AshworthPrior(1.5, None, "MAS 1: 1.5x healthy (interpolated, no published value)"),
    "1+": AshworthPrior(2.0, 35.0, "MAS 1+: 2x healthy, MCP rest 35 deg (PMC7775510)"),
    "2": AshworthPrior(12.0, 50.0, "MAS 2: 12x healthy, MCP rest 50 deg (PMC7775510)"),
    "3": AshworthPrior(16.0, 64.0, "MAS 3: 16x healthy, MCP rest 64 deg (PMC7775510)"),
    "4": AshworthPrior(
        16.0,
        64.0,
        "MAS 4: joint rigid; MAS 3 prior reused, outside what the prior describes: measure",
    ),
}


def double_exponential_torque_nmm(params: DoubleExponentialParams, angle_deg: float) -> float:
    """Passive moment of the published form, N·mm, at ``angle_deg`` degrees of flexion."""
    p = params
    return p.a_nmm * (math.exp(-p.b_per_deg * (angle_deg - p.e_deg)) - 1.0) - p.c_nmm * (
        math.exp(p.d_per_deg * (angle_deg - p.f_deg)) - 1.0
    )


def rest_angle_deg(params: DoubleExponentialParams) -> float:
    """Angle (degrees) where the passive moment is zero, by bisection on [−90°, 180°].

    The published form is strictly decreasing in θ when A, B, C, D > 0, so the root is
    unique.
    """
    lo, hi = -90.0, 180.0
    if double_exponential_torque_nmm(params, lo) * double_exponential_torque_nmm(params, hi) > 0:
        raise ValueError("the passive moment has no rest angle in [-90, 180] degrees")
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if double_exponential_torque_nmm(params, mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def stiffness_nm_per_rad(params: DoubleExponentialParams, angle_deg: float) -> float:
    """Passive stiffness −dτ/dθ at ``angle_deg``, converted to N·m/rad."""
    p = params
    slope_nmm_per_deg = -p.a_nmm * p.b_per_deg * math.exp(
        -p.b_per_deg * (angle_deg - p.e_deg)
    ) - p.c_nmm * p.d_per_deg * math.exp(p.d_per_deg * (angle_deg - p.f_deg))
    return -slope_nmm_per_deg * 1e-3 * 180.0 / math.pi
