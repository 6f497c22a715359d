"""CAD-to-URDF: the parametric device generator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy

from twin import DeviceGeometry, Mechanism, SpecError, device_files, write_device

REPO = Path(__file__).resolve().parents[1]


def test_committed_nominal_device_is_what_the_generator_writes(tmp_path):
    write_device(DeviceGeometry.nominal(), tmp_path, "exo_finger")
    for suffix in (".urdf", ".closure.yaml"):
        committed = (REPO / "urdf" / f"exo_finger{suffix}").read_text()
        assert (tmp_path / f"exo_finger{suffix}").read_text() == committed


def test_generated_urdf_loads_in_pinocchio_and_yourdfpy(tmp_path):
    path = write_device(DeviceGeometry.nominal(), tmp_path)
    model = pin.buildModelFromUrdf(str(path))
    assert model.nq == model.nv == 7
    assert set(model.names[1:]) == {
        "mcp",
        "pip",
        "dip",
        "crank",
        "coupler1_joint",
        "link2_joint",
        "link3_joint",
    }
    robot = yourdfpy.URDF.load(str(path))
    assert len(robot.actuated_joint_names) == 7
    for frame in ("loop1_a", "loop1_b", "loop2_a", "loop2_b", "loop3_a", "loop3_b", "fingertip"):
        assert model.existFrame(frame)
        assert frame in robot.link_map


def test_straight_finger_pose_closes_exactly():
    mech = Mechanism.from_device(DeviceGeometry.nominal())
    assert mech.closure_residual(mech.neutral()) < 1e-15


def test_nominal_mobility_conditioning_and_range_of_motion(nominal_mechanism):
    mech = nominal_mechanism
    low, high = mech.reachable_range()
    assert low == pytest.approx(-0.45, abs=1e-6) and high == pytest.approx(1.85, abs=1e-6)
    mcp = []
    for theta in np.linspace(low, high, 47):
        q = mech.close(theta)
        jac = mech.constraint_jacobian(q)
        # 3 planar loops: 9 rows of rank 6, mobility nv - rank = 1
        assert np.linalg.matrix_rank(jac, tol=1e-9) == 6
        assert np.linalg.cond(jac[:, mech.dependent_indices]) < 150
        mcp.append(mech.joint_angle(q, "mcp"))
    assert math.degrees(min(mcp)) == pytest.approx(-19.3, abs=0.5)
    assert math.degrees(max(mcp)) == pytest.approx(86.1, abs=0.5)


def test_fitted_geometry_scales_the_finger_and_its_pins():
    nominal = DeviceGeometry.nominal()
    fitted = nominal.fitted(0.050, 0.030, 0.022)
    assert fitted.proximal_length == 0.050 and fitted.middle_length == 0.030
    assert fitted.cuff_pin == pytest.approx(tuple(v * 50 / 45 for v in nominal.cuff_pin))
    assert fitted.post3 == pytest.approx(tuple(v * 22 / 20 for v in nominal.post3))
    mech = Mechanism.from_device(fitted)
    assert mech.closure_residual(mech.neutral()) < 1e-15
    urdf_xml, _ = device_files(fitted)
    assert 'xyz="0.05 0 0"' in urdf_xml  # the PIP sits at the new L1


@pytest.mark.parametrize(
    "field, value",
    [("proximal_length", -0.01), ("middle_length", float("nan")), ("crank_length", 2.0)],
)
def test_absurd_geometry_is_refused(field, value):
    with pytest.raises(SpecError, match=field):
        DeviceGeometry(**{field: value})
