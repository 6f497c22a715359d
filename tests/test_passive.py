"""Passive finger-joint torque models (paper eq. 20 and the double-exponential fits)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import DoubleExponentialPassive, ExponentialPassive, SpecError

HEALTHY_MCP = ("mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68)
HEALTHY_PIP = ("pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31)


@pytest.mark.parametrize(
    "parameters, rest_deg, stiffness",
    [(HEALTHY_MCP, 33.0, 0.045), (HEALTHY_PIP, 27.0, 0.011)],
)
def test_published_fits_give_the_published_rest_angle_and_stiffness(
    parameters, rest_deg, stiffness
):
    model = DoubleExponentialPassive.from_published(*parameters)
    rest = model.rest_angle()
    assert math.degrees(rest) == pytest.approx(rest_deg, abs=1.0)
    assert model.stiffness_at(rest) == pytest.approx(stiffness, rel=0.08)
    assert abs(float(model.elastic_torque(rest))) < 1e-12


def test_double_exponential_resists_motion_away_from_rest():
    model = DoubleExponentialPassive.from_published(*HEALTHY_MCP)
    rest = model.rest_angle()
    assert model.elastic_torque(rest + 0.3) > 0  # flexed past rest: resists flexion
    assert model.elastic_torque(rest - 0.3) < 0  # extended: pulls back into flexion
    # published units: the moment at 0° is A(e^{B E} − 1) − C(e^{−D F} − 1) N·mm
    a, b, c, d, e, f = HEALTHY_MCP[1:]
    published = a * (math.exp(b * e) - 1) - c * (math.exp(-d * f) - 1)
    assert float(model.moment(0.0)) == pytest.approx(published * 1e-3, rel=1e-12)


def test_stiffness_is_the_slope_of_the_torque():
    model = DoubleExponentialPassive.from_published(*HEALTHY_PIP, damping=0.0)
    h = 1e-6
    for angle in (0.0, 0.5, 1.2):
        slope = (model.elastic_torque(angle + h) - model.elastic_torque(angle - h)) / (2 * h)
        assert model.stiffness_at(angle) == pytest.approx(float(slope), rel=1e-6)


def test_paper_form_and_damping():
    model = ExponentialPassive("dip", stiffness=0.02, alpha=1.5, damping=4e-3)
    assert float(model.torque(0.0, 0.0)) == 0.0
    assert float(model.torque(0.4, 2.0)) == pytest.approx(0.02 * (math.exp(0.6) - 1) + 8e-3)
    assert np.allclose(
        model.torque(np.array([0.0, 0.4]), np.array([0.0, 2.0])), [0.0, model.torque(0.4, 2.0)]
    )


def test_non_finite_parameters_are_refused():
    with pytest.raises(SpecError, match="stiffness"):
        ExponentialPassive("mcp", float("inf"), 1.0)
    with pytest.raises(SpecError, match="damping"):
        DoubleExponentialPassive.from_published(*HEALTHY_MCP, damping=float("nan"))
