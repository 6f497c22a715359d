"""patients.scaling against independent checks: the usable crank interval from a sweep of
the twin, the Bain 2015 coverage by hand, the report's sentences, the cache's counters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from patients.errors import DeviceFitError, RomUnreachable
from patients.literature import FUNCTIONAL_ROM_DEG
from patients.model import PatientCreate
from patients.scaling import (
    CACHE_SIZE,
    MIN_USABLE_CRANK_DEG,
    cache_info,
    clear_cache,
    fit_patient,
    passive_torques,
)

SLACK = 0.5  # deg, the ROM tolerance of the sweep (documented in patients/scaling.py)


def _profile(**changes: object) -> PatientCreate:
    return PatientCreate.model_validate(
        {"code": "R-1", "side": "left", "hand_length_mm": 185.0, **changes}
    )


@pytest.fixture(scope="module")
def limited():
    """A patient whose measured PIP ROM (10–60°) cuts the usable crank interval."""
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
