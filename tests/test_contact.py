"""Fingertip contact models."""

from __future__ import annotations

import numpy as np
import pytest

from twin import ElasticObject, FreeMotion, IsometricHold, ReducedDynamics, SpecError


def test_elastic_object_depth_and_normal():
    obj = ElasticObject(center=(0.1, 0.0), radius=0.02, stiffness=1000.0, damping=0.0)
    depth, gradient = obj.penetration(np.array([0.085, 0.0, 0.0]))
    assert float(depth) == pytest.approx(0.005)
    assert np.allclose(gradient, [1.0, 0.0, 0.0])  # the fingertip pushes the object away (+x)
    assert float(obj.force_magnitude(depth, 0.0)) == pytest.approx(5.0)
    assert float(obj.force_magnitude(-0.001, -1.0)) == 0.0
    # damping can reduce, never reverse, the force (no sticking)
    damped = ElasticObject(center=(0.1, 0.0), radius=0.02, stiffness=1000.0, damping=1.0)
    assert float(damped.force_magnitude(0.001, -10.0)) == 0.0
    assert float(damped.force_magnitude(0.001, 1.0)) == pytest.approx(2.0)


def test_touching_at_puts_the_surface_at_the_fingertip(nominal_mechanism):
    obj = ElasticObject.touching_at(nominal_mechanism, 1.0, radius=0.015, stiffness=2000.0)
    q = nominal_mechanism.close(1.0)
    tip = nominal_mechanism.frame_position(q, "fingertip")
    depth, _ = obj.penetration(tip)
    assert abs(float(depth)) < 1e-12


def test_isometric_hold_locks_the_finger_at_its_angle(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, contact=IsometricHold(0.8))
    from twin import RampHoldRelease, simulate

    run = simulate(dyn.tabulate(), RampHoldRelease(0.3, 0.3, 0.5, 0.2), duration=1.0)
    hold = run.time > 0.5
    assert abs(run.crank_angle.max() - 0.8) <= 1e-9  # rigid: never past the hold pose
    assert run.locked[hold & (run.time < 0.8)].all()
    assert np.all(run.crank_velocity[run.locked] == 0.0)
    assert run.fingertip_force_norm[hold & (run.time < 0.8)].min() > 1.0
    assert run.impact_loss > 0.0  # the plastic impact on arrival


def test_free_motion_never_touches():
    depth, gradient = FreeMotion().penetration(np.zeros((4, 3)))
    assert np.all(depth < 0) and not gradient.any()


def test_bad_contact_parameters_are_refused():
    with pytest.raises(SpecError, match="radius"):
        ElasticObject(radius=0.0)
    with pytest.raises(SpecError, match="finite"):
        IsometricHold(float("nan"))
    with pytest.raises(SpecError, match="bound"):
        IsometricHold(0.5).penetration(np.zeros(3))


def test_only_a_rigid_stop_has_a_crank_angle_gap(nominal_mechanism):
    hold = IsometricHold(0.8).bind(nominal_mechanism)
    assert hold.crank_depth(0.8) == 0.0 and hold.crank_depth(0.9) > 0.0
    for penalty in (ElasticObject(), FreeMotion()):
        assert not penalty.rigid and np.isnan(penalty.crank_angle)
        with pytest.raises(SpecError) as info:
            penalty.crank_depth(0.8)
        assert str(info.value) == (
            f"{type(penalty).__name__} is a penalty contact (rigid = False): only a rigid "
            "stop such as IsometricHold has a crank-angle gap"
        )


def test_single_precision_positions_give_the_double_precision_penetration():
    """Float32 fingertip positions (…, 3) are computed in float64. Cylinder axis at
    (x, z) = (0.65, −0.05), radius 0.1 m; the tip (1.25, 0, 0.75) (exact in float32) is
    (0.6, 0.8) from the axis, 1 m: δ = 0.1 − 1 = −0.9 m, inward normal (−0.6, 0, −0.8)
    (a float32 subtraction would be off by ~1e-8 relative)."""
    cylinder = ElasticObject(center=(0.65, -0.05), radius=0.1)
    depth, normal = cylinder.penetration(np.array([[1.25, 0.0, 0.75]], dtype=np.float32))
    assert depth.dtype == np.float64 and normal.dtype == np.float64
    assert depth == pytest.approx([-0.9], rel=1e-12)
    assert normal == pytest.approx(np.array([[-0.6, 0.0, -0.8]]), rel=1e-12)


def test_the_crank_depth_of_a_hold_is_the_angle_past_it_times_the_reach():
    """(θ − θ_hold)·|J_ce B|: θ_hold = 1 rad, reach 0.05 m/rad, θ = 1.2 rad → 0.01 m; a
    float32 θ = 1.25 rad (exact) → 0.0125 m in float64. Unbound, it is refused in words."""
    hold = IsometricHold(1.0, point=(0.0, 0.0, 0.0), normal=(1.0, 0.0, 0.0), reach=0.05)
    assert hold.crank_depth(1.2) == pytest.approx(0.2 * 0.05, rel=1e-12)
    assert hold.crank_depth(np.array([0.8, 1.0])) == pytest.approx([-0.01, 0.0], abs=1e-15)
    single = hold.crank_depth(np.float32(1.25))
    assert single.dtype == np.float64 and float(single) == pytest.approx(0.0125, rel=1e-12)
    with pytest.raises(SpecError) as info:
        IsometricHold(1.0).crank_depth(1.2)
    assert str(info.value) == (
        "IsometricHold must be bound to a mechanism (ReducedDynamics does it)"
    )


def test_single_precision_depths_give_the_double_precision_force():
    """F = k δ + c δ̇ for δ > 0, else 0, in float64 for float32 inputs: k = 2000.3 N/m,
    c = 0.3 N·s/m, δ = 2⁻¹⁰ m, δ̇ = 0.125 m/s (both exact in float32) → k·2⁻¹⁰ + 0.0375 N;
    δ = −2⁻¹⁰ m → 0."""
    contact = ElasticObject(stiffness=2000.3, damping=0.3)
    depth = np.array([2.0**-10, -(2.0**-10)], dtype=np.float32)
    rate = np.array([0.125, 0.125], dtype=np.float32)
    force = contact.force_magnitude(depth, rate)
    assert force.dtype == np.float64
    assert force == pytest.approx([2000.3 * 2.0**-10 + 0.3 * 0.125, 0.0], rel=1e-12)
