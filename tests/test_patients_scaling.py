"""patients.scaling: anthropometry → fitted twin mechanism, passive models, reach, cache.

Real Pinocchio through :mod:`twin`; no mocks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from app.core.db import make_engine, run_migrations
from patients.errors import DeviceFitError, RomUnreachable
from patients.literature import BUCHHOLZ_RATIOS, HEALTHY_PASSIVE, rest_angle_deg
from patients.model import PatientCreate, PatientUpdate
from patients.scaling import (
    cache_info,
    clear_cache,
    device_geometry,
    fit_patient,
    passive_torques,
)
from patients.store import create_patient, update_patient
from twin import DoubleExponentialPassive, ExponentialPassive

CLOSED = 1e-10  # m, the twin's acceptance threshold on the loop gap


def _profile(hand_length_mm: float, **changes: object) -> PatientCreate:
    return PatientCreate.model_validate(
        {"code": "S-1", "side": "left", "hand_length_mm": hand_length_mm, **changes}
    )


def _sweep(mech, thetas: np.ndarray) -> list[np.ndarray]:
    # no warm start: each closure starts from the twin's assembly-branch table
    return [mech.close(float(theta)) for theta in thetas]


def test_165_and_210_mm_hands_give_different_valid_closed_mechanisms() -> None:
    small = fit_patient(_profile(165.0), cache=False)
    large = fit_patient(_profile(210.0), cache=False)
    r1, r2, r3 = BUCHHOLZ_RATIOS["index"]
    for fitted, hl in ((small, 165.0), (large, 210.0)):
        # link lengths are the ratios' predictions (mm in, metres in the twin)
        assert fitted.phalanx_lengths_mm == pytest.approx((r1 * hl, r2 * hl, r3 * hl), rel=1e-12)
        g = fitted.geometry
        assert (g.proximal_length, g.middle_length, g.distal_length) == pytest.approx(
            (r1 * hl / 1000, r2 * hl / 1000, r3 * hl / 1000), rel=1e-12
        )
        # ... and the URDF the mechanism was built from carries them
        assert f"{r1 * hl / 1000:.6g}"[:6] in fitted.mechanism.urdf_xml
        lo, hi = fitted.mechanism.reachable_range()
        thetas = np.linspace(lo, hi, 40)
        for q in _sweep(fitted.mechanism, thetas):
            assert fitted.mechanism.closure_residual(q) <= CLOSED
        # the straight finger (device fitted at q = 0) closes at θ = 0
        q0 = fitted.mechanism.close(0.0)
        assert max(abs(a) for a in fitted.mechanism.joint_angles(q0).values()) < 1e-6
    assert small.geometry != large.geometry
    assert large.geometry.crank_length / small.geometry.crank_length == pytest.approx(210 / 165)
    # Same finger ratios → geometrically similar linkages: the same joint angles at the same
    # crank angle (so the same ROM), fingertip positions scaled by exactly 210/165.
    lo = max(small.mechanism.reachable_range()[0], large.mechanism.reachable_range()[0])
    hi = min(small.mechanism.reachable_range()[1], large.mechanism.reachable_range()[1])
    assert small.mechanism.reachable_range() == pytest.approx(
        large.mechanism.reachable_range(), abs=1e-5
    )
    thetas = np.linspace(lo + 0.02, hi - 0.02, 25)
    tip = small.mechanism.contact_frame
    for qs, ql in zip(
        _sweep(small.mechanism, thetas), _sweep(large.mechanism, thetas), strict=True
    ):
        a_s, a_l = small.mechanism.joint_angles(qs), large.mechanism.joint_angles(ql)
        for joint in ("mcp", "pip", "dip"):
            assert a_s[joint] == pytest.approx(a_l[joint], abs=1e-7)
        p_s = small.mechanism.frame_position(qs, tip)
        p_l = large.mechanism.frame_position(ql, tip)
        np.testing.assert_allclose(p_l, p_s * 210 / 165, atol=1e-9)
        assert np.linalg.norm(p_l - p_s) > 1e-3  # different mechanisms, 165 vs 210 mm
    # the reported ROM: both reach the documented nominal ranges, within the AAOS ROM
    for fitted in (small, large):
        reach = fitted.reach
        print(f"{fitted.phalanx_lengths_mm} mm: {reach.summary()}")
        print(f"  full sweep {reach.joint_ranges_deg}, crank {reach.crank_range_deg}")
        assert reach.usable_joint_ranges_deg["mcp"][1] > 80.0
        assert reach.usable_joint_ranges_deg["pip"][1] > 85.0
        assert reach.usable_joint_ranges_deg["dip"][1] > 45.0
        for joint, (lo_deg, hi_deg) in reach.usable_joint_ranges_deg.items():
            rom = reach.patient_rom_deg[joint]
            assert rom[0] - 0.5 <= lo_deg <= hi_deg <= rom[1] + 0.5
        assert reach.usable_crank_range_deg[0] == pytest.approx(0.0, abs=1.0)
    for joint in ("mcp", "pip", "dip"):  # same ROM for both hands (similar linkages)
        assert small.reach.usable_joint_ranges_deg[joint] == pytest.approx(
            large.reach.usable_joint_ranges_deg[joint], abs=1e-6
        )


def test_reach_report_ends_are_the_twin_joint_angles_at_the_range_ends() -> None:
    fitted = fit_patient(_profile(185.0), cache=False)
    mech = fitted.mechanism
    lo, hi = mech.reachable_range()
    assert fitted.reach.crank_range_deg == pytest.approx((math.degrees(lo), math.degrees(hi)))
    at_hi = mech.joint_angles(mech.close(hi))
    for joint in ("mcp", "pip", "dip"):
        assert fitted.reach.joint_angles_at_ends_deg[1][joint] == pytest.approx(
            math.degrees(at_hi[joint]), abs=1e-4
        )
        lo_deg, hi_deg = fitted.reach.joint_ranges_deg[joint]
        # the sweep's warm-started closure and this fresh one agree to round-off (1 ulp here)
        assert lo_deg - 1e-9 <= math.degrees(at_hi[joint]) <= hi_deg + 1e-9


def test_measured_lengths_override_the_ratios() -> None:
    fitted = fit_patient(_profile(185.0, phalanx_lengths={"proximal_mm": 47.0}), cache=False)
    assert fitted.phalanx_lengths_mm == pytest.approx((47.0, 0.143 * 185, 0.097 * 185))
    assert fitted.geometry.proximal_length == pytest.approx(0.047)


def test_device_adjustments_change_the_geometry() -> None:
    base = device_geometry(_profile(185.0))
    moved = device_geometry(_profile(185.0, device={"cuff_offset_mm": 4.0}))
    assert moved.cuff_pin[0] - base.cuff_pin[0] == pytest.approx(0.004)
    assert moved.cuff_pin[1] == base.cuff_pin[1]
    turned = device_geometry(_profile(185.0, device={"crank_reference_offset_deg": -5.0}))
    assert turned.crank_reference_angle - base.crank_reference_angle == pytest.approx(
        math.radians(-5.0)
    )
    assert fit_patient(_profile(185.0, device={"cuff_offset_mm": 4.0}), cache=False).reach


def test_passive_models_are_twin_objects_in_si() -> None:
    torques = passive_torques(_profile(185.0))
    assert [t.joint for t in torques] == ["mcp", "pip", "dip"]
    mcp = torques[0]
    assert isinstance(mcp, DoubleExponentialPassive)
    assert math.degrees(mcp.rest_angle()) == pytest.approx(
        rest_angle_deg(HEALTHY_PASSIVE["mcp"]), abs=1e-3
    )
    assert mcp.stiffness_at(mcp.rest_angle()) == pytest.approx(0.045, rel=0.02)
    spastic = passive_torques(_profile(185.0, ashworth="2"))[0]
    assert math.degrees(spastic.rest_angle()) == pytest.approx(50.0, abs=0.05)
    assert spastic.stiffness_at(spastic.rest_angle()) == pytest.approx(
        12 * mcp.stiffness_at(mcp.rest_angle()), rel=1e-6
    )
    measured = passive_torques(
        _profile(
            185.0,
            passive={
                "dip": {
                    "form": "exponential",
                    "stiffness_nmm": 2.0,
                    "alpha_per_deg": 0.03,
                    "damping_nms_per_rad": 0.004,
                }
            },
        )
    )[2]
    assert isinstance(measured, ExponentialPassive)
    q = math.radians(30.0)
    # τ = k (e^{α θ} − 1) with θ in degrees, k in N·mm → N·m
    assert float(measured.torque(q, 0.0)) == pytest.approx(2.0e-3 * (math.exp(0.9) - 1.0))
    assert float(measured.torque(q, 1.0) - measured.torque(q, 0.0)) == pytest.approx(0.004)


def test_cache_is_per_stored_patient_version(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'cache.db'}"
    run_migrations(url)
    engine = make_engine(url)
    clear_cache()
    try:
        v1 = create_patient(engine, _profile(185.0), changed_by="t")
        first = fit_patient(v1)
        assert fit_patient(v1) is first and first.key == (v1.id, 1)
        assert fit_patient(v1, cache=False).key == (v1.id, 1)  # a private copy, keyed
        assert cache_info()["hits"] == 1 and cache_info()["misses"] == 1
        v2 = update_patient(
            engine, v1.id, PatientUpdate(hand_length_mm=200.0), expected_version=1, changed_by="t"
        )
        second = fit_patient(v2)
        assert second is not first and second.key == (v1.id, 2)
        assert second.geometry.proximal_length == pytest.approx(0.265 * 0.200)
        assert fit_patient(v1) is first  # the old version is still cached, unchanged
    finally:
        engine.dispose()
        clear_cache()


def test_unreachable_rom_is_explained_in_degrees() -> None:
    # a fixed flexion contracture: the MCP cannot extend below 88° but the device only
    # reaches about 86°
    with pytest.raises(RomUnreachable) as info:
        fit_patient(_profile(185.0, rom={"mcp": {"min_deg": 88.0, "max_deg": 120.0}}), cache=False)
    error = info.value
    message = str(error)
    assert "MCP 88° to 120°" in message  # the patient's range
    assert "crank range" in message and "°" in message
    assert error.joint_ranges_deg["mcp"][1] < 88.0
    lo, hi = error.crank_range_deg
    assert hi - lo > 90.0


def test_linkage_that_locks_is_refused_with_reachable_ranges() -> None:
    # a long middle phalanx on a short proximal one: the fitted linkage hardly moves
    odd = _profile(
        185.0, phalanx_lengths={"proximal_mm": 20.0, "middle_mm": 50.0, "distal_mm": 8.0}
    )
    with pytest.raises(DeviceFitError) as info:
        fit_patient(odd, cache=False)
    assert not isinstance(info.value, RomUnreachable)
    message = str(info.value)
    assert "proximal 20.0 mm, middle 50.0 mm, distal 8.0 mm" in message
    assert "locks" in message and "can only turn from" in message and "MCP" in message


def test_finger_the_device_cannot_flex_inside_the_rom_is_refused() -> None:
    # long middle and distal phalanges on a short proximal one: the crank moves, but only
    # into hyperextension, never inside the patient's ROM
    odd = _profile(
        185.0, phalanx_lengths={"proximal_mm": 20.0, "middle_mm": 50.0, "distal_mm": 40.0}
    )
    with pytest.raises(RomUnreachable) as info:
        fit_patient(odd, cache=False)
    message = str(info.value)
    assert "proximal 20.0 mm, middle 50.0 mm, distal 40.0 mm" in message
    assert "MCP 0° to 90°" in message  # the patient's (AAOS default) range
    assert info.value.crank_range_deg[1] - info.value.crank_range_deg[0] >= 10.0
