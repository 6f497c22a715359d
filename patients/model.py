"""Patient profile models (pydantic v2, strict): what a therapist enters about one finger.

Strict means strict: a JSON ``false`` is not a number, ``"185"`` is not a number, unknown
fields are refused, NaN and ±inf are refused. Every number carries its unit in its name
(``_mm``, ``_deg``, ``_n``, ``_nmm``, ``_per_deg``, ``_deg_s``, ``_nms_per_rad``) and has a
plausible range; an out-of-range value fails with the field's location, the value and the
allowed range.

Three families, as the service needs them:

* :class:`PatientCreate` — a full profile (``PatientData``) as entered.
* :class:`PatientUpdate` — a partial change: only the fields given are replaced (a nested
  block such as ``rom`` is replaced as a whole).
* :class:`PatientPublic` — one stored version as shown: the data plus id, version,
  timestamp, author and derived values (phalanx lengths used, warnings).

Literature behind the defaults and ranges: see :mod:`patients.literature` (Buchholz,
Armstrong & Goldstein 1992; AAOS; Bain et al. 2015; Kuo & Deshpande-type passive fits;
PMC7775510 spasticity prior).
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeAlias

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from patients.anthropometry import predicted_phalanx_lengths_mm
from patients.literature import (
    AAOS_ROM_DEG,
    DEFAULT_DAMPING_NMS_PER_RAD,
    HAND_LENGTH_PLAUSIBLE_MM,
    HAND_LENGTH_TYPICAL_MM,
    AshworthGrade,
    Finger,
    Joint,
    Side,
)

__all__ = [
    "CrankFrictionMeasured",
    "DeviceSettings",
    "DoubleExponentialFit",
    "ExponentialFit",
    "JointPassive",
    "JointRom",
    "PassiveStiffness",
    "PatientCreate",
    "PatientData",
    "PatientPublic",
    "PatientSummary",
    "PatientUpdate",
    "PhalanxLengths",
    "RangeOfMotion",
    "SafetyLimits",
    "describe_validation_error",
]

_CODE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,31}$")


def _fmt(value: float) -> str:
    return f"{value:g}"


def _bounded(lo: float, hi: float, unit: str) -> Any:
    """A finite float constrained to ``[lo, hi]`` whose error names value and range."""

    def check(value: float) -> float:
        if not lo <= value <= hi:
            raise PydanticCustomError(
                "out_of_range",
                "{value} {unit} is outside the allowed range {lo} to {hi} {unit}",
                {"value": _fmt(value), "lo": _fmt(lo), "hi": _fmt(hi), "unit": unit},
            )
        return value

    return Annotated[
        float,
        Field(allow_inf_nan=False, json_schema_extra={"minimum": lo, "maximum": hi}),
        AfterValidator(check),
    ]


def _check_code(value: str) -> str:
    if not _CODE_RE.fullmatch(value):
        raise PydanticCustomError(
            "clinic_code",
            "'{value}' is not a clinic code: use 1 to 32 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit (a pseudonymous code, never a name)",
            {"value": value[:40]},
        )
    return value


ClinicCode = Annotated[str, AfterValidator(_check_code)]
if TYPE_CHECKING:  # the type checker sees the float behind each bounded alias
    HandLengthMM: TypeAlias = float
    ProximalMM: TypeAlias = float
    MiddleMM: TypeAlias = float
    DistalMM: TypeAlias = float
    RomMinDeg: TypeAlias = float
    RomMaxDeg: TypeAlias = float
    AmplitudeNmm: TypeAlias = float
    StiffnessNmm: TypeAlias = float
    RatePerDeg: TypeAlias = float
    OffsetDeg: TypeAlias = float
    DampingNmsPerRad: TypeAlias = float
    FingertipForceN: TypeAlias = float
    CuffForceN: TypeAlias = float
    CrankSpeedDegS: TypeAlias = float
    CuffOffsetMM: TypeAlias = float
    CrankOffsetDeg: TypeAlias = float
    CrankViscousNmsPerRad: TypeAlias = float
    CrankCoulombNm: TypeAlias = float
else:  # pydantic sees the bounds (value and range named in the error)
    HandLengthMM = _bounded(*HAND_LENGTH_PLAUSIBLE_MM, "mm")
    ProximalMM = _bounded(15.0, 80.0, "mm")
    MiddleMM = _bounded(8.0, 50.0, "mm")
    DistalMM = _bounded(8.0, 40.0, "mm")
    RomMinDeg = _bounded(-60.0, 90.0, "deg")
    RomMaxDeg = _bounded(0.0, 130.0, "deg")
    AmplitudeNmm = _bounded(0.0, 500.0, "N·mm")
    StiffnessNmm = _bounded(0.001, 500.0, "N·mm")
    RatePerDeg = _bounded(0.001, 0.5, "1/deg")
    OffsetDeg = _bounded(-90.0, 180.0, "deg")
    DampingNmsPerRad = _bounded(0.0, 0.05, "N·m·s/rad")
    FingertipForceN = _bounded(0.5, 40.0, "N")
    CuffForceN = _bounded(0.5, 50.0, "N")
    CrankSpeedDegS = _bounded(5.0, 360.0, "deg/s")
    CuffOffsetMM = _bounded(-10.0, 10.0, "mm")
    CrankOffsetDeg = _bounded(-20.0, 20.0, "deg")
    # the identification's own bounds (twin.analysis.identify): every identified value fits
    CrankViscousNmsPerRad = _bounded(0.0, 0.5, "N·m·s/rad")
    CrankCoulombNm = _bounded(0.0, 0.5, "N·m")


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)


class PhalanxLengths(_Strict):
    """Measured phalanx lengths, mm; each one left out is predicted from hand length.

    Joint centre to joint centre (MCP–PIP, PIP–DIP); the distal one from the DIP to the
    fingertip (Buchholz et al. 1992 convention).
    """

    proximal_mm: ProximalMM | None = Field(None, description="MCP to PIP, mm (15–80)")
    middle_mm: MiddleMM | None = Field(None, description="PIP to DIP, mm (8–50)")
    distal_mm: DistalMM | None = Field(None, description="DIP to fingertip, mm (8–40)")


class DoubleExponentialFit(_Strict):
    """Measured passive moment, double-exponential form (docs/model/literature.md), deg and N·mm.

    ``τ(θ) = A·(exp(−B·(θ − E)) − 1) − C·(exp(D·(θ − F)) − 1)``; healthy index MCP
    A 1.01, B 0.05, C 3.39, D 0.05, E 70.96, F 13.68 (Kuo & Deshpande-type fit).
    """

    form: Literal["double_exponential"] = Field(description="model form tag")
    a_nmm: AmplitudeNmm = Field(description="A, extension-side amplitude, N·mm (0–500)")
    b_per_deg: RatePerDeg = Field(description="B, 1/deg (0.001–0.5)")
    c_nmm: AmplitudeNmm = Field(description="C, flexion-side amplitude, N·mm (0–500)")
    d_per_deg: RatePerDeg = Field(description="D, 1/deg (0.001–0.5)")
    e_deg: OffsetDeg = Field(description="E, degrees (−90–180)")
    f_deg: OffsetDeg = Field(description="F, degrees (−90–180)")
    damping_nms_per_rad: DampingNmsPerRad = Field(
        DEFAULT_DAMPING_NMS_PER_RAD, description="joint damping, N·m·s/rad (0–0.05)"
    )

    @model_validator(mode="after")
    def _has_stiffness(self) -> DoubleExponentialFit:
        if self.a_nmm == 0.0 and self.c_nmm == 0.0:
            raise PydanticCustomError(
                "no_stiffness", "a_nmm and c_nmm are both 0: the fit has no stiffness"
            )
        return self


class ExponentialFit(_Strict):
    """Measured passive moment, the paper's form (seed paper eq. 20), degrees and N·mm.

    Resisting torque ``τ = k·(exp(α·θ) − 1) + d·θ̇``, θ in degrees here (the twin uses
    radians: α_rad = α_deg · 180/π, k_N·m = k_N·mm / 1000).
    """

    form: Literal["exponential"] = Field(description="model form tag")
    stiffness_nmm: StiffnessNmm = Field(description="k, N·mm (0.001–500)")
    alpha_per_deg: RatePerDeg = Field(description="α, 1/deg (0.001–0.5)")
    damping_nms_per_rad: DampingNmsPerRad = Field(
        DEFAULT_DAMPING_NMS_PER_RAD, description="joint damping, N·m·s/rad (0–0.05)"
    )


JointPassive = Annotated[DoubleExponentialFit | ExponentialFit, Field(discriminator="form")]


class PassiveStiffness(_Strict):
    """Measured passive stiffness per joint; a joint left out uses the documented prior.

    The prior is the healthy fit scaled by the Modified Ashworth grade
    (:data:`patients.literature.ASHWORTH_PRIOR`).
    """

    mcp: JointPassive | None = Field(None, description="MCP fit, or null for the prior")
    pip: JointPassive | None = Field(None, description="PIP fit, or null for the prior")
    dip: JointPassive | None = Field(None, description="DIP fit, or null for the prior")


class JointRom(_Strict):
    """Measured passive range of motion of one joint, degrees of flexion."""

    min_deg: RomMinDeg = Field(
        description="most extended angle, deg (−60–90; negative = hyperextension)"
    )
    max_deg: RomMaxDeg = Field(description="most flexed angle, deg (0–130)")

    @model_validator(mode="after")
    def _ordered(self) -> JointRom:
        if self.max_deg - self.min_deg < 5.0:
            raise PydanticCustomError(
                "rom_order",
                "max_deg ({hi} deg) must exceed min_deg ({lo} deg) by at least 5 deg",
                {"lo": _fmt(self.min_deg), "hi": _fmt(self.max_deg)},
            )
        return self


class RangeOfMotion(_Strict):
    """Measured passive ROM per joint; a joint left out uses the AAOS normal range.

    AAOS: MCP 0–90°, PIP 0–100°, DIP 0–90°. The measured range bounds every plan.
    """

    mcp: JointRom | None = Field(None, description="MCP passive ROM, or null for AAOS 0–90")
    pip: JointRom | None = Field(None, description="PIP passive ROM, or null for AAOS 0–100")
    dip: JointRom | None = Field(None, description="DIP passive ROM, or null for AAOS 0–90")

    def resolved_deg(self) -> dict[Joint, tuple[float, float]]:
        """ROM used for planning, ``{joint: (min_deg, max_deg)}`` (AAOS where unmeasured)."""
        out: dict[Joint, tuple[float, float]] = {}
        for joint in ("mcp", "pip", "dip"):
            rom: JointRom | None = getattr(self, joint)
            out[joint] = AAOS_ROM_DEG[joint] if rom is None else (rom.min_deg, rom.max_deg)
        return out


class SafetyLimits(_Strict):
    """Limits every plan for this patient must respect (set by the therapist).

    Defaults are conservative planning values, not literature figures.
    """

    max_fingertip_force_n: FingertipForceN = Field(
        10.0, description="largest fingertip interaction force, N (0.5–40)"
    )
    max_cuff_force_n: CuffForceN = Field(
        15.0, description="largest force on any cuff (skin), N (0.5–50)"
    )
    max_crank_speed_deg_s: CrankSpeedDegS = Field(
        90.0, description="largest crank speed, deg/s (5–360)"
    )


class DeviceSettings(_Strict):
    """Adjustments of the finger module made when fitting it to this patient."""

    cuff_offset_mm: CuffOffsetMM = Field(
        0.0,
        description="cuff slid distally (+) or proximally (−) along the proximal phalanx "
        "from its proportional position, mm (−10–10)",
    )
    crank_reference_offset_deg: CrankOffsetDeg = Field(
        0.0, description="motor mount rotation added to the crank pitch at q = 0, deg (−20–20)"
    )


class CrankFrictionMeasured(_Strict):
    """Crank friction measured on this patient's device fit (twin paper eq. 19).

    ``τ_fric = b·θ̇ + f_c·tanh(θ̇/ε)`` at the crank (ε = 0.05 rad/s). Given, it replaces the
    device's nominal crank friction (none: the device spec has no crank friction term, only
    the URDF joint damping) in every simulation and mirror of this patient version.
    """

    viscous_nms_per_rad: CrankViscousNmsPerRad = Field(
        description="b, viscous crank friction, N·m·s/rad (0–0.5)"
    )
    coulomb_nm: CrankCoulombNm = Field(description="f_c, Coulomb crank friction, N·m (0–0.5)")
    source: str = Field(
        min_length=1,
        max_length=300,
        description="provenance, e.g. 'measured on 2026-12-08 from session 5 (week-5.csv)'",
    )
    session_record_id: int | None = Field(
        None, ge=1, description="the session record it was identified in, if any"
    )


class PatientData(_Strict):
    """One finger of one patient, as entered (the content of one stored version)."""

    code: ClinicCode = Field(description="pseudonymous clinic code (not a name), 1–32 chars")
    notes: str | None = Field(
        None, max_length=2000, description="free text, no identifying data (≤ 2000 chars)"
    )
    side: Side = Field(description="hand: left or right")
    finger: Finger = Field("index", description="index, middle, ring or little")
    hand_length_mm: HandLengthMM = Field(
        description="wrist crease to middle fingertip, mm (120–260; typical 150–230)"
    )
    phalanx_lengths: PhalanxLengths = Field(
        default_factory=PhalanxLengths, description="measured phalanx lengths, mm"
    )
    ashworth: AshworthGrade = Field(
        "0", description="Modified Ashworth grade of the finger flexors: 0, 1, 1+, 2, 3, 4"
    )
    passive: PassiveStiffness = Field(
        default_factory=PassiveStiffness, description="measured passive stiffness per joint"
    )
    rom: RangeOfMotion = Field(
        default_factory=RangeOfMotion, description="measured passive ROM per joint, deg"
    )
    limits: SafetyLimits = Field(default_factory=SafetyLimits, description="safety limits")
    device: DeviceSettings = Field(
        default_factory=DeviceSettings, description="device adjustment settings"
    )
    crank_friction: CrankFrictionMeasured | None = Field(
        None,
        description="measured crank friction (replaces the device's nominal, none), or null",
    )

    def plausibility_warnings(self) -> list[str]:
        """Plausibility warnings (accepted, but worth a second look), as sentences."""
        out: list[str] = []
        lo, hi = HAND_LENGTH_TYPICAL_MM
        if not lo <= self.hand_length_mm <= hi:
            out.append(
                f"hand length {_fmt(self.hand_length_mm)} mm is outside the typical adult "
                f"range {_fmt(lo)}–{_fmt(hi)} mm: please check the measurement"
            )
        predicted = predicted_phalanx_lengths_mm(self.hand_length_mm, self.finger)
        for name, value, expected in zip(
            ("proximal", "middle", "distal"),
            (
                self.phalanx_lengths.proximal_mm,
                self.phalanx_lengths.middle_mm,
                self.phalanx_lengths.distal_mm,
            ),
            predicted,
            strict=True,
        ):
            if value is not None and abs(value - expected) > 0.35 * expected:
                out.append(
                    f"measured {name} phalanx {_fmt(value)} mm differs by more than 35% from "
                    f"the {_fmt(round(expected, 1))} mm predicted for this hand length"
                )
        if self.ashworth == "4":
            out.append(
                "Modified Ashworth 4 (rigid): the stiffness prior does not describe a rigid "
                "joint; measure passive stiffness before planning"
            )
        if self.ashworth != "0" and any(
            getattr(self.passive, j) is None for j in ("mcp", "pip", "dip")
        ):
            out.append(
                "stiffness of unmeasured joints is a literature prior for planning "
                "(PMC7775510), not a clinical measurement"
            )
        return out


class PatientCreate(PatientData):
    """A new patient profile (all of :class:`PatientData`)."""


_NOT_NULL = ("code", "side", "finger", "hand_length_mm", "ashworth")


class PatientUpdate(_Strict):
    """A change to a stored profile: only the fields given replace the stored ones.

    ``notes: null`` clears the notes; a nested block (``rom``, ``passive`` …) given here
    replaces the stored block as a whole.
    """

    code: ClinicCode | None = None
    notes: str | None = Field(None, max_length=2000)
    side: Side | None = None
    finger: Finger | None = None
    hand_length_mm: HandLengthMM | None = None
    phalanx_lengths: PhalanxLengths | None = None
    ashworth: AshworthGrade | None = None
    passive: PassiveStiffness | None = None
    rom: RangeOfMotion | None = None
    limits: SafetyLimits | None = None
    device: DeviceSettings | None = None
    crank_friction: CrankFrictionMeasured | None = None

    @field_validator(*_NOT_NULL, mode="after")
    @classmethod
    def _no_null_required(cls, value: object) -> object:
        if value is None:
            raise PydanticCustomError("required_not_null", "this field cannot be cleared (null)")
        return value

    def apply_to(self, data: PatientData) -> PatientData:
        """Return ``data`` with this change applied (validated again as a whole)."""
        merged = data.model_dump(mode="python")
        for name in self.model_fields_set:
            value = getattr(self, name)
            merged[name] = (
                value.model_dump(mode="python") if isinstance(value, BaseModel) else value
            )
        return PatientData.model_validate(merged)


class PatientPublic(PatientData):
    """One stored version of a profile, as shown to the therapist and returned by the API."""

    model_config = ConfigDict(strict=False, extra="forbid", frozen=True)

    id: str = Field(description="patient id (UUID)")
    version: int = Field(ge=1, description="version number, 1 = as created")
    created_at: datetime = Field(description="when this version was saved (UTC)")
    changed_by: str = Field(description="who saved this version")
    change_note: str | None = Field(None, description="why it was changed")
    phalanx_lengths_used_mm: tuple[float, float, float] = Field(
        description="(proximal, middle, distal) used for the device fit, mm"
    )
    warnings: list[str] = Field(default_factory=list, description="plausibility warnings")


class PatientSummary(BaseModel):
    """One line of the patient list (latest version of each patient)."""

    model_config = ConfigDict(frozen=True)

    id: str
    code: str
    side: Side
    finger: Finger
    hand_length_mm: float
    version: int
    updated_at: datetime
    changed_by: str
    archived_at: datetime | None = None
    created_by: str | None = None


def describe_validation_error(exc: ValidationError) -> str:
    """One line per problem: ``field.path: message (got value)``.

    Args:
        exc: The pydantic error.

    Returns:
        A message for people (CLI output, logs); the API returns ``exc.errors()``.
    """
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(document)"
        got = err.get("input")
        shown = "" if isinstance(got, dict | list) or got is None else f" (got {got!r})"
        if err["type"] == "missing":
            shown = ""
        lines.append(f"{loc}: {err['msg']}{shown}")
    return "\n".join(lines)
