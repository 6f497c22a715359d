"""Every published constant pinned to its source (issue 16 item 2).

Each literal below is copied from the cited publication, not from the code: a changed
digit in patients/literature.py, patients/stiffness.py or twin/passive.py fails here, and
the end-to-end checks fail when the code stops *using* the constant (the phalanx lengths
of a fitted finger, the prior of a Modified Ashworth grade, the ROM of a plan).
"""

from __future__ import annotations

import math

import pytest

from patients.anthropometry import phalanx_lengths_mm, predicted_phalanx_lengths_mm
from patients.literature import (
    AAOS_ROM_DEG,
    ASHWORTH_GRADES,
    ASHWORTH_PRIOR,
    BUCHHOLZ_RATIOS,
    DEFAULT_DAMPING_NMS_PER_RAD,
    FINGERS,
    FUNCTIONAL_ROM_DEG,
    HAND_LENGTH_PLAUSIBLE_MM,
    HAND_LENGTH_TYPICAL_MM,
    HEALTHY_PASSIVE,
    JOINTS,
    DoubleExponentialParams,
    double_exponential_torque_nmm,
    rest_angle_deg,
    stiffness_nm_per_rad,
)
from patients.model import PatientCreate
from patients.stiffness import prior_fit, resolve_passive
from patients.tables import SCHEMA_VERSION
from twin.passive import HEALTHY_INDEX, DoubleExponentialPassive, healthy_index_passive

#: Buchholz B, Armstrong TJ, Goldstein SA. Anthropometric data for describing the kinematics
#: of the human hand. Ergonomics 1992;35(3):261–273, Table 3: proximal, middle, distal
#: phalanx length / hand length (joint centre to joint centre, distal to the tip).
BUCHHOLZ_1992 = {
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}

#: AAOS, Joint Motion: Method of Measuring and Recording (1965; Greene & Heckman 1994),
#: normal flexion range in degrees.
AAOS_1965 = {"mcp": (0.0, 90.0), "pip": (0.0, 100.0), "dip": (0.0, 90.0)}

#: Bain GI, Polites N, Higgs BG, et al. The functional range of motion of the finger joints.
#: J Hand Surg Eur 2015;40(4):406–411: functional flexion for activities of daily living, deg.
BAIN_2015 = {"mcp": (19.0, 71.0), "pip": (23.0, 87.0), "dip": (10.0, 64.0)}

#: Healthy index-finger passive moment, Kuo & Deshpande-type double-exponential fits
#: (Kuo PH, Deshpande AD, BioRob 2012 for the MCP; the same form for the PIP) as quoted in
#: docs/model/literature.md: (A N·mm, B 1/deg, C N·mm, D 1/deg, E deg, F deg).
KUO_DESHPANDE = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
}

#: Spasticity prior, Front. Bioeng. Biotechnol. 2020 (PMC7775510): MCP stiffness factor vs
#: healthy and MCP rest angle [deg] per Modified Ashworth grade. MAS 1 is interpolated
#: (no published value); MAS 4 reuses MAS 3 and is flagged (the module docstring says so).
PMC7775510 = {
    "0": (1.0, None),
    "1": (1.5, None),
    "1+": (2.0, 35.0),
    "2": (12.0, 50.0),
    "3": (16.0, 64.0),
    "4": (16.0, 64.0),
}


def _profile(**changes) -> PatientCreate:
    return PatientCreate.model_validate(
        {"code": "C-1", "side": "right", "hand_length_mm": 190.0, **changes}
    )


# ---------------------------------------------------------------- Buchholz 1992
@pytest.mark.parametrize("finger", ["index", "middle", "ring", "little"])
def test_buchholz_ratios_are_the_published_ones(finger):
    """Buchholz, Armstrong & Goldstein 1992, Ergonomics 35:261, Table 3."""
    assert BUCHHOLZ_RATIOS[finger] == BUCHHOLZ_1992[finger]


@pytest.mark.parametrize("finger", ["index", "middle", "ring", "little"])
def test_phalanx_lengths_are_ratio_times_hand_length(finger):
    """L_i = r_i · HL (Buchholz 1992) for every finger, through the profile too."""
    expected = tuple(r * 190.0 for r in BUCHHOLZ_1992[finger])
    assert predicted_phalanx_lengths_mm(190.0, finger) == pytest.approx(expected, rel=1e-15)
    assert phalanx_lengths_mm(_profile(finger=finger)) == pytest.approx(expected, rel=1e-15)


def test_the_four_fingers_and_three_joints_are_all_covered():
    assert set(FINGERS) == set(BUCHHOLZ_1992) == set(BUCHHOLZ_RATIOS)
    assert JOINTS == ("mcp", "pip", "dip")


def test_fitted_middle_and_ring_fingers_carry_the_published_lengths():
    """End to end: the twin geometry of a fitted finger is r_i · HL in metres."""
    from patients.scaling import device_geometry

    for finger in ("middle", "ring"):
        geometry = device_geometry(_profile(finger=finger))
        r1, r2, r3 = BUCHHOLZ_1992[finger]
        assert (
            geometry.proximal_length,
            geometry.middle_length,
            geometry.distal_length,
        ) == pytest.approx((r1 * 0.19, r2 * 0.19, r3 * 0.19), rel=1e-12)


# ---------------------------------------------------------------- ROM tables
def test_aaos_normal_rom():
    """AAOS 1965: MCP 0–90°, PIP 0–100°, DIP 0–90°."""
    assert AAOS_ROM_DEG == AAOS_1965


def test_unmeasured_rom_resolves_to_aaos():
    """A profile without a measured ROM plans inside the AAOS normal range."""
    assert _profile().rom.resolved_deg() == AAOS_1965
    measured = _profile(rom={"pip": {"min_deg": 10.0, "max_deg": 80.0}}).rom.resolved_deg()
    assert measured == {**AAOS_1965, "pip": (10.0, 80.0)}


def test_bain_functional_rom():
    """Bain et al. 2015, J Hand Surg Eur 40:406: MCP 19–71°, PIP 23–87°, DIP 10–64°."""
    assert FUNCTIONAL_ROM_DEG == BAIN_2015


# ---------------------------------------------------------------- healthy passive fits
@pytest.mark.parametrize("joint", ["mcp", "pip"])
def test_healthy_passive_fits_are_the_published_ones(joint):
    """Kuo & Deshpande-type fits (docs/model/literature.md), in both packages that carry them."""
    a, b, c, d, e, f = KUO_DESHPANDE[joint]
    assert HEALTHY_PASSIVE[joint] == DoubleExponentialParams(a, b, c, d, e, f)
    assert HEALTHY_INDEX[joint] == KUO_DESHPANDE[joint]


def test_dip_assumption_is_the_documented_one():
    """No published DIP fit: PIP shape, both amplitudes halved, E and F shifted by −7°."""
    a, b, c, d, e, f = KUO_DESHPANDE["pip"]
    assert HEALTHY_PASSIVE["dip"] == DoubleExponentialParams(a / 2, b, c / 2, d, e - 7, f - 7)
    assert rest_angle_deg(HEALTHY_PASSIVE["dip"]) == pytest.approx(20.0, abs=1.0)


@pytest.mark.parametrize("joint, rest, stiffness", [("mcp", 33.0, 0.045), ("pip", 27.0, 0.011)])
def test_published_rest_angle_and_stiffness(joint, rest, stiffness):
    """Published consequences of the fits: rest ≈ 33° / 27°, k ≈ 0.045 / 0.011 N·m/rad."""
    params = HEALTHY_PASSIVE[joint]
    angle = rest_angle_deg(params)
    assert angle == pytest.approx(rest, abs=1.0)
    assert abs(double_exponential_torque_nmm(params, angle)) < 1e-9
    assert stiffness_nm_per_rad(params, angle) == pytest.approx(stiffness, rel=0.08)


def test_published_moment_at_zero_degrees_hand_computed():
    """τ(0°) = A(e^{BE} − 1) − C(e^{−DF} − 1) N·mm, with the published MCP numbers."""
    expected = 1.01 * (math.exp(0.05 * 70.96) - 1) - 3.39 * (math.exp(-0.05 * 13.68) - 1)
    assert expected == pytest.approx(35.7606, abs=1e-4)  # 1.01·33.744 + 3.39·0.4954
    assert double_exponential_torque_nmm(HEALTHY_PASSIVE["mcp"], 0.0) == pytest.approx(
        expected, rel=1e-12
    )
    twin_mcp = DoubleExponentialPassive.from_published("mcp", *KUO_DESHPANDE["mcp"])
    assert float(twin_mcp.moment(0.0)) == pytest.approx(expected * 1e-3, rel=1e-12)


def test_healthy_index_passive_is_built_from_the_published_fits():
    models = healthy_index_passive(damping=2e-3)
    assert [m.joint for m in models] == ["mcp", "pip"]
    for model in models:
        a, b, c, d, e, f = KUO_DESHPANDE[model.joint]
        amplitudes, rates = (model.A, model.C), (model.B, model.D)
        offsets = (model.E, model.F)
        assert amplitudes == pytest.approx((a * 1e-3, c * 1e-3), rel=1e-15)
        assert rates == pytest.approx((b * 180 / math.pi, d * 180 / math.pi), rel=1e-15)
        assert offsets == pytest.approx((math.radians(e), math.radians(f)), rel=1e-15)
        assert model.damping == 2e-3
    assert healthy_index_passive()[0].damping == 5e-3  # docs/model/literature.md default


# ---------------------------------------------------------------- spasticity prior
@pytest.mark.parametrize("grade", ["0", "1", "1+", "2", "3", "4"])
def test_ashworth_prior_is_the_published_one(grade):
    """PMC7775510: stiffness ≈ 2× at MAS 1+, 12–16× at MAS 2–3; rests 35/50/64°."""
    factor, rest = PMC7775510[grade]
    prior = ASHWORTH_PRIOR[grade]
    assert (prior.stiffness_factor, prior.mcp_rest_deg) == (factor, rest)
    assert tuple(PMC7775510) == ASHWORTH_GRADES


@pytest.mark.parametrize("grade", ["0", "1", "1+", "2", "3", "4"])
@pytest.mark.parametrize("joint", ["mcp", "pip", "dip"])
def test_prior_fit_applies_factor_and_rest_shift(grade, joint):
    """The prior fit is healthy × factor, every joint shifted by the MCP's rest change."""
    factor, rest = PMC7775510[grade]
    healthy = HEALTHY_PASSIVE[joint]
    fit = prior_fit(joint, grade)
    assert fit.a_nmm == pytest.approx(healthy.a_nmm * factor, rel=1e-12)
    assert fit.c_nmm == pytest.approx(healthy.c_nmm * factor, rel=1e-12)
    assert (fit.b_per_deg, fit.d_per_deg) == (healthy.b_per_deg, healthy.d_per_deg)
    shift = 0.0 if rest is None else rest - rest_angle_deg(HEALTHY_PASSIVE["mcp"])
    assert fit.e_deg == pytest.approx(healthy.e_deg + shift, abs=1e-9)
    assert fit.f_deg == pytest.approx(healthy.f_deg + shift, abs=1e-9)
    assert fit.damping_nms_per_rad == 5e-3
    if joint == "mcp" and rest is not None:
        shifted = DoubleExponentialParams(
            fit.a_nmm, fit.b_per_deg, fit.c_nmm, fit.d_per_deg, fit.e_deg, fit.f_deg
        )
        assert rest_angle_deg(shifted) == pytest.approx(rest, abs=1e-6)


def test_mas4_is_not_the_healthy_prior_and_is_flagged():
    """MAS 4 (rigid): the MAS 3 prior (16×, rest 64°), and a warning asking to measure."""
    mas4 = prior_fit("mcp", "4")
    healthy = HEALTHY_PASSIVE["mcp"]
    assert mas4.a_nmm == pytest.approx(16.0 * healthy.a_nmm, rel=1e-12)
    assert mas4 == prior_fit("mcp", "3")
    assert "measure" in ASHWORTH_PRIOR["4"].note and "rigid" in ASHWORTH_PRIOR["4"].note
    warnings = _profile(ashworth="4").plausibility_warnings()
    assert any("Ashworth 4" in w and "measure passive stiffness" in w for w in warnings)
    assert not any("Ashworth 4" in w for w in _profile(ashworth="3").plausibility_warnings())
    sources = resolve_passive(_profile(ashworth="4"))
    assert all(not r.measured and "MAS 4" in r.source for r in sources.values())


def test_prior_sources_say_prior_not_measurement():
    resolved = resolve_passive(_profile(ashworth="2"))
    for joint, entry in resolved.items():
        assert entry.source.startswith("literature prior for planning, not a measurement")
        assert "12x healthy" in entry.source
        assert ("assumed DIP fit" in entry.source) == (joint == "dip")


# ---------------------------------------------------------------- other documented figures
def test_damping_and_hand_length_ranges():
    """Damping 5e-3 N·m·s/rad (docs/model/literature.md); hand length 120–260, typical 150–230."""
    assert DEFAULT_DAMPING_NMS_PER_RAD == 5e-3
    assert HAND_LENGTH_PLAUSIBLE_MM == (120.0, 260.0)
    assert HAND_LENGTH_TYPICAL_MM == (150.0, 230.0)
    assert any("typical adult" in w for w in _profile(hand_length_mm=149.0).plausibility_warnings())
    assert not any("typical" in w for w in _profile(hand_length_mm=150.0).plausibility_warnings())


def test_stored_schema_version():
    """patient_version.schema_version: layout 1 (migration 0001)."""
    assert SCHEMA_VERSION == 1


# ---------------------------------------------------------------- the published form itself
def test_published_form_functions_hand_computed():
    """τ(θ) N·mm, −dτ/dθ in N·m/rad and the rest angle of the published form, by hand."""
    p = DoubleExponentialParams(1.0, 0.04, 2.0, 0.03, 50.0, 10.0)
    # τ(20°) = 1·(e^{−0.04·(−30)} − 1) − 2·(e^{0.03·10} − 1) = (e^{1.2} − 1) − 2 (e^{0.3} − 1)
    tau = (math.exp(1.2) - 1.0) - 2.0 * (math.exp(0.3) - 1.0)
    assert double_exponential_torque_nmm(p, 20.0) == pytest.approx(tau, rel=1e-14)
    # −dτ/dθ = A B e^{−B(θ−E)} + C D e^{D(θ−F)} [N·mm/deg] → × 1e-3 × 180/π [N·m/rad]
    slope = 0.04 * math.exp(1.2) + 2.0 * 0.03 * math.exp(0.3)
    assert stiffness_nm_per_rad(p, 20.0) == pytest.approx(slope * 1e-3 * 180 / math.pi, 1e-14)
    rest = rest_angle_deg(p)
    assert abs(double_exponential_torque_nmm(p, rest)) < 1e-9
    assert (
        double_exponential_torque_nmm(p, rest - 1e-6)
        > 0
        > double_exponential_torque_nmm(p, rest + 1e-6)
    )


def test_rest_angle_outside_the_search_interval_is_refused():
    """A moment that never changes sign in [−90°, 180°] has no rest angle: said in words."""
    message = "the passive moment has no rest angle in [-90, 180] degrees"
    never = DoubleExponentialParams(1.0, 0.05, 0.0, 0.05, 400.0, 0.0)  # τ > 0 everywhere
    faint = DoubleExponentialParams(1e-3, 1e-4, 0.0, 0.05, 400.0, 0.0)  # τ ≈ 1e-7 (400 − θ)
    below = DoubleExponentialParams(1.0, 0.05, 0.0, 0.05, -90.5, 0.0)  # rest at −90.5°
    above = DoubleExponentialParams(1.0, 0.05, 0.0, 0.05, 180.5, 0.0)  # rest at 180.5°
    for params in (never, faint, below, above):
        with pytest.raises(ValueError) as error:
            rest_angle_deg(params)
        assert str(error.value) == message
    # a rest angle exactly at the end of the interval is found
    edge = DoubleExponentialParams(1.0, 0.05, 0.0, 0.05, 180.0, 0.0)  # τ(180°) = 0
    assert rest_angle_deg(edge) == pytest.approx(180.0, abs=1e-9)


def test_scaled_multiplies_the_moment_and_shifts_the_rest():
    p = HEALTHY_PASSIVE["pip"]
    same_rest = p.scaled(3.0)
    assert (same_rest.e_deg, same_rest.f_deg) == (p.e_deg, p.f_deg)
    assert (same_rest.b_per_deg, same_rest.d_per_deg) == (p.b_per_deg, p.d_per_deg)
    for angle in (0.0, 27.0, 80.0):
        assert double_exponential_torque_nmm(same_rest, angle) == pytest.approx(
            3.0 * double_exponential_torque_nmm(p, angle), rel=1e-12
        )
    shifted = p.scaled(2.0, 10.0)
    assert double_exponential_torque_nmm(shifted, 40.0) == pytest.approx(
        2.0 * double_exponential_torque_nmm(p, 30.0), rel=1e-12
    )
    assert rest_angle_deg(shifted) == pytest.approx(rest_angle_deg(p) + 10.0, abs=1e-9)
