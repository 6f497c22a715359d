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
