"""Loop closure, motion direction and its exact derivative."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from twin import ClosureFailed, Mechanism

# four-bar of tests/urdf/fourbar.urdf
CRANK, COUPLER, ROCKER, GROUND = 0.02, 0.07, 0.05, 0.06


def freudenstein_rocker_angle(crank_angle: float) -> float:
    """Absolute rocker angle θ4(θ2) from K1 cos θ4 − K2 cos θ2 + K3 = cos(θ2 − θ4)."""
    a, b, c, d = CRANK, COUPLER, ROCKER, GROUND
    k1, k2, k3 = d / a, d / c, (a * a - b * b + c * c + d * d) / (2 * a * c)
    big_a = k1 - math.cos(crank_angle)
    big_b = -math.sin(crank_angle)
    big_c = k2 * math.cos(crank_angle) - k3
    t = (-big_b + math.sqrt(big_a**2 + big_b**2 - big_c**2)) / (-(big_a + big_c))
    return 2.0 * math.atan(t)


def test_fourbar_matches_freudenstein_over_a_full_crank_turn(fourbar: Mechanism):
    rocker_offset = fourbar.model.jointPlacements[fourbar.model.getJointId("rocker")]
    rocker_offset = pin.rpy.matrixToRpy(rocker_offset.rotation)[2]
    worst = 0.0
    q = None
    for theta in np.linspace(0.0, 2.0 * math.pi, 721):
        q = fourbar.close(theta, q)
        assert fourbar.closure_residual(q) <= 1e-10
        rocker = rocker_offset + fourbar.joint_angle(q, "rocker")
        expected = freudenstein_rocker_angle(theta)
        worst = max(worst, abs(math.remainder(rocker - expected, 2 * math.pi)))
        # the coupler closes the loop: its far end is one coupler length from the crank pin
        tip = fourbar.frame_position(q, "tip_a")
        crank_pin = CRANK * np.array([math.cos(theta), math.sin(theta), 0.0])
        assert np.linalg.norm(tip - crank_pin) == pytest.approx(COUPLER, abs=1e-12)
    assert worst <= 1e-9


def test_close_without_guess_stays_on_the_reference_branch(nominal_mechanism):
    mech = nominal_mechanism
    low, high = mech.reachable_range()
    thetas = np.linspace(low, high, 200)
    continued = mech.sample(thetas)
    for theta, q_expected in zip(thetas[::7], continued[::7], strict=True):
        q = mech.close(theta)
        assert mech.closure_residual(q) <= 1e-10
        assert np.abs(q - q_expected).max() < 1e-8


def test_outside_the_reachable_range_fails_with_the_range(nominal_mechanism):
    with pytest.raises(ClosureFailed) as error:
        nominal_mechanism.close(2.4)
    failure = error.value
    assert failure.theta == 2.4
    assert failure.reachable == pytest.approx((-0.45, 1.85), abs=1e-6)
    assert "2.4 rad" in str(failure) and "[-0.4500, 1.8500] rad" in str(failure)


def test_a_non_finite_angle_is_refused(nominal_mechanism):
    with pytest.raises(ClosureFailed, match="not finite"):
        nominal_mechanism.close(float("nan"))


def test_motion_direction_is_the_null_space_and_dq_dtheta(nominal_mechanism):
    mech = nominal_mechanism
    h = 1e-6
    for theta in (-0.3, 0.2, 0.9, 1.6):
        q = mech.close(theta)
        B = mech.motion_direction(q)
        assert B[mech.independent_index] == 1.0
        assert np.abs(mech.constraint_jacobian(q) @ B).max() < 1e-12
        q_plus, q_minus = mech.close(theta + h, q), mech.close(theta - h, q)
        assert np.abs((q_plus - q_minus) / (2 * h) - B).max() < 1e-7


def test_exact_motion_direction_derivative_matches_central_differences(nominal_mechanism):
    mech = nominal_mechanism
    h = 1e-5
    for theta in (-0.3, 0.4, 1.2, 1.8):
        q = mech.close(theta)
        B = mech.motion_direction(q)
        dB = mech.motion_direction_derivative(q, B)
        B_plus = mech.motion_direction(mech.close(theta + h, q))
        B_minus = mech.motion_direction(mech.close(theta - h, q))
        assert np.abs((B_plus - B_minus) / (2 * h) - dB).max() < 1e-7 * max(1.0, np.abs(dB).max())


def test_jacobian_time_variation_is_the_derivative_of_a_along_v(nominal_mechanism):
    mech = nominal_mechanism
    rng = np.random.default_rng(3)
    q = mech.close(0.7)
    v = rng.normal(size=mech.nv)
    h = 1e-6
    numeric = (
        mech.constraint_jacobian(pin.integrate(mech.model, q, h * v))
        - mech.constraint_jacobian(pin.integrate(mech.model, q, -h * v))
    ) / (2 * h)
    assert np.abs(mech.constraint_jacobian_time_variation(q, v) - numeric).max() < 1e-8


def test_constraint_jacobian_is_the_derivative_of_phi(fourbar):
    q = fourbar.close(1.0)
    rng = np.random.default_rng(1)
    v = rng.normal(size=fourbar.nv)
    h = 1e-7
    numeric = (
        fourbar.constraint(pin.integrate(fourbar.model, q, h * v))
        - fourbar.constraint(pin.integrate(fourbar.model, q, -h * v))
    ) / (2 * h)
    assert np.abs(fourbar.constraint_jacobian(q) @ v - numeric).max() < 1e-9


def test_paper_trf_closure_agrees_at_its_own_tolerance(nominal_mechanism):
    mech = nominal_mechanism
    q_newton = mech.close(0.8)
    q_trf = mech.close(0.8, mech.close(0.79), method="trf")
    assert mech.closure_residual(q_trf) <= 1e-5
    assert np.abs(q_trf - q_newton).max() < 1e-3
    with pytest.raises(ValueError, match="methods"):
        mech.close(0.8, method="bfgs")


def test_joint_angles_are_named(nominal_mechanism):
    angles = nominal_mechanism.joint_angles(nominal_mechanism.close(1.0))
    assert list(angles) == nominal_mechanism.joint_names
    assert 0.5 < angles["mcp"] < 1.2 and angles["crank"] == 1.0


def test_warm_start_from_the_range_end_stays_on_the_branch():
    from twin import DeviceGeometry

    # a small hand whose range ends near a dead point of the linkage (cond(A_red) → ∞)
    small = DeviceGeometry.nominal().fitted(0.265 * 0.165, 0.143 * 0.165, 0.097 * 0.165)
    mech = Mechanism.from_device(small)
    low, high = mech.reachable_range()
    assert low > -0.45  # the dead point ends the range before the crank stop
    q_end = mech.close(low)
    assert np.linalg.cond(mech.constraint_jacobian(q_end)[:, mech.dependent_indices]) <= 500
    for target in (low + 0.057, 0.3, high):
        q = mech.close(target, q_end)
        assert np.abs(q - mech.close(target)).max() < 1e-9
