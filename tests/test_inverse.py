"""Inverse plans, simulated forward with ``simulate``, reach the target within every limit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    ReducedDynamics,
    SpecError,
    simulate,
)
from twin.analysis.inverse import Infeasible, PlanLimits, Target, plan_inverse, rest_crank_angle

R = math.radians
ROM = {"mcp": (0.0, R(90)), "pip": (0.0, R(100)), "dip": (0.0, R(90))}
LIMITS = PlanLimits(10.0, 15.0, R(90), ROM)


def _passive():
    return [
        DoubleExponentialPassive.from_published("mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68, 5e-3),
        DoubleExponentialPassive.from_published(
            "pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31, 5e-3
        ),
        DoubleExponentialPassive.from_published("dip", 0.35, 0.05, 1.17, 0.05, 29.3, 16.31, 5e-3),
    ]


@pytest.fixture(scope="module")
def free_table(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism, friction=CrankFriction(1e-3, 3e-3, 0.05), passive=_passive()
    )
    return dyn.tabulate((-0.44, 1.84))


@pytest.fixture(scope="module")
def object_table(nominal_mechanism):
    contact = ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 2500.0, 2.0)
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 3e-3, 0.05),
        passive=_passive(),
        contact=contact,
    )
    return dyn.tabulate((-0.44, 1.84))


def _forward(table, plan):
    """The plan run independently of the planner (fresh ``simulate`` call)."""
    return simulate(table, plan.profile, plan.profile.duration, 1e-3, theta0=plan.theta0)


def _respects(run, limits: PlanLimits) -> None:
    assert run.termination is None
    assert run.fingertip_force_norm.max() <= limits.max_fingertip_force
    assert run.cuff_force_norms.max() <= limits.max_cuff_force
    assert np.abs(run.crank_velocity).max() <= limits.max_crank_speed
    for joint, (low, high) in limits.rom.items():
        angles = run.joint_angles[joint]
        assert low - R(0.5) <= angles.min() and angles.max() <= high + R(0.5), joint


@pytest.mark.parametrize(
    ("joint", "angle_deg"), [("mcp", 55.0), ("pip", 80.0), ("mcp", 15.0), ("dip", 45.0)]
)
def test_joint_target_is_reached_within_every_limit(free_table, joint, angle_deg):
    target = Target.joint_angle(joint, R(angle_deg))
    plan = plan_inverse(free_table, target, LIMITS)
    run = _forward(free_table, plan)
    angles = run.joint_angles[joint]
    reached = angles.max() if angle_deg > 40 else angles.min()  # the rest pose is ~40° MCP
    assert abs(reached - target.value) <= target.tolerance
    assert plan.achieved == pytest.approx(reached, abs=1e-9)
    _respects(run, LIMITS)
    assert plan.evaluations <= 25


def test_speed_limit_stretches_the_ramps(free_table):
    slow = PlanLimits(10.0, 15.0, R(20), ROM)
    fast_plan = plan_inverse(free_table, Target.joint_angle("mcp", R(60)), LIMITS)
    slow_plan = plan_inverse(free_table, Target.joint_angle("mcp", R(60)), slow)
    assert slow_plan.profile.ramp_up > fast_plan.profile.ramp_up
    run = _forward(free_table, slow_plan)
    assert np.abs(run.crank_velocity).max() <= R(20)
    assert abs(run.joint_angles["mcp"].max() - R(60)) <= R(1)


def test_fingertip_force_target_is_held(object_table):
    target = Target.fingertip_force(2.0, tolerance=0.1)
    plan = plan_inverse(object_table, target, LIMITS)
    run = _forward(object_table, plan)
    end_of_hold = round((plan.profile.ramp_up + plan.profile.hold) / 1e-3)
    assert abs(run.fingertip_force_norm[end_of_hold] - 2.0) <= 0.1
    _respects(run, LIMITS)


def test_infeasible_targets_name_the_binding_limit(free_table, object_table):
    with pytest.raises(Infeasible) as info:
        plan_inverse(free_table, Target.joint_angle("mcp", R(95)), LIMITS)
    assert info.value.binding == "rom:mcp" and info.value.limit == pytest.approx(90.0)
    assert "95.0°" in str(info.value) and "0–90°" in str(info.value)

    tight = PlanLimits(10.0, 3.0, R(90), ROM)
    with pytest.raises(Infeasible) as info:
        plan_inverse(free_table, Target.joint_angle("mcp", R(60)), tight)
    error = info.value
    assert error.binding == "max_cuff_force" and error.value > 3.0 and error.limit == 3.0
    assert error.best is not None and error.best < R(60)
    assert "above the patient's limit 3.00 N" in str(error)
    # and the best reachable value is honest: its plan stays under the cuff limit
    best = plan_inverse(free_table, Target.joint_angle("mcp", error.best - R(1)), tight)
    assert _forward(free_table, best).cuff_force_norms.max() <= 3.0

    crawl = PlanLimits(10.0, 15.0, R(1), ROM)
    with pytest.raises(Infeasible) as info:
        plan_inverse(free_table, Target.joint_angle("mcp", R(70)), crawl)
    assert info.value.binding == "max_crank_speed" and info.value.unit == "deg/s"

    with pytest.raises(Infeasible) as info:
        plan_inverse(free_table, Target.joint_angle("mcp", R(84)), LIMITS)
    assert info.value.binding == "snap_through"

    with pytest.raises(Infeasible) as info:
        plan_inverse(free_table, Target.fingertip_force(2.0), LIMITS)
    assert info.value.binding == "contact"

    with pytest.raises(Infeasible) as info:
        plan_inverse(object_table, Target.fingertip_force(12.0), LIMITS)
    assert info.value.binding == "max_fingertip_force"


def test_bad_targets_are_spec_errors(free_table):
    with pytest.raises(SpecError, match="not in"):
        plan_inverse(free_table, Target.joint_angle("wrist", R(30)), LIMITS)
    with pytest.raises(SpecError):
        plan_inverse(free_table, Target("pose", 1.0), LIMITS)
    assert Target.joint_angle("pip", R(30)).angle_joint == "pip"
    with pytest.raises(SpecError, match=r"Target\.joint_angle"):
        Target.fingertip_force(1.0).angle_joint  # noqa: B018 (the property raises)


def test_rest_angle_is_an_equilibrium(free_table):
    theta = rest_crank_angle(free_table)
    assert abs(free_table.acceleration(theta, 0.0, 0.0)) < 1.0
    assert (
        free_table.acceleration(theta - 0.05, 0.0, 0.0)
        > 0
        > free_table.acceleration(theta + 0.05, 0.0, 0.0)
    )
