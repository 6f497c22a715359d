"""patients.model / literature / anthropometry / stiffness: strict validation and priors."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from patients.anthropometry import phalanx_lengths_mm, predicted_phalanx_lengths_mm
from patients.literature import (
    AAOS_ROM_DEG,
    BUCHHOLZ_RATIOS,
    HEALTHY_PASSIVE,
    DoubleExponentialParams,
    double_exponential_torque_nmm,
    rest_angle_deg,
    stiffness_nm_per_rad,
)
from patients.model import (
    PatientCreate,
    PatientData,
    PatientUpdate,
    describe_validation_error,
)
from patients.stiffness import prior_fit, resolve_passive

BASE = {"code": "P-001", "side": "left", "hand_length_mm": 185.0}


def _json(**changes: object) -> str:
    return json.dumps({**BASE, **changes})


def _errors(text: str) -> list[dict]:
    with pytest.raises(ValidationError) as info:
        PatientCreate.model_validate_json(text)
    return info.value.errors()


def _params(fit) -> DoubleExponentialParams:
    return DoubleExponentialParams(
        fit.a_nmm, fit.b_per_deg, fit.c_nmm, fit.d_per_deg, fit.e_deg, fit.f_deg
    )


def test_minimal_profile_gets_documented_defaults() -> None:
    p = PatientCreate.model_validate_json(_json())
    assert p.finger == "index" and p.ashworth == "0"
    assert (
        p.rom.resolved_deg()
        == AAOS_ROM_DEG
        == {
            "mcp": (0.0, 90.0),
            "pip": (0.0, 100.0),
            "dip": (0.0, 90.0),
        }
    )
    assert p.limits.max_fingertip_force_n == 10.0
    assert p.plausibility_warnings() == []


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hand_length_mm", False),
        ("hand_length_mm", True),
        ("hand_length_mm", "185"),
        ("hand_length_mm", None),
        ("side", 0),
        ("code", 17),
        ("ashworth", 2),
        ("finger", ["index"]),
    ],
)
def test_wrong_types_are_refused(field: str, value: object) -> None:
    errors = _errors(_json(**{field: value}))
    assert [e["loc"] for e in errors] == [(field,)] or all(e["loc"][0] == field for e in errors)


def test_json_false_is_not_a_number_anywhere() -> None:
    for text in (
        _json(limits={"max_cuff_force_n": False}),
        _json(phalanx_lengths={"proximal_mm": False}),
        _json(rom={"mcp": {"min_deg": False, "max_deg": 90}}),
    ):
        errors = _errors(text)
        assert errors[0]["type"] == "float_type", errors


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_refused_from_json(literal: str) -> None:
    text = _json().replace("185.0", literal)
    errors = _errors(text)
    assert errors[0]["loc"] == ("hand_length_mm",)
    assert errors[0]["type"] == "finite_number"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_refused_from_python(value: float) -> None:
    with pytest.raises(ValidationError) as info:
        PatientCreate.model_validate({**BASE, "limits": {"max_fingertip_force_n": value}})
    assert info.value.errors()[0]["loc"] == ("limits", "max_fingertip_force_n")


@pytest.mark.parametrize(
    ("changes", "loc", "range_text"),
    [
        ({"hand_length_mm": -185.0}, ("hand_length_mm",), "120 to 260 mm"),
        ({"hand_length_mm": 0.0}, ("hand_length_mm",), "120 to 260 mm"),
        ({"hand_length_mm": 1850.0}, ("hand_length_mm",), "120 to 260 mm"),
        ({"phalanx_lengths": {"middle_mm": -3.0}}, ("phalanx_lengths", "middle_mm"), "8 to 50"),
        ({"phalanx_lengths": {"proximal_mm": 450.0}}, ("phalanx_lengths", "proximal_mm"), "80"),
        ({"limits": {"max_crank_speed_deg_s": 5000.0}}, ("limits", "max_crank_speed_deg_s"), "360"),
        ({"device": {"cuff_offset_mm": 11.0}}, ("device", "cuff_offset_mm"), "-10 to 10 mm"),
    ],
)
def test_out_of_range_names_field_value_and_range(
    changes: dict, loc: tuple, range_text: str
) -> None:
    errors = _errors(_json(**changes))
    assert errors[0]["loc"] == loc
    assert range_text in errors[0]["msg"]
    value = next(iter(changes.values()))
    value = next(iter(value.values())) if isinstance(value, dict) else value
    assert f"{value:g}" in errors[0]["msg"]


def test_unknown_fields_are_refused_top_level_and_nested() -> None:
    assert _errors(_json(name="Jane Doe"))[0]["type"] == "extra_forbidden"
    errors = _errors(_json(limits={"max_cuff_force_n": 10, "max_torque": 1}))
    assert errors[0]["loc"] == ("limits", "max_torque")
    assert errors[0]["type"] == "extra_forbidden"


def test_clinic_code_must_be_pseudonymous_token() -> None:
    for bad in ("Jane Doe", "", "x" * 33, "-leading"):
        errors = _errors(_json(code=bad))
        assert errors[0]["loc"] == ("code",)
    assert PatientCreate.model_validate_json(_json(code="ST.2026_01-a")).code == "ST.2026_01-a"


def test_rom_must_be_ordered() -> None:
    errors = _errors(_json(rom={"pip": {"min_deg": 60, "max_deg": 20}}))
    assert errors[0]["loc"] == ("rom", "pip")
    assert "60" in errors[0]["msg"] and "20" in errors[0]["msg"]
    p = PatientCreate.model_validate_json(_json(rom={"pip": {"min_deg": 15, "max_deg": 70}}))
    assert p.rom.resolved_deg()["pip"] == (15.0, 70.0)
    assert p.rom.resolved_deg()["mcp"] == (0.0, 90.0)


def test_passive_fits_are_tagged_and_validated() -> None:
    fit = {
        "form": "double_exponential",
        "a_nmm": 2.0,
        "b_per_deg": 0.05,
        "c_nmm": 6.0,
        "d_per_deg": 0.05,
        "e_deg": 70.0,
        "f_deg": 14.0,
    }
    p = PatientCreate.model_validate_json(
        _json(
            passive={
                "mcp": fit,
                "pip": {"form": "exponential", "stiffness_nmm": 3.0, "alpha_per_deg": 0.03},
            }
        )
    )
    assert p.passive.mcp.c_nmm == 6.0 and p.passive.pip.alpha_per_deg == 0.03
    assert _errors(_json(passive={"mcp": {**fit, "form": "quadratic"}}))[0]["loc"][:2] == (
        "passive",
        "mcp",
    )
    assert _errors(_json(passive={"mcp": {**fit, "b_per_deg": False}}))
    assert _errors(_json(passive={"mcp": {**fit, "a_nmm": 0.0, "c_nmm": 0.0}}))


def test_warnings_for_atypical_but_plausible_values() -> None:
    p = PatientCreate.model_validate_json(_json(hand_length_mm=140.0))
    assert any("140 mm" in w and "150–230" in w for w in p.plausibility_warnings())
    p = PatientCreate.model_validate_json(_json(phalanx_lengths={"proximal_mm": 75.0}))
    assert any("proximal" in w for w in p.plausibility_warnings())
    p = PatientCreate.model_validate_json(_json(ashworth="2"))
    assert any("prior" in w and "not a clinical" in w for w in p.plausibility_warnings())


def test_describe_validation_error_is_one_line_per_problem() -> None:
    with pytest.raises(ValidationError) as info:
        PatientCreate.model_validate_json(_json(hand_length_mm=9000, side="up", extra=1))
    text = describe_validation_error(info.value)
    lines = text.splitlines()
    assert len(lines) == 3
    assert any(
        line.startswith("hand_length_mm:") and "9000" in line and "120 to 260" in line
        for line in lines
    )
    assert any(line.startswith("extra:") for line in lines)


def test_json_schema_carries_ranges_for_the_ui() -> None:
    schema = PatientCreate.model_json_schema()
    hl = schema["properties"]["hand_length_mm"]
    assert (hl["minimum"], hl["maximum"]) == (120.0, 260.0)
    assert "mm" in hl["description"]


def test_update_replaces_only_given_fields() -> None:
    base = PatientData.model_validate_json(_json(notes="left-handed", ashworth="1+"))
    new = PatientUpdate.model_validate({"hand_length_mm": 190.0, "notes": None}).apply_to(base)
    assert new.hand_length_mm == 190.0 and new.notes is None and new.ashworth == "1+"
    assert base.hand_length_mm == 185.0 and base.notes == "left-handed"
    for field in ("hand_length_mm", "code", "side"):
        with pytest.raises(ValidationError) as info:
            PatientUpdate.model_validate({field: None})
        assert info.value.errors()[0]["loc"] == (field,)
    with pytest.raises(ValidationError):
        PatientUpdate.model_validate_json('{"hand_length_mm": false}')
    with pytest.raises(ValidationError):
        PatientUpdate.model_validate({"colour": "red"})


@pytest.mark.parametrize("finger", list(BUCHHOLZ_RATIOS))
def test_phalanx_lengths_follow_buchholz_unless_measured(finger: str) -> None:
    r1, r2, r3 = BUCHHOLZ_RATIOS[finger]
    assert predicted_phalanx_lengths_mm(200.0, finger) == pytest.approx(
        (200 * r1, 200 * r2, 200 * r3)
    )
    p = PatientCreate.model_validate_json(
        _json(finger=finger, hand_length_mm=200.0, phalanx_lengths={"middle_mm": 30.0})
    )
    assert phalanx_lengths_mm(p) == pytest.approx((200 * r1, 30.0, 200 * r3))


def test_buchholz_index_ratios_are_the_published_ones() -> None:
    assert BUCHHOLZ_RATIOS["index"] == (0.265, 0.143, 0.097)
    assert BUCHHOLZ_RATIOS["little"] == (0.206, 0.117, 0.093)


def test_healthy_passive_fits_match_published_rest_and_stiffness() -> None:
    mcp, pip, dip = (HEALTHY_PASSIVE[j] for j in ("mcp", "pip", "dip"))
    assert rest_angle_deg(mcp) == pytest.approx(33.0, abs=0.5)
    assert rest_angle_deg(pip) == pytest.approx(27.0, abs=0.5)
    assert stiffness_nm_per_rad(mcp, rest_angle_deg(mcp)) == pytest.approx(0.045, rel=0.02)
    assert stiffness_nm_per_rad(pip, rest_angle_deg(pip)) == pytest.approx(0.011, rel=0.03)
    # documented DIP assumption: rest ≈ 20°, about half the PIP stiffness
    assert rest_angle_deg(dip) == pytest.approx(20.0, abs=0.5)
    ratio = stiffness_nm_per_rad(dip, rest_angle_deg(dip)) / stiffness_nm_per_rad(
        pip, rest_angle_deg(pip)
    )
    assert ratio == pytest.approx(0.5, rel=1e-6)
    # the published form: torque is zero at rest and changes sign across it
    r = rest_angle_deg(mcp)
    assert (
        double_exponential_torque_nmm(mcp, r - 10) > 0 > double_exponential_torque_nmm(mcp, r + 10)
    )


@pytest.mark.parametrize(
    ("grade", "factor", "mcp_rest"),
    [("0", 1.0, 33.27), ("1", 1.5, 33.27), ("1+", 2.0, 35.0), ("2", 12.0, 50.0), ("3", 16.0, 64.0)],
)
def test_ashworth_prior_scales_stiffness_and_shifts_rest(
    grade: str, factor: float, mcp_rest: float
) -> None:
    healthy = HEALTHY_PASSIVE["mcp"]
    k0 = stiffness_nm_per_rad(healthy, rest_angle_deg(healthy))
    prior = _params(prior_fit("mcp", grade))
    rest = rest_angle_deg(prior)
    assert rest == pytest.approx(mcp_rest, abs=0.05)
    assert stiffness_nm_per_rad(prior, rest) == pytest.approx(factor * k0, rel=1e-6)
    # PIP and DIP rest angles move by the same number of degrees as the MCP's
    shift = rest - rest_angle_deg(healthy)
    for joint in ("pip", "dip"):
        p = _params(prior_fit(joint, grade))
        assert rest_angle_deg(p) - rest_angle_deg(HEALTHY_PASSIVE[joint]) == pytest.approx(
            shift, abs=1e-6
        )


def test_measured_fit_overrides_prior_per_joint() -> None:
    fit = {
        "form": "exponential",
        "stiffness_nmm": 4.0,
        "alpha_per_deg": 0.04,
        "damping_nms_per_rad": 0.002,
    }
    p = PatientCreate.model_validate_json(_json(ashworth="2", passive={"pip": fit}))
    resolved = resolve_passive(p)
    assert resolved["pip"].measured and resolved["pip"].fit.stiffness_nmm == 4.0
    assert not resolved["mcp"].measured and "MAS 2" in resolved["mcp"].source
    assert "not a measurement" in resolved["dip"].source
