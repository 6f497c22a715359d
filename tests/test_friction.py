"""Crank friction (paper eq. 19)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import CrankFriction, SpecError


def test_viscous_plus_smooth_coulomb():
    friction = CrankFriction(viscous=2e-3, coulomb=5e-3, epsilon=0.1)
    assert friction.torque(0.0) == 0.0
    assert friction.torque(1.0) == pytest.approx(2e-3 + 5e-3 * math.tanh(10.0))
    assert friction.torque(-1.0) == pytest.approx(-friction.torque(1.0))
    speeds = np.array([-2.0, 0.0, 2.0])
    assert np.allclose(friction.torque(speeds), [friction.torque(float(v)) for v in speeds])


@pytest.mark.parametrize("field", ["viscous", "coulomb", "epsilon"])
def test_negative_or_non_finite_coefficients_are_refused(field):
    with pytest.raises(SpecError, match=field):
        CrankFriction(**{field: -1.0})
    with pytest.raises(SpecError, match=field):
        CrankFriction(**{field: float("nan")})


def test_single_precision_speeds_are_computed_in_double_precision():
    """A float32 speed array (e.g. a recorded encoder trace) gives the float64 torque:
    b = 2e-3, f_c = 5e-3, ε = 0.25 at θ̇ = 0.125 and −0.5 rad/s (exact in float32):
    2e-3·0.125 + 5e-3·tanh(0.5) = 2.5605857863000487e-3,
    −2e-3·0.5 + 5e-3·tanh(−2) = −5.8201379003790845e-3 N·m."""
    friction = CrankFriction(viscous=2e-3, coulomb=5e-3, epsilon=0.25)
    torque = friction.torque(np.array([0.125, -0.5], dtype=np.float32))
    assert torque.dtype == np.float64
    assert torque == pytest.approx([2.5605857863000487e-3, -5.8201379003790845e-3], rel=1e-13)
    one = friction.torque(np.float32(0.125))  # a numpy float32 scalar is not a Python float
    assert one.dtype == np.float64 and float(one) == pytest.approx(2.5605857863000487e-3, rel=1e-13)
