"""Closed-chain URDFs as people publish them: each hand-written model in tests/urdf/ either
loads and matches Pinocchio's constraint dynamics, or is refused with a message naming the
cause."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from _oracles import pinocchio_loop_constraints

from twin import Mechanism, ReducedDynamics, SpecError, simulate
from twin.exceptions import AssemblyFailed

TEST_URDF = Path(__file__).resolve().parent / "urdf"


def load(name: str, **kwargs) -> Mechanism:
    return Mechanism.from_urdf(TEST_URDF / f"{name}.urdf", **kwargs)


def text(name: str) -> str:
    return (TEST_URDF / f"{name}.urdf").read_text()


SPEC = (TEST_URDF / "fourbar_stretched.closure.yaml").read_text()


def assert_matches_constraint_dynamics(mech: Mechanism, thetas, tolerance: float = 1e-8):
    """θ̈ of the reduced model equals pin.constraintDynamics' crank acceleration (relative)."""
    dyn = ReducedDynamics(mech, gravity=(0.0, -9.81, 0.0))
    model = dyn.model
    data, constraints, constraint_data = pinocchio_loop_constraints(model, mech)
    settings = pin.ProximalSettings(1e-14, 1e-12, 200)
    rng = np.random.default_rng(5)
    for theta in thetas:
        theta_dot, torque = rng.uniform(-3.0, 3.0), rng.uniform(-0.02, 0.02)
        state = dyn.evaluate(theta, theta_dot, torque)
        assert state.closure_residual <= 1e-10
        tau = np.zeros(model.nv)
        tau[mech.independent_index] = torque
        tau -= state.joint_dissipation_torques if state.joint_dissipation_torques is not None else 0
        q_ddot = pin.constraintDynamics(
            model,
            data,
            state.q,
            state.joint_velocities,
            tau,
            constraints,
            constraint_data,
            settings,
        )
        expected = q_ddot[mech.independent_index]
        assert abs(expected - state.crank_acceleration) <= tolerance * max(1.0, abs(expected))


def circle_branches(theta: float, a: float, b: float, c: float, g: float):
    """Both four-bar assemblies at crank angle θ: (coupler absolute angle, rocker absolute
    angle) for the two intersections of the coupler and rocker circles."""
    pin_a = np.array([a * math.cos(theta), a * math.sin(theta)])
    pivot = np.array([g, 0.0])
    d = np.linalg.norm(pivot - pin_a)
    along = (b * b - c * c + d * d) / (2 * d)
    height = math.sqrt(b * b - along * along)
    unit = (pivot - pin_a) / d
    normal = np.array([-unit[1], unit[0]])
    out = []
    for sign in (1.0, -1.0):
        point = pin_a + along * unit + sign * height * normal
        coupler = math.atan2(*(point - pin_a)[::-1])
        rocker = math.atan2(*(point - pivot)[::-1])
        out.append((coupler, rocker))
    return out


def wrapped(angle: float) -> float:
    return math.remainder(angle, 2.0 * math.pi)


# ------------------------------------------------------------------ zero pose not assembled
def test_stretched_zero_pose_assembles_at_the_asked_crank_angle():
    mech = load("fourbar_stretched")
    assert mech.closure_residual(mech.neutral()) > 0.05  # the URDF zero pose is wide open
    q = mech.reference()
    assert mech.closure_residual(q) <= 1e-10
    assert mech.reference_angle == 0.0  # assembled at the crank angle of the URDF, not moved
    branches = circle_branches(0.0, 0.02, 0.07, 0.05, 0.06)
    coupler = 1.5 + mech.joint_angle(q, "coupler_joint")
    rocker = -2.0 + mech.joint_angle(q, "rocker")
    assert min(abs(wrapped(coupler - c)) + abs(wrapped(rocker - r)) for c, r in branches) <= 1e-9
    assert_matches_constraint_dynamics(mech, np.linspace(-3.0, 3.0, 9))


def test_collinear_singular_zero_pose_assembles():
    mech = load("fourbar_collinear")
    zero = mech.neutral()
    # q = 0 is open and singular: every joint moves the loop point along y only
    assert mech.closure_residual(zero) == pytest.approx(0.02, abs=1e-12)
    jac = mech.constraint_jacobian(zero)
    assert np.abs(jac[0]).max() < 1e-15
    assert mech.closure_residual(mech.reference()) <= 1e-10
    assert mech.fully_rotating
    assert_matches_constraint_dynamics(mech, np.linspace(-3.0, 3.0, 9))


def test_a_reference_pose_picks_the_assembly_branch():
    branches = circle_branches(0.0, 0.02, 0.07, 0.05, 0.06)
    seen = []
    for coupler, rocker in branches:
        pose = {"coupler_joint": coupler - 1.5 + 0.1, "rocker": rocker + 2.0 - 0.1}  # rough guess
        for mech in (
            load("fourbar_stretched", reference=pose),
            Mechanism.from_strings(
                text("fourbar_stretched"),
                SPEC
                + "assembly: {reference_pose: "
                + "{"
                + ", ".join(f"{k}: {v}" for k, v in pose.items())
                + "}}\n",
            ),
        ):
            q = mech.reference()
            assert abs(wrapped(1.5 + mech.joint_angle(q, "coupler_joint") - coupler)) <= 1e-9
            assert abs(wrapped(-2.0 + mech.joint_angle(q, "rocker") - rocker)) <= 1e-9
            seen.append(round(mech.joint_angle(q, "rocker"), 6))
        # the branch is kept along the crank turn
        q_half = mech.close(math.pi)
        c_half, r_half = circle_branches(math.pi, 0.02, 0.07, 0.05, 0.06)[
            branches.index((coupler, rocker))
        ]
        assert abs(wrapped(-2.0 + mech.joint_angle(q_half, "rocker") - r_half)) <= 1e-9
        coupler_half = 1.5 + math.pi + mech.joint_angle(q_half, "coupler_joint")
        assert abs(wrapped(coupler_half - c_half)) <= 1e-9
    assert len(set(seen)) == 2


def test_a_chain_that_cannot_close_is_refused_with_its_gap_and_what_to_try():
    # a 0.2 m coupler between pivots at most 0.13 m apart closes at no crank angle
    broken = text("fourbar_stretched").replace(
        '<origin xyz="0.07 0 0"/>', '<origin xyz="0.2 0 0"/>'
    )
    with pytest.raises(AssemblyFailed) as error:
        Mechanism.from_strings(broken, SPEC, name="broken")
    message = str(error.value)
    assert "could not assemble 'broken'" in message
    assert "loop 'pin' (tip_a ↔ tip_b) still open by" in message
    assert "reference_pose" in message
    assert "crank angle 0 rad" not in message
    assert error.value.gaps["pin"] > 0.01


# ------------------------------------------------------------------ URDF numbers
@pytest.mark.parametrize(
    "old, new, fragment",
    [
        (None, None, "link 'coupler' <inertial>: <inertia izz='3.3e-5x'>"),
        ('izz="3.3e-5"', 'izz=""', "link 'coupler' <inertial>: <inertia izz=''>"),
        ('iyy="1.3e-5" iyz="0" ', "", "link 'rocker_link' <inertial>: <inertia> lacks 'iyy'"),
        (
            '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="2e-6" iyz="0" izz="2e-6"/>',
            "",
            "link 'crank_link' <inertial>: mass 0.05 kg but no <inertia>",
        ),
        ('<mass value="0.06"/>', '<mass value="6O"/>', "link 'rocker_link' <inertial>: <mass"),
        ('<origin xyz="0.06 0 0"', '<origin xyz="0.06 0"', "joint 'rocker': <origin xyz='0.06 0'>"),
        ('1"/>\n    <limit', '0"/>\n    <limit', "joint 'rocker': <axis xyz='0 0 0'> has no"),
        ('upper="3.14159"', 'upper="pi"', "joint 'rocker': <limit upper='pi'>"),
        (
            '<limit lower="-3.14159"',
            '<dynamics damping="1e-3x"/><limit lower="-3.14159"',
            "joint 'rocker': <dynamics damping='1e-3x'>",
        ),
    ],
)
def test_unparseable_urdf_numbers_name_the_link_and_field(old, new, fragment):
    urdf = text("bad_inertia")
    if old is not None:
        urdf = urdf.replace("3.3e-5x", "3.3e-5")
        assert urdf.count(old) == 1, old
        urdf = urdf.replace(old, new)
    with pytest.raises(SpecError) as error:
        Mechanism.from_strings(urdf, SPEC)
    assert fragment in str(error.value)


def test_the_bad_inertia_file_itself_is_refused_not_loaded_without_inertia():
    with pytest.raises(SpecError, match=r"link 'coupler'.*izz"):
        load("bad_inertia")
    # with the typo fixed it loads and has the coupler's rotational inertia
    fixed = Mechanism.from_strings(text("bad_inertia").replace("3.3e-5x", "3.3e-5"), SPEC)
    coupler = fixed.model.inertias[fixed.model.getJointId("coupler_joint")]
    assert coupler.inertia[2, 2] == pytest.approx(3.3e-5)


# ------------------------------------------------------------------ limits
def test_onshape_limits_without_lower_upper_are_unbounded_everywhere():
    mech = load("onshape_limits")
    model = mech.model
    for joint in ("crank", "coupler_joint", "rocker"):
        index = model.joints[model.getJointId(joint)].idx_q
        assert model.lowerPositionLimit[index] == -np.inf
        assert model.upperPositionLimit[index] == np.inf
    # the crank is not stuck at [0, 0]: it turns fully round like the continuous four-bar
    assert mech.reachable_range() == (-np.inf, np.inf)
    reference = Mechanism.from_urdf(TEST_URDF / "fourbar.urdf")
    for theta in np.linspace(-2.0 * math.pi, 2.0 * math.pi, 13):
        ours, theirs = mech.close(theta), reference.close(theta)
        for joint in ("coupler_joint", "rocker"):
            assert (
                abs(wrapped(mech.joint_angle(ours, joint) - reference.joint_angle(theirs, joint)))
                < 1e-9
            )
    assert_matches_constraint_dynamics(mech, np.linspace(-7.0, 7.0, 8))


def test_a_zero_width_limit_names_the_joint():
    end = '\n  </joint>\n  <joint name="tip_a_joint"'
    urdf = text("onshape_limits").replace(
        '<limit effort="2" velocity="12"/>' + end,
        '<limit lower="0" upper="0" effort="2" velocity="12"/>' + end,
    )
    assert 'lower="0" upper="0"' in urdf
    with pytest.raises(SpecError, match=r"joint 'rocker'.*\[0\.0, 0\.0\].*no motion"):
        Mechanism.from_strings(urdf, SPEC)


def test_a_revolute_without_limit_says_what_to_write():
    urdf = text("onshape_limits").replace(
        '\n    <limit effort="2" velocity="12"/>\n  </joint>\n  <joint name="coupler_joint"',
        '\n  </joint>\n  <joint name="coupler_joint"',
    )
    with pytest.raises(SpecError, match=r"joint 'crank' is revolute without <limit>"):
        Mechanism.from_strings(urdf, SPEC)


def test_angles_are_wrapped_before_the_limit_check():
    mech = load("angle_wrap")
    theta = 0.3
    q = mech.close(theta)
    rocker_index = mech.model.joints[mech.model.getJointId("rocker")].idx_q
    assert -1.9 <= q[rocker_index] <= -1.0
    guess = q.copy()
    guess[rocker_index] += 2.0 * math.pi  # e.g. 4.94 rad: the same pose, one turn round
    assert guess[rocker_index] > 4.5
    wrapped_q = mech.close(theta, guess)
    assert wrapped_q[rocker_index] == pytest.approx(q[rocker_index], abs=1e-12)
    # the compiled stage wraps the same way
    native = ReducedDynamics(mech, native=True)
    python = ReducedDynamics(mech, native=False)
    for dyn in (native, python):
        terms = dyn.theta_terms(theta, guess)
        assert terms.q[rocker_index] == pytest.approx(q[rocker_index], abs=1e-12)
    low, high = mech.reachable_range()
    assert_matches_constraint_dynamics(mech, np.linspace(low + 0.01, high - 0.01, 7))


# ------------------------------------------------------------------ mobility
def test_an_idle_spin_is_refused_with_the_joints_that_move_without_the_crank():
    with pytest.raises(SpecError) as error:
        load("idle_spin")
    message = str(error.value)
    assert "this chain has 2 degrees of freedom at the reference pose" in message
    assert "exotwin reduces to one" in message
    assert "joints ['tip_spin'] move without the crank" in message


# ------------------------------------------------------------------ continuous crank
def test_a_continuous_crank_is_periodic_over_many_turns():
    mech = load("continuous_crank")
    assert mech.reachable_range() == (-np.inf, np.inf)
    assert mech.fully_rotating and mech.period == pytest.approx(2.0 * math.pi)
    follower = mech.model.joints[mech.model.getJointId("rocker")].idx_q
    base = mech.close(0.4)
    for turns in (-5, -2, 1, 3, 5):
        q = mech.close(0.4 + 2.0 * math.pi * turns)
        assert mech.closure_residual(q) <= 1e-10
        # the follower (a drag-link crank) turns once per crank turn
        assert q[follower] - base[follower] == pytest.approx(2.0 * math.pi * turns, abs=1e-9)
        others = np.delete(q - base, [follower, mech.model.joints[1].idx_q])
        assert np.abs(others).max() < 1e-9
    assert_matches_constraint_dynamics(mech, 0.4 + 2.0 * math.pi * np.arange(-5, 6))


def test_five_turns_direct_and_tabulated_agree_and_stay_in_the_range():
    mech = load("continuous_crank")
    dyn = ReducedDynamics(mech, gravity=(0.0, 0.0, -9.81))  # gravity along the axes

    def profile(time: float) -> float:
        return 2e-4 * math.sin(20.0 * time)

    duration, spin = 0.4, 90.0  # rad/s
    direct = simulate(dyn, profile, duration, dt=1e-3, theta_dot0=spin, mode="direct")
    tabulated = simulate(dyn.tabulate(points=2049), profile, duration, dt=1e-3, theta_dot0=spin)
    assert direct.termination is None and tabulated.termination is None
    assert direct.crank_angle[-1] > 5 * 2.0 * math.pi  # more than five turns
    scale = np.abs(direct.crank_angle).max()
    assert np.abs(direct.crank_angle - tabulated.crank_angle).max() <= 1e-6 * scale
    velocity = np.abs(direct.crank_velocity).max()
    assert np.abs(direct.crank_velocity - tabulated.crank_velocity).max() <= 1e-5 * velocity


def test_direct_and_tabulated_runs_stop_inside_the_reported_range(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism)
    low, high = nominal_mechanism.reachable_range()

    def push(time: float) -> float:
        return 0.3  # N·m into flexion, beyond the end stop

    for model in (dyn, dyn.tabulate()):
        run = simulate(model, push, 1.0, dt=1e-3, theta0=1.0)
        assert run.termination is not None and "flexion end stop" in run.termination
        assert low - 1e-9 <= run.crank_angle.min() and run.crank_angle.max() <= high + 1e-9
        assert run.crank_angle.max() > high - 0.05  # it did reach the stop


def test_a_guess_many_turns_away_closes_on_the_same_branch():
    mech = load("onshape_limits")  # unbounded revolute crank: θ is the joint value itself
    guess = mech.close(0.2)
    far = mech.close(0.2 + 2.0 * math.pi * 7 + 0.3, guess)
    assert mech.closure_residual(far) <= 1e-10
    assert mech.crank_angle(far) == pytest.approx(0.5 + 2.0 * math.pi * 7, abs=1e-12)
    near = mech.close(0.5)
    assert np.abs(np.asarray(far) - mech.wind(near, 7)).max() < 1e-9


def test_a_model_built_without_its_urdf_text_reads_zero_limits_as_unbounded():
    model = pin.buildModelFromXML(text("onshape_limits"))  # urdfdom: [0, 0]
    spec = Mechanism.from_urdf(TEST_URDF / "onshape_limits.urdf").spec
    mech = Mechanism(model, spec)
    assert mech.reachable_range() == (-np.inf, np.inf)


def test_a_run_may_start_turns_away_on_a_fully_rotating_crank():
    mech = load("continuous_crank")
    dyn = ReducedDynamics(mech, gravity=(0.0, 0.0, -9.81))
    start = 4.0 * math.pi + 0.3
    shifted = simulate(dyn, lambda t: 1e-4, 0.05, dt=1e-3, theta0=start, theta_dot0=-20.0)
    dyn.reset()
    base = simulate(dyn, lambda t: 1e-4, 0.05, dt=1e-3, theta0=0.3, theta_dot0=-20.0)
    assert shifted.termination is None
    np.testing.assert_allclose(shifted.crank_angle - 4.0 * math.pi, base.crank_angle, atol=1e-9)
    np.testing.assert_allclose(shifted.crank_velocity, base.crank_velocity, atol=1e-7)


def test_a_revolute_limit_spanning_a_whole_turn_means_it_turns_freely():
    """Published models write ±3.14159 for a joint that turns freely (a sliver near ±π)."""
    urdf = (TEST_URDF / "fourbar.urdf").read_text()
    assert 'lower="-3.14159" upper="3.14159"' in urdf  # the rocker
    mech = Mechanism.from_strings(urdf, (TEST_URDF / "fourbar.closure.yaml").read_text())
    rocker = mech.model.joints[mech.model.getJointId("rocker")]
    assert mech.model.lowerPositionLimit[rocker.idx_q] == -np.inf
    assert mech.model.upperPositionLimit[rocker.idx_q] == np.inf
    narrower = urdf.replace('lower="-3.14159" upper="3.14159"', 'lower="-3.1" upper="3.1"')
    mech = Mechanism.from_strings(narrower, (TEST_URDF / "fourbar.closure.yaml").read_text())
    assert mech.model.upperPositionLimit[rocker.idx_q] == pytest.approx(3.1)
