"""patients.scaling against independent checks: the usable crank interval from a sweep of
the twin, the Bain 2015 coverage by hand, the report's sentences, the cache's counters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from patients import scaling
from patients.errors import DeviceFitError, RomUnreachable
from patients.literature import FUNCTIONAL_ROM_DEG
from patients.model import PatientCreate
from patients.scaling import (
    CACHE_SIZE,
    MIN_USABLE_CRANK_DEG,
    cache_info,
    clear_cache,
    device_geometry,
    fit_patient,
    passive_torques,
)
from patients.stiffness import resolve_passive
from twin import ClosureFailed, DoubleExponentialPassive, ExponentialPassive, Mechanism

SLACK = 0.5  # deg, the ROM tolerance of the sweep (documented in patients/scaling.py)


def _profile(**changes: object) -> PatientCreate:
    return PatientCreate.model_validate(
        {"code": "R-1", "side": "left", "hand_length_mm": 185.0, **changes}
    )


@pytest.fixture
def limited():
    """A patient whose measured PIP ROM (10–60°) cuts the usable crank interval.

    Function-scoped (one fit, 0.4 s, per test): mutation testing attributes code to the tests
    that run it, and a module-scoped fit would be charged to the first test only.
    """
    return fit_patient(_profile(rom={"pip": {"min_deg": 10.0, "max_deg": 60.0}}), cache=False)


def _inside(mech, theta_deg: float, rom: dict) -> bool:
    angles = mech.joint_angles(mech.close(math.radians(theta_deg)))
    return all(rom[j][0] - SLACK <= math.degrees(angles[j]) <= rom[j][1] + SLACK for j in rom)


def test_usable_interval_is_where_every_joint_is_inside_the_rom(limited):
    report, mech = limited.reach, limited.mechanism
    rom = {"mcp": (0.0, 90.0), "pip": (10.0, 60.0), "dip": (0.0, 90.0)}
    assert report.patient_rom_deg == rom
    lo, hi = report.usable_crank_range_deg
    assert hi - lo >= MIN_USABLE_CRANK_DEG
    for theta in np.linspace(lo, hi, 15):
        assert _inside(mech, float(theta), rom), theta
    crank_lo, crank_hi = report.crank_range_deg
    assert hi < crank_hi - 1.0  # the PIP limit really cuts the interval ...
    # ... and one sweep sample (0.5°) beyond it a joint leaves its ROM: the interval is the
    # longest run of inside samples, to the sample
    assert not _inside(mech, hi + 0.6, rom)
    if lo > crank_lo + 1.0:
        assert not _inside(mech, lo - 0.6, rom)
    # the usable joint ranges are the joint angles over that interval
    angles = np.array(
        [
            [math.degrees(mech.joint_angles(mech.close(math.radians(t)))[j]) for j in rom]
            for t in np.linspace(lo, hi, 200)
        ]
    )
    for i, joint in enumerate(rom):
        got_lo, got_hi = report.usable_joint_ranges_deg[joint]
        assert got_lo == pytest.approx(angles[:, i].min(), abs=0.5)
        assert got_hi == pytest.approx(angles[:, i].max(), abs=0.5)


def test_functional_coverage_by_hand_and_the_notes(limited):
    report = limited.reach
    notes = []
    for joint, (u_lo, u_hi) in report.usable_joint_ranges_deg.items():
        f_lo, f_hi = FUNCTIONAL_ROM_DEG[joint]
        r_lo, r_hi = report.patient_rom_deg[joint]
        t_lo, t_hi = max(f_lo, r_lo), min(f_hi, r_hi)
        expected = max(0.0, min(u_hi, t_hi) - max(u_lo, t_lo)) / (t_hi - t_lo)
        assert report.functional_coverage[joint] == pytest.approx(expected, abs=1e-12)
        assert 0.0 <= expected <= 1.0
        if expected < 0.999:
            notes.append(
                f"{joint.upper()}: the device reaches {u_lo:.0f}° to {u_hi:.0f}° of the "
                f"{t_lo:.0f}° to {t_hi:.0f}° functional range (Bain 2015) within the "
                f"patient's ROM ({expected:.0%})."
            )
    assert list(report.notes) == notes
    lo, hi = report.usable_crank_range_deg
    ranges = ", ".join(
        f"{j.upper()} {a:.0f}° to {b:.0f}°" for j, (a, b) in report.usable_joint_ranges_deg.items()
    )
    assert report.summary() == " ".join(
        [
            f"Within the patient's range of motion the device moves {ranges} "
            f"(crank {lo:.0f}° to {hi:.0f}°).",
            *notes,
        ]
    )


def test_a_rom_outside_the_functional_range_has_zero_coverage():
    fitted = fit_patient(_profile(rom={"dip": {"min_deg": 70.0, "max_deg": 90.0}}), cache=False)
    assert fitted.reach.functional_coverage["dip"] == 0.0  # Bain DIP 10–64° ∩ 70–90° = ∅


def test_rom_unreachable_message_in_full():
    with pytest.raises(RomUnreachable) as info:
        fit_patient(_profile(rom={"mcp": {"min_deg": 88.0, "max_deg": 120.0}}), cache=False)
    error = info.value
    lo, hi = error.crank_range_deg
    moves = ", ".join(
        f"{j.upper()} {a:.0f}° to {b:.0f}°" for j, (a, b) in error.joint_ranges_deg.items()
    )
    rom = ", ".join(
        f"{j.upper()} {a:.0f}° to {b:.0f}°" for j, (a, b) in error.patient_rom_deg.items()
    )
    lengths = "proximal {:.1f} mm, middle {:.1f} mm, distal {:.1f} mm".format(
        *(r * 185.0 for r in (0.265, 0.143, 0.097))
    )
    assert str(error) == (
        f"The exoskeleton fitted to this finger ({lengths}) cannot move it within the "
        f"patient's passive range of motion ({rom}): over its whole crank range ({lo:.0f}° "
        f"to {hi:.0f}°) it moves {moves}, and less than 10° of crank travel keeps every "
        "joint inside the patient's range. Re-measure the range of motion or adjust the device."
    )
    assert error.patient_rom_deg["mcp"] == (88.0, 120.0)


def test_locked_linkage_message_in_full():
    odd = _profile(phalanx_lengths={"proximal_mm": 20.0, "middle_mm": 50.0, "distal_mm": 8.0})
    with pytest.raises(DeviceFitError) as info:
        fit_patient(odd, cache=False)
    message = str(info.value)
    assert message.startswith(
        "The exoskeleton fitted to this finger (proximal 20.0 mm, middle 50.0 mm, distal 8.0 mm)"
        " locks: its linkage is singular and the motor can only turn from "
    )
    assert message.endswith(". Check the measured lengths or choose another device size.")


def test_passive_torques_follow_the_mechanism_joint_order_and_refuse_others():
    torques = passive_torques(_profile(), ("dip", "mcp"))
    assert [t.joint for t in torques] == ["dip", "mcp"]
    with pytest.raises(DeviceFitError) as info:
        passive_torques(_profile(), ("mcp", "thumb"))
    assert (
        str(info.value) == "the mechanism's human joint 'thumb' is not one of ['mcp', 'pip', 'dip']"
    )


def test_cache_counts_hits_and_misses_and_keys_unsaved_profiles_by_content():
    assert CACHE_SIZE == 64
    clear_cache()
    assert cache_info() == {"hits": 0, "misses": 0, "size": 0}
    first = fit_patient(_profile())
    assert cache_info() == {"hits": 0, "misses": 1, "size": 1}
    again = fit_patient(_profile())  # same content, another object: a hit, the same finger
    assert again is first and cache_info() == {"hits": 1, "misses": 1, "size": 1}
    other = fit_patient(_profile(hand_length_mm=190.0))
    assert other is not first and cache_info() == {"hits": 1, "misses": 2, "size": 2}
    assert first.key is None  # an unsaved profile has no stored key
    private = fit_patient(_profile(), cache=False)
    assert private is not first and cache_info()["size"] == 2
    clear_cache()
    assert cache_info() == {"hits": 0, "misses": 0, "size": 0}


# ---------------------------------------------------------------- the sweep and its grid
def test_usable_interval_ends_are_samples_of_the_half_degree_sweep(limited):
    # the sweep samples the reachable range at n = ⌊span / 0.5°⌋ + 1 equally spaced angles;
    # the usable interval runs from one sample to another
    report = limited.reach
    lo, hi = report.crank_range_deg
    n = int((hi - lo) / 0.5) + 1
    grid = np.linspace(lo, hi, n)
    for end in report.usable_crank_range_deg:
        assert np.min(np.abs(grid - end)) < 1e-9, end
    mech = limited.mechanism
    at_lo = mech.joint_angles(mech.close(math.radians(lo)))
    for joint in ("mcp", "pip", "dip"):
        assert report.joint_angles_at_ends_deg[0][joint] == pytest.approx(
            math.degrees(at_lo[joint]), abs=1e-4
        )


def test_longest_run_of_inside_samples():
    run = scaling._longest_run
    assert run(np.array([], dtype=bool)) is None
    assert run(np.array([False, False])) is None
    assert run(np.array([True])) == (0, 0)
    assert run(np.array([True, True, False, True, True, True, False])) == (3, 5)
    assert run(np.array([True, True, True, False, True])) == (0, 2)
    assert run(np.array([True, False, True, True])) == (2, 3)  # longer by one sample
    assert run(np.array([False, True, True, False, True, True])) == (1, 2)  # a tie: the first
    assert run(np.array([True, False, False, True, True, True, True, False, True])) == (3, 6)
    assert run(np.array([False, False, False, True, False, True, True])) == (5, 6)


def test_sweep_skips_angles_that_do_not_close_and_needs_two_that_do(limited):
    mech = limited.mechanism
    kept, configurations = scaling._sweep(mech, np.array([0.1, 5.0, 0.2, 0.3]))
    assert kept.tolist() == [0.1, 0.2, 0.3]  # 5 rad is beyond the reachable range
    for theta, q in zip(kept, configurations, strict=True):
        assert mech.closure_residual(q) <= 1e-10
        np.testing.assert_allclose(q, mech.close(float(theta)), atol=1e-8)
    kept, _ = scaling._sweep(mech, np.array([0.1, 0.2]))
    assert kept.tolist() == [0.1, 0.2]  # two closed samples are enough
    with pytest.raises(ClosureFailed) as info:
        scaling._sweep(mech, np.array([5.0, 6.0]))
    assert info.value.theta == 5.0
    assert math.isnan(info.value.residual)
    assert "(no closed configuration found)" in str(info.value)


# ---------------------------------------------------------------- refusals and coverage
def test_a_usable_run_shorter_than_the_minimum_is_refused():
    # MCP ≥ 84°: the device reaches 86° at the top of its crank range, so a few degrees of
    # crank keep every joint inside the ROM, fewer than the 10° needed
    with pytest.raises(RomUnreachable) as info:
        fit_patient(_profile(rom={"mcp": {"min_deg": 84.0, "max_deg": 120.0}}), cache=False)
    assert info.value.joint_ranges_deg["mcp"][1] > 84.0 - SLACK  # some samples are inside


def test_locked_linkage_names_its_crank_ends():
    odd = _profile(phalanx_lengths={"proximal_mm": 20.0, "middle_mm": 50.0, "distal_mm": 8.0})
    mech = Mechanism.from_device(device_geometry(odd))
    lo, hi = (round(math.degrees(x)) + 0 for x in mech.reachable_range())
    assert lo != hi
    with pytest.raises(DeviceFitError) as info:
        fit_patient(odd, cache=False)
    assert f"the motor can only turn from {lo}° to {hi}°, moving MCP " in str(info.value)


def test_coverage_of_every_joint_when_some_have_none():
    # MCP ROM 0–15°: Bain MCP 19–71° ∩ 0–15° = ∅ → 0; the other joints are still computed
    fitted = fit_patient(_profile(rom={"mcp": {"min_deg": 0.0, "max_deg": 15.0}}), cache=False)
    coverage = fitted.reach.functional_coverage
    assert set(coverage) == {"mcp", "pip", "dip"}
    assert coverage["mcp"] == 0.0
    for joint in ("pip", "dip"):
        f_lo, f_hi = FUNCTIONAL_ROM_DEG[joint]
        u_lo, u_hi = fitted.reach.usable_joint_ranges_deg[joint]
        expected = max(0.0, min(u_hi, f_hi) - max(u_lo, f_lo)) / (f_hi - f_lo)
        assert coverage[joint] == pytest.approx(expected, abs=1e-12)
    assert 0.0 < coverage["dip"] < 1.0
    # a ROM that touches the functional range in one point (DIP 64–90° vs Bain 10–64°)
    touching = fit_patient(_profile(rom={"dip": {"min_deg": 64.0, "max_deg": 90.0}}), cache=False)
    assert touching.reach.functional_coverage["dip"] == 0.0


def test_invalid_device_geometry_is_refused_with_the_lengths():
    # past validation (model_copy does not validate): a 5 m hand gives a 1.3 m proximal link
    huge = _profile().model_copy(update={"hand_length_mm": 5000.0})
    with pytest.raises(DeviceFitError) as info:
        device_geometry(huge)
    assert str(info.value) == (
        "The exoskeleton cannot be fitted to this finger (proximal 1325.0 mm, middle 715.0 mm, "
        f"distal 485.0 mm): the device geometry is invalid ({info.value.__cause__})."
    )
    assert "proximal_length must be in (0, 0.5) m" in str(info.value.__cause__)


# ---------------------------------------------------------------- passive models
def test_passive_models_carry_joint_names_and_damping():
    measured = {
        "mcp": {
            "form": "exponential",
            "stiffness_nmm": 2.0,
            "alpha_per_deg": 0.03,
            "damping_nms_per_rad": 0.004,
        }
    }
    exponential, pip, dip = passive_torques(_profile(passive=measured))
    assert isinstance(exponential, ExponentialPassive) and exponential.joint == "mcp"
    assert isinstance(pip, DoubleExponentialPassive) and (pip.joint, dip.joint) == ("pip", "dip")
    resolved = resolve_passive(_profile())
    q = math.radians(40.0)
    for model in (pip, dip):  # the prior's damping d: τ(q, 1) − τ(q, 0) = d [N·m·s/rad]
        damping = resolved[model.joint].fit.damping_nms_per_rad
        assert damping > 0.0
        assert float(model.torque(q, 1.0) - model.torque(q, 0.0)) == pytest.approx(damping)


def test_fitted_finger_carries_the_passive_models_and_their_sources():
    profile = _profile(ashworth="1")
    fitted = fit_patient(profile, cache=False)
    assert fitted.passive_sources == {j: r.source for j, r in resolve_passive(profile).items()}
    assert all(len(text) > 10 for text in fitted.passive_sources.values())
    expected = passive_torques(profile)
    assert [m.joint for m in fitted.passive] == ["mcp", "pip", "dip"]
    for got, want in zip(fitted.passive, expected, strict=True):
        for angle in (-0.2, 0.4, 1.1):
            assert float(got.torque(angle, 0.3)) == pytest.approx(float(want.torque(angle, 0.3)))


# ---------------------------------------------------------------- the cache
def test_cache_counts_every_hit_and_evicts_the_least_recently_used(monkeypatch):
    monkeypatch.setattr(scaling, "CACHE_SIZE", 2)
    clear_cache()
    try:
        a = fit_patient(_profile(hand_length_mm=180.0))
        b = fit_patient(_profile(hand_length_mm=181.0))
        assert fit_patient(_profile(hand_length_mm=180.0)) is a  # a is now the most recent
        assert fit_patient(_profile(hand_length_mm=180.0)) is a
        assert cache_info() == {"hits": 2, "misses": 2, "size": 2}
        c = fit_patient(_profile(hand_length_mm=182.0))  # evicts b, the least recent
        assert cache_info() == {"hits": 2, "misses": 3, "size": 2}
        assert fit_patient(_profile(hand_length_mm=180.0)) is a
        assert fit_patient(_profile(hand_length_mm=182.0)) is c
        assert fit_patient(_profile(hand_length_mm=181.0)) is not b  # rebuilt
    finally:
        clear_cache()
