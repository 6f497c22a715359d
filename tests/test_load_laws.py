"""Every load law against hand-computed values, through every implementation (issue 16).

Two tables drive everything:

* law tables (PASSIVE_CASES, FRICTION_CASES, CONTACT_CASES): a law, its inputs and the
  value computed by hand (the arithmetic is in the comment); every Python entry point of
  the law (float path, array path, bound scalar path) must give it;
* LOAD_CASES: single-law and combined loads on the nominal device; θ̈ of the direct model
  (compiled and Python θ-terms stage), of the tabulated model (scalar and array paths) and
  of the compiled tabulated RK4 loop must equal the KKT oracle of tests/_oracles.py, which
  computes the loads itself from the formulas.

A flipped sign, a dropped term or a law silently replaced fails here without comparing two
implementations of the code with each other.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _oracles import LoadCase, contact_oracle, friction_oracle, kkt_oracle, passive_oracle

from twin import (
    ContactModel,
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    ExponentialPassive,
    FreeMotion,
    IsometricHold,
    RampHoldRelease,
    ReducedDynamics,
    SpecError,
    simulate,
)
from twin.passive import has_builtin_law
from twin.tabulated_compiled import TabulatedRK4

DEG = math.pi / 180.0
#: Healthy MCP (docs/model/literature.md) in SI: A, C [N·m], B, D [1/rad], E, F [rad].
MCP_SI = (1.01e-3, 0.05 / DEG, 3.39e-3, 0.05 / DEG, 70.96 * DEG, 13.68 * DEG)

# ---------------------------------------------------------------- law tables
#: (model, q [rad], q̇ [rad/s], hand-computed resisting torque [N·m])
PASSIVE_CASES = [
    # k (e^{αq} − 1) + d q̇ = 0.02 (e^{0.6} − 1) + 0.004·2 = 0.02·0.8221188 + 0.008
    (ExponentialPassive("pip", 0.02, 1.5, 4e-3), 0.4, 2.0, 0.024442376),
    # extension side, moving into extension: 0.02 (e^{−0.3} − 1) − 0.004·1
    #   = 0.02·(0.7408182 − 1) − 0.004 = −0.0051836 − 0.004
    (ExponentialPassive("pip", 0.02, 1.5, 4e-3), -0.2, -1.0, -0.0091836356),
    # at rest, moving: only damping, with the sign of q̇
    (ExponentialPassive("mcp", 0.05, 2.0, 0.01), 0.0, -3.0, -0.03),
    # healthy MCP at q = 0 (extended): −M(0) = −[A(e^{BE} − 1) − C(e^{−DF} − 1)]
    #   = −[1.01·33.7444 − 3.39·(0.50459 − 1)] N·mm = −35.7606 N·mm: pulls into flexion
    (DoubleExponentialPassive("mcp", *MCP_SI), 0.0, 0.0, -0.03576062),
    # healthy MCP at 90°: −[1.01(e^{−0.952} − 1) − 3.39(e^{3.816} − 1)] N·mm
    #   = −[1.01·(0.385968 − 1) − 3.39·(45.422156 − 1)] N·mm = +151.2113 N·mm: resists flexion
    (DoubleExponentialPassive("mcp", *MCP_SI), 90 * DEG, 0.0, 0.15121128),
    # damping adds d q̇ with the sign of q̇: 0.15121128 + 0.005·(−2)
    (DoubleExponentialPassive("mcp", *MCP_SI, damping=5e-3), 90 * DEG, -2.0, 0.14121128),
]

#: (b [N·m·s/rad], f_c [N·m], ε [rad/s], θ̇ [rad/s], hand-computed τ_fric [N·m])
FRICTION_CASES = [
    (2e-3, 5e-3, 0.1, 1.0, 2e-3 + 5e-3 * 0.9999999959),  # tanh(10)
    (2e-3, 5e-3, 0.1, -1.0, -(2e-3 + 5e-3 * 0.9999999959)),  # odd in θ̇
    (0.0, 4e-3, 0.05, 0.025, 4e-3 * 0.46211716),  # tanh(0.5): the smooth region
    (1e-3, 0.0, 0.05, 3.0, 3e-3),  # viscous only
    (1e-3, 3e-3, 0.05, 0.0, 0.0),  # no torque at rest
]

#: (object, fingertip (3,) [m], δ̇ [m/s], hand-computed depth [m], normal (3,), force [N])
CONTACT_CASES = [
    # 15 mm from the axis of a 20 mm cylinder along −x: δ = 5 mm, pushed along +x, F = kδ
    (ElasticObject((0.1, 0.0), 0.02, 1000.0, 0.0), (0.085, 0.0, 0.0), 0.0, 0.005, (1, 0, 0), 5.0),
    # along a diagonal (3-4-5): offset (−6, −8) mm, distance 10 mm, δ = 10 mm, n = (0.6, 0.8)
    (
        ElasticObject((0.0, 0.0), 0.02, 2000.0, 3.0),
        (-0.006, 0.5, -0.008),
        0.1,
        0.010,
        (0.6, 0, 0.8),
        2000 * 0.01 + 3.0 * 0.1,
    ),
    # y (the cylinder axis) does not matter; withdrawing fast: kδ + cδ̇ = 2 − 3 < 0 → 0 (no pull)
    (ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0), (0.0, 7.0, -0.018), -3.0, 0.002, (0, 0, 1), 0.0),
    # damping reduces the force while withdrawing slowly: 1000·0.002 − 1·1 = 1 N
    (ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0), (0.0, 0.0, -0.018), -1.0, 0.002, (0, 0, 1), 1.0),
    # outside: δ = 20 − 25 = −5 mm, no force even when approaching fast
    (
        ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0),
        (0.025, 0.0, 0.0),
        10.0,
        -0.005,
        (-1, 0, 0),
        0.0,
    ),
]


@pytest.mark.parametrize("model, angle, velocity, expected", PASSIVE_CASES)
def test_passive_laws_give_the_hand_computed_torque(model, angle, velocity, expected):
    assert model.torque(float(angle), float(velocity)) == pytest.approx(expected, abs=2e-8)
    array = model.torque(np.array([angle, angle]), np.array([velocity, velocity]))
    assert np.allclose(array, expected, rtol=0, atol=2e-8)
    assert model.scalar_torque()(float(angle), float(velocity)) == pytest.approx(expected, abs=2e-8)
    elastic = float(model.elastic_torque(np.array(angle)))
    assert elastic + model.damping * velocity == pytest.approx(expected, abs=2e-8)
    # the oracle formula agrees with the hand computation too (it drives the KKT tests)
    spec = _passive_spec(model)
    assert passive_oracle(spec, angle, velocity) == pytest.approx(expected, abs=2e-8)


def _passive_spec(model) -> tuple:
    if isinstance(model, ExponentialPassive):
        return ("exp", model.joint, model.stiffness, model.alpha, model.damping)
    return ("dexp", model.joint, model.A, model.B, model.C, model.D, model.E, model.F,
            model.damping)  # fmt: skip


@pytest.mark.parametrize("model, angle, velocity, expected", PASSIVE_CASES)
def test_passive_stiffness_is_the_analytic_slope(model, angle, velocity, expected):
    """dτ/dq by hand: k α e^{αq}; A B e^{−B(q−E)} + C D e^{D(q−F)}."""
    if isinstance(model, ExponentialPassive):
        slope = model.stiffness * model.alpha * math.exp(model.alpha * angle)
    else:
        A, B, C, D, E, F = MCP_SI
        slope = A * B * math.exp(-B * (angle - E)) + C * D * math.exp(D * (angle - F))
    assert model.stiffness_at(angle) == pytest.approx(slope, rel=1e-12)
    assert slope > 0  # both laws stiffen the joint: the resisting torque grows with q


def test_double_exponential_sign_convention_and_rest_angle():
    """Published moment M > 0 below rest (pulls into flexion); resisting torque = −M."""
    model = DoubleExponentialPassive("mcp", *MCP_SI)
    assert float(model.moment(0.0)) == pytest.approx(0.03576062, abs=2e-8)
    assert float(model.moment(np.array(0.0))) == pytest.approx(0.03576062, abs=2e-8)
    assert float(model.elastic_torque(0.0)) == pytest.approx(-0.03576062, abs=2e-8)
    rest = model.rest_angle()
    assert math.degrees(rest) == pytest.approx(33.0, abs=1.0)  # docs/model/literature.md
    assert abs(float(model.moment(rest))) < 1e-12
    assert ExponentialPassive("dip", 0.1, 1.0).rest_angle() == 0.0


def test_from_published_converts_units():
    """N·mm → N·m, 1/deg → 1/rad, deg → rad."""
    model = DoubleExponentialPassive.from_published("pip", 0.6992, 0.05, 2.3469, 0.05, 36.3, 23.31)
    si = (model.A, model.B, model.C, model.D, model.E, model.F)
    rate = 0.05 * 180 / math.pi
    assert si == pytest.approx((0.6992e-3, rate, 2.3469e-3, rate, 36.3 * DEG, 23.31 * DEG), 1e-15)
    assert model.damping == 0.0


def test_built_in_law_detection():
    assert has_builtin_law(ExponentialPassive("mcp", 0.1, 1.0))
    assert has_builtin_law(DoubleExponentialPassive("mcp", *MCP_SI))

    class Custom(ExponentialPassive):
        def torque(self, angle, angular_velocity):
            return 0.0

    class CustomElastic(DoubleExponentialPassive):
        def elastic_torque(self, angle):
            return 0.0

    assert not has_builtin_law(Custom("mcp", 0.1, 1.0))
    assert not has_builtin_law(CustomElastic("mcp", *MCP_SI))
    assert not has_builtin_law(object())


@pytest.mark.parametrize("b, fc, eps, speed, expected", FRICTION_CASES)
def test_friction_law_gives_the_hand_computed_torque(b, fc, eps, speed, expected):
    friction = CrankFriction(b, fc, eps)
    assert friction.torque(float(speed)) == pytest.approx(expected, abs=1e-10)
    assert friction.torque(int(speed)) == pytest.approx(
        friction_oracle((b, fc, eps), int(speed)), abs=1e-10
    )
    assert np.allclose(friction.torque(np.array([speed] * 3)), expected, rtol=0, atol=1e-10)
    assert friction_oracle((b, fc, eps), speed) == pytest.approx(expected, abs=1e-10)


@pytest.mark.parametrize("obj, tip, depth_rate, depth, normal, force", CONTACT_CASES)
def test_elastic_object_gives_the_hand_computed_depth_normal_and_force(
    obj, tip, depth_rate, depth, normal, force
):
    tip = np.array(tip, dtype=float)
    normal = np.array(normal, dtype=float)
    got_depth, gradient = obj.penetration(tip)  # scalar fast path
    assert float(got_depth) == pytest.approx(depth, abs=1e-12)
    assert np.allclose(gradient, normal, atol=1e-12)
    batch_depth, batch_gradient = obj.penetration(np.stack([tip, tip]))  # array path
    assert np.allclose(batch_depth, depth, atol=1e-12)
    assert np.allclose(batch_gradient, normal, atol=1e-12)
    assert obj.force_magnitude(float(depth), float(depth_rate)) == pytest.approx(force, abs=1e-9)
    assert np.allclose(obj.force_magnitude(np.array([depth]), np.array([depth_rate])), force)
    # the scalar hot path: (δ, dδ/dθ) for a lever (fingertip velocity per crank velocity)
    lever = np.array([0.3, -0.2, 0.5])
    kin_depth, kin_slope = obj.normal_kinematics(tip, lever)
    assert kin_depth == pytest.approx(depth, abs=1e-12)
    assert kin_slope == pytest.approx(float(normal @ lever), abs=1e-12)
    # vectorised fingertip force: the lever times θ̇ gives δ̇ = n·(J_ce B) θ̇
    crank_velocity = depth_rate / float(normal @ lever)
    vector = obj.fingertip_force(tip[None], lever[None], np.array([crank_velocity]))[0]
    assert np.allclose(vector, force * normal, atol=1e-9)
    oracle = contact_oracle(
        ("cylinder", obj.center, obj.radius, obj.stiffness, obj.damping),
        tip,
        lever * crank_velocity,
    )
    assert np.allclose(oracle, force * normal, atol=1e-9)
    # the force acts iff the gap min(δ, δ + (c/k) δ̇) is positive
    assert (obj.gap(float(depth), float(depth_rate)) > 0) == (force > 0)


def test_gap_hand_computed():
    obj = ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0)
    assert obj.gap(0.002, -1.0) == pytest.approx(0.001)  # 0.002 − 0.001
    assert obj.gap(0.002, 1.0) == pytest.approx(0.002)  # min(δ, δ + …)
    assert obj.gap(0.002, -3.0) == pytest.approx(-0.001)
    assert ElasticObject((0.0, 0.0), 0.02, 0.0, 1.0).gap(0.003, -9.0) == 0.003


def test_free_motion_never_pushes():
    depth, gradient = FreeMotion().penetration(np.zeros(3))
    assert float(depth) < 0 and not np.any(gradient)
    assert FreeMotion().force_magnitude(-1.0, 5.0) == 0.0


def test_isometric_hold_penetration_hand_computed():
    """A wall through p₀ = (1, 2, 3) mm with normal n = (2, 1, 2)/3: δ = (p − p₀)·n."""
    normal = (2 / 3, 1 / 3, 2 / 3)
    hold = IsometricHold(0.5, point=(0.001, 0.002, 0.003), normal=normal)
    point = np.array([0.004, 0.005, 0.006])  # p − p₀ = (3, 3, 3) mm: δ = 3·(5/3) = 5 mm
    depth, gradient = hold.penetration(point)
    assert float(depth) == pytest.approx(0.005, abs=1e-15)
    assert np.allclose(gradient, [2 / 3, 1 / 3, 2 / 3])
    lever = np.array([0.3, -0.6, 0.9])  # ∇δ·lever = (0.6 − 0.6 + 1.8)/3 = 0.6
    kin = hold.normal_kinematics(point, lever)
    assert kin == pytest.approx((0.005, 0.6), abs=1e-15)
    depths, gradients = hold.penetration(np.stack([point, np.array([0.001, 0.002, 0.003])]))
    assert np.allclose(depths, [0.005, 0.0]) and np.allclose(gradients[1], [2 / 3, 1 / 3, 2 / 3])
    unbound = IsometricHold(0.5)
    for method in (unbound.penetration, lambda p: unbound.normal_kinematics(p, lever)):
        with pytest.raises(SpecError, match=r"^IsometricHold must be bound to a mechanism"):
            method(point)
    assert IsometricHold(0.5, point=(0.0, 0.0, 0.0)).normal is None
    with pytest.raises(SpecError, match="bound"):
        IsometricHold(0.5, point=(0.0, 0.0, 0.0)).normal_kinematics(point, lever)
    with pytest.raises(SpecError, match="bound"):
        IsometricHold(0.5, normal=(0.0, 0.0, 1.0)).penetration(point)


def test_isometric_hold_geometry(nominal_mechanism):
    """The wall passes through the fingertip at its angle, normal to the fingertip's motion."""
    mech = nominal_mechanism
    hold = IsometricHold(0.8).bind(mech)
    q = mech.close(0.8)
    tip = mech.frame_position(q, mech.contact_frame)
    motion = mech.frame_jacobian(q, mech.contact_frame) @ mech.motion_direction(q)
    normal = motion / np.linalg.norm(motion)
    assert np.allclose(hold.point, tip, atol=1e-12)
    assert np.allclose(hold.normal, normal, atol=1e-12)
    # depth = (p − p₀)·n: 3 mm along the normal, whatever the tangential offset
    tangent = np.cross(normal, [0.0, 1.0, 0.0])
    for offset, expected in ((0.003, 0.003), (-0.002, -0.002)):
        point = tip + offset * normal + 0.004 * tangent
        depth, gradient = hold.penetration(point)
        assert float(depth) == pytest.approx(expected, abs=1e-12)
        assert np.allclose(gradient, normal)
        lever = np.array([0.1, 0.0, -0.3])
        kin = hold.normal_kinematics(point, lever)
        assert kin == pytest.approx((expected, float(normal @ lever)), abs=1e-12)
    depths, gradients = hold.penetration(np.stack([tip + 0.001 * normal, tip]))
    assert np.allclose(depths, [0.001, 0.0], atol=1e-12) and gradients.shape == (2, 3)
    # the fingertip moving with the crank goes into the wall: dδ/dθ = |J_ce B| > 0
    assert hold.normal_kinematics(tip, motion)[1] == pytest.approx(np.linalg.norm(motion))


# ---------------------------------------------------------------- loads in the dynamics
def _contact_spec(mech, angle: float, radius: float, k: float, c: float) -> tuple:
    obj = ElasticObject.touching_at(mech, angle, radius, k, c)
    return ("cylinder", obj.center, obj.radius, k, c)


def load_cases(mech) -> list[LoadCase]:
    """Single-law and combined cases on the nominal device (its joints mcp, pip, dip)."""
    dexp_mcp = ("dexp", "mcp", *MCP_SI, 5e-3)
    return [
        LoadCase("rigid + gravity"),
        LoadCase("exponential pip", passive=(("exp", "pip", 0.02, 1.5, 4e-3),)),
        LoadCase("double-exponential mcp, damped", passive=(dexp_mcp,)),
        LoadCase("dip only, stiff damping", passive=(("exp", "dip", 0.01, 2.0, 0.02),)),
        LoadCase("friction", friction=(2e-3, 5e-3, 0.05)),
        LoadCase("contact", contact=_contact_spec(mech, 0.9, 0.02, 3000.0, 3.0)),
        LoadCase(
            "all, hand tilted",
            gravity=(3.0, 0.0, -9.0),
            friction=(1e-3, 3e-3, 0.05),
            passive=(dexp_mcp, ("exp", "pip", 0.01, 1.5, 3e-3)),
            contact=_contact_spec(mech, 1.0, 0.02, 2500.0, 2.0),
        ),
    ]


STATES = [  # (θ [rad], θ̇ [rad/s], τ_m [N·m]): free, pressing in, withdrawing, fast
    (0.3, 2.0, 0.15),
    (0.95, 1.5, 0.2),
    (1.05, -2.5, 0.1),
    (1.15, 0.0, -0.1),
    (1.5, 4.0, 0.3),
]


@pytest.fixture(scope="module")
def case_models(nominal_mechanism):
    """Per case: (case, direct compiled, direct Python, table of the Python model)."""
    out = []
    for case in load_cases(nominal_mechanism):
        compiled = ReducedDynamics(nominal_mechanism, native=True, **case.twin_objects())
        python = ReducedDynamics(nominal_mechanism, native=False, **case.twin_objects())
        out.append((case, compiled, python, python.tabulate()))
    return out


@pytest.mark.slow
def test_every_implementation_gives_the_kkt_oracle_acceleration(nominal_mechanism, case_models):
    touched = 0
    for case, compiled, python, table in case_models:
        for theta, theta_dot, torque in STATES:
            expected, cuffs, tip_force = kkt_oracle(
                nominal_mechanism, case, theta, theta_dot, torque
            )
            touched += bool(np.any(tip_force))
            scale = max(1.0, abs(expected))
            label = (case.name, theta, theta_dot)
            for dyn in (compiled, python):
                assert dyn.acceleration(theta, theta_dot, torque) == pytest.approx(
                    expected, abs=1e-8 * scale
                ), label
                state = dyn.evaluate(theta, theta_dot, torque)
                assert state.crank_acceleration == pytest.approx(expected, abs=1e-8 * scale), label
                assert np.allclose(state.fingertip_force, tip_force, atol=1e-9), label
                cuff_scale = max(1.0, np.abs(cuffs).max())
                assert np.abs(state.cuff_forces - cuffs).max() <= 1e-7 * cuff_scale, label
            assert table.acceleration(theta, theta_dot, torque) == pytest.approx(
                expected, abs=1e-6 * scale
            ), label
            array = table.acceleration_array(np.array([theta]), np.array([theta_dot]), torque)
            assert float(array[0]) == pytest.approx(expected, abs=1e-6 * scale), label
    assert touched >= 4  # the contact law was exercised, not only the free side


@pytest.mark.slow
@pytest.mark.parametrize("index", [1, 2, 4, 5, 6])
def test_each_load_enters_with_its_own_sign(nominal_mechanism, case_models, index):
    """θ̈ with the load minus θ̈ without it is −(crank-space load)/I_eff, load by hand.

    The crank-space load is the oracle's: friction τ_f, passive Σ B_i τ_i(q_i, B_i θ̇),
    contact F n·(J_ce B). Run through the compiled and Python stages and both table paths.
    """
    case, compiled, python, table = case_models[index]
    rigid = LoadCase("rigid", gravity=case.gravity)
    mech = nominal_mechanism
    for theta, theta_dot, torque in STATES:
        terms = python.theta_terms(theta)
        load = friction_oracle(case.friction, theta_dot)
        for spec in case.passive:
            slot = mech.human_joints.index(spec[1])
            b = terms.human_directions[slot]
            load += b * passive_oracle(spec, terms.human_angles[slot], b * theta_dot)
        if case.contact is not None:
            tip_velocity = terms.fingertip_lever * theta_dot
            force = contact_oracle(case.contact, terms.fingertip_position, tip_velocity)
            load += float(force @ terms.fingertip_lever)
        base = kkt_oracle(mech, rigid, theta, theta_dot, torque)[0]
        expected = base - load / terms.effective_inertia
        scale = max(1.0, abs(expected))
        for got in (
            compiled.acceleration(theta, theta_dot, torque),
            python.acceleration(theta, theta_dot, torque),
            table.acceleration(theta, theta_dot, torque),
            float(table.acceleration_array(np.array([theta]), np.array([theta_dot]), torque)[0]),
        ):
            assert got == pytest.approx(expected, abs=1e-6 * scale), (case.name, theta)


@pytest.mark.slow
@pytest.mark.parametrize("index, peak, theta0", [(2, 0.02, 0.0), (4, -0.02, 0.8), (5, 0.2, 0.0),
                                                 (6, 0.1, 0.0)])  # fmt: skip
def test_compiled_tabulated_loop_follows_the_oracle(
    nominal_mechanism, case_models, index, peak, theta0
):
    """The compiled loop (its own copy of the friction and contact laws in C++).

    Each checked step of the compiled run equals the KKT oracle integrated here over that
    step from the run's own state (the table's interpolation error only), away from the
    profile's breakpoints and contact events (split steps).
    """
    case, compiled, _, _ = case_models[index]
    table = compiled.tabulate()
    profile = RampHoldRelease(peak, ramp_up=0.15, hold=0.15, ramp_down=0.1, rest=0.1)
    dt = 1e-3
    assert TabulatedRK4.for_run(table, profile, dt, list(profile.breakpoints()), 0.5) is not None
    run = simulate(table, profile, duration=0.5, dt=dt, theta0=theta0)
    assert run.termination is None and len(run.time) == 501
    angle, velocity = run.crank_angle, run.crank_velocity
    gaps = np.array([table.contact_gap(a, v) for a, v in zip(angle, velocity, strict=True)])
    breaks = np.array(list(profile.breakpoints()))

    def rhs(theta, theta_dot, t):
        return kkt_oracle(nominal_mechanism, case, theta, theta_dot, profile(t))[0]

    checked = 0
    for n in range(3, len(run.time) - 3, 9):
        t = float(run.time[n])
        if np.min(np.abs(breaks - t - 0.5 * dt)) < dt or np.any(
            np.diff(np.sign(gaps[n - 1 : n + 3]))
        ):
            continue
        th, thd = float(angle[n]), float(velocity[n])
        # the loop is error controlled (converged, not one RK4 step): the reference is the
        # oracle integrated over the step by RK4 in 20 sub-steps (local error 1.6e5x below one)
        theta_next, velocity_next, h, tt = th, thd, dt / 20, t
        accelerations = []
        for _ in range(20):
            a1 = rhs(theta_next, velocity_next, tt)
            v2 = velocity_next + 0.5 * h * a1
            a2 = rhs(theta_next + 0.5 * h * velocity_next, v2, tt + 0.5 * h)
            v3 = velocity_next + 0.5 * h * a2
            a3 = rhs(theta_next + 0.5 * h * v2, v3, tt + 0.5 * h)
            v4 = velocity_next + h * a3
            a4 = rhs(theta_next + h * v3, v4, tt + h)
            theta_next += h * (velocity_next + 2 * v2 + 2 * v3 + v4) / 6
            velocity_next += h * (a1 + 2 * a2 + 2 * a3 + a4) / 6
            tt += h
            accelerations += [a1, a2, a3, a4]
        a1, a2, a3, a4 = (max(accelerations, key=abs),) * 4
        scale = dt * max(abs(a1), abs(a2), abs(a3), abs(a4), 1.0)
        assert abs(angle[n + 1] - theta_next) <= 1e-6 * scale * dt + 1e-10, (case.name, t)
        assert abs(velocity[n + 1] - velocity_next) <= 1e-5 * scale + 1e-10, (case.name, t)
        checked += 1
    assert checked >= 40
    if case.contact is not None:
        assert np.any(gaps > 0)  # the run pressed into the object


@pytest.mark.parametrize("field", ["stiffness", "alpha", "damping"])
@pytest.mark.parametrize("bad", [math.inf, math.nan, "1.0", None])
def test_exponential_parameters_must_be_finite_numbers(field, bad):
    values = {"stiffness": 0.1, "alpha": 1.0, "damping": 0.0, field: bad}
    with pytest.raises(SpecError, match=rf"^passive {field} must be a finite number, got "):
        ExponentialPassive("mcp", **values)


@pytest.mark.parametrize("field", ["A", "B", "C", "D", "E", "F", "damping"])
@pytest.mark.parametrize("bad", [-math.inf, math.nan, "0.1"])
def test_double_exponential_parameters_must_be_finite_numbers(field, bad):
    values = dict(zip("ABCDEF", MCP_SI, strict=True)) | {"damping": 0.0, field: bad}
    with pytest.raises(SpecError, match=rf"^passive {field} must be a finite number, got "):
        DoubleExponentialPassive("mcp", **values)


def test_rest_angle_search_covers_hyperextension():
    """The rest angle is searched in [−90°, 180°]: a fit resting at −80° is found."""
    a, b, c, d, e, f = 1.01, 0.05, 3.39, 0.05, 70.96 - 113.0, 13.68 - 113.0
    model = DoubleExponentialPassive.from_published("mcp", a, b, c, d, e, f)
    rest = math.degrees(model.rest_angle())
    assert rest == pytest.approx(33.0 - 113.0, abs=1.0)
    assert abs(float(model.moment(math.radians(rest)))) < 1e-12
    late = DoubleExponentialPassive.from_published("mcp", a, b, c, d, 70.96 + 140, 13.68 + 140)
    assert math.degrees(late.rest_angle()) == pytest.approx(173.0, abs=1.0)


_FINITE_POSITIVE, _FINITE_NONNEGATIVE = "must be finite and > 0, got", "must be finite and ≥ 0, got"


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: ElasticObject(radius=0.0), f"contact radius {_FINITE_POSITIVE} 0.0"),
        (lambda: ElasticObject(radius=-0.01), f"contact radius {_FINITE_POSITIVE} -0.01"),
        (lambda: ElasticObject(radius=math.inf), f"contact radius {_FINITE_POSITIVE} inf"),
        (lambda: ElasticObject(stiffness=-1.0), f"contact stiffness {_FINITE_NONNEGATIVE} -1.0"),
        (lambda: ElasticObject(damping=math.nan), f"contact damping {_FINITE_NONNEGATIVE} nan"),
        (lambda: IsometricHold(math.inf), "isometric crank_angle must be finite, got inf"),
    ],
)
def test_bad_contact_parameters_are_named_with_their_range(make, message):
    with pytest.raises(SpecError) as error:
        make()
    assert str(error.value) == message


def test_zero_stiffness_and_zero_damping_are_allowed_where_documented():
    assert ElasticObject(stiffness=0.0, damping=0.0).stiffness == 0.0
    # the isometric hold is rigid: it has no stiffness or damping to set
    assert IsometricHold(0.5).rigid
    with pytest.raises(TypeError):
        IsometricHold(0.5, stiffness=1.0)  # type: ignore[call-arg]


def test_base_contact_normal_kinematics_from_penetration():
    """A contact that only defines penetration gets (δ, ∇δ·lever) from the base class."""

    class Plane(ContactModel):  # δ = z − 0.01 (pressing up into a ceiling at 10 mm)
        stiffness, damping = 100.0, 0.0

        def penetration(self, position):
            position = np.asarray(position, dtype=float)
            normal = np.broadcast_to([0.0, 0.0, 1.0], position.shape).copy()
            return position[..., 2] - 0.01, normal

    plane = Plane()
    assert plane.bind(None) is plane
    depth, slope = plane.normal_kinematics(np.array([0.3, 0.0, 0.013]), np.array([1, 2, 0.5]))
    assert (depth, slope) == pytest.approx((0.003, 0.5))
    assert isinstance(depth, float) and isinstance(slope, float)
    with pytest.raises(NotImplementedError):
        ContactModel().penetration(np.zeros(3))


def test_fingertip_force_keeps_any_leading_shape():
    """(…, 3) in, (…, 3) out: one state, a run, a batch of runs."""
    obj = ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0)
    tip = np.array([0.0, 0.0, -0.018])  # δ = 2 mm, n = +z
    lever = np.array([0.0, 0.0, 0.5])  # dδ/dθ = 0.5 m/rad
    single = obj.fingertip_force(tip, lever, 2.0)  # δ̇ = 1 m/s: F = 2 + 1 = 3 N
    assert single.shape == (3,) and np.allclose(single, [0.0, 0.0, 3.0])
    grid = obj.fingertip_force(
        np.broadcast_to(tip, (2, 4, 3)), np.broadcast_to(lever, (2, 4, 3)), np.full((2, 4), -2.0)
    )
    assert grid.shape == (2, 4, 3) and np.allclose(grid[..., 2], 1.0)  # 2 − 1 N


def test_gap_uses_the_damping_even_for_a_soft_contact():
    soft = ElasticObject((0.0, 0.0), 0.02, 0.5, 0.1)  # c/k = 0.2 s
    assert soft.gap(0.002, -0.005) == pytest.approx(0.001)
    assert soft.force_magnitude(0.002, -0.005) == pytest.approx(0.5 * 0.002 - 0.1 * 0.005)


def test_free_motion_depth_is_negative_for_any_shape():
    depth, gradient = FreeMotion().penetration(np.ones((2, 5, 3)))
    assert depth.shape == (2, 5) and np.all(depth == -1.0)
    assert gradient.shape == (2, 5, 3) and not gradient.any()
    one_depth, one_gradient = FreeMotion().penetration([0.1, 0.2, 0.3])
    assert one_depth.shape == () and float(one_depth) == -1.0 and one_gradient.shape == (3,)


def test_friction_epsilon_must_be_positive():
    with pytest.raises(SpecError) as error:
        CrankFriction(1e-3, 1e-3, 0.0)
    assert str(error.value) == "friction epsilon must be > 0 rad/s"
    with pytest.raises(SpecError) as error:
        CrankFriction(viscous=-1e-3)
    assert str(error.value) == "friction viscous must be finite and ≥ 0, got -0.001"
    assert CrankFriction(0.0, 2e-3, 1.0).torque(1.0) == pytest.approx(2e-3 * math.tanh(1.0))


def test_no_force_at_the_surface_and_mixed_scalar_array_inputs():
    obj = ElasticObject((0.0, 0.0), 0.02, 1000.0, 1.0)
    assert obj.force_magnitude(0.0, 5.0) == 0.0  # touching, approaching: no force yet
    assert np.all(obj.force_magnitude(np.array([0.0, -1e-3]), np.array([5.0, 5.0])) == 0.0)
    mixed = obj.force_magnitude(0.002, np.array([1.0, -5.0]))  # kδ + cδ̇ = 2 + 1, 2 − 5 → 0
    assert np.allclose(mixed, [3.0, 0.0])


def test_off_axis_cylinder_depth_and_slope():
    """Centre (50, −30) mm, radius 20 mm; fingertip at (50, −45) mm: δ = 5 mm, n = +z."""
    obj = ElasticObject((0.05, -0.03), 0.02, 1000.0, 0.0)
    tip = np.array([0.05, 0.0, -0.045])
    depth, gradient = obj.penetration(tip)
    assert float(depth) == pytest.approx(0.005) and np.allclose(gradient, [0, 0, 1])
    many_depth, many_gradient = obj.penetration(np.stack([tip, tip]))
    assert np.allclose(many_depth, 0.005) and np.allclose(many_gradient, [0, 0, 1])
    assert obj.normal_kinematics(tip, np.array([0.2, 0.0, 0.7])) == pytest.approx((0.005, 0.7))


def test_touching_at_puts_the_object_ahead_of_the_fingertip(nominal_mechanism):
    mech = nominal_mechanism
    obj = ElasticObject.touching_at(mech, 1.0, radius=0.015, stiffness=1234.0)
    assert (obj.radius, obj.stiffness, obj.damping) == (0.015, 1234.0, 2.0)
    custom = ElasticObject.touching_at(mech, 1.0, 0.015, 1234.0, damping=7.5)
    assert (custom.stiffness, custom.damping) == (1234.0, 7.5)

    def depth(theta: float) -> float:
        return float(obj.penetration(mech.frame_position(mech.close(theta), "fingertip"))[0])

    assert abs(depth(1.0)) < 1e-12
    assert depth(1.02) > 0.0 > depth(0.98)  # flexing further presses into it


def test_exponential_torque_of_an_angle_array_at_one_velocity():
    model = ExponentialPassive("pip", 0.02, 1.5, 4e-3)
    got = model.torque(np.array([0.4, -0.2]), 2.0)
    assert np.allclose(got, [0.024442376, 0.02 * (math.exp(-0.3) - 1) + 0.008])


def test_rest_angle_is_only_searched_down_to_minus_90_degrees():
    """A fit resting at −120° (outside [−90°, 180°]) has no rest angle in the search range."""
    shifted = DoubleExponentialPassive.from_published(
        "mcp", 1.01, 0.05, 3.39, 0.05, 70.96 - 153.0, 13.68 - 153.0
    )
    with pytest.raises(ValueError):
        shifted.rest_angle()


def test_double_exponential_torque_of_one_angle_at_a_list_of_velocities():
    """A float angle with array-like speeds: one torque per speed. A = B = C = D = 1,
    E = F = 0, d = 0.5 at q = ln 2: M = (1/2 − 1) − (2 − 1) = −1.5 N·m, so the resisting
    torque is 1.5 + 0.5 q̇ = 1.5 and 2.5 N·m at q̇ = 0 and 2 rad/s."""
    model = DoubleExponentialPassive("pip", A=1.0, B=1.0, C=1.0, D=1.0, E=0.0, F=0.0, damping=0.5)
    assert np.allclose(model.torque(math.log(2.0), [0.0, 2.0]), [1.5, 2.5], rtol=1e-14)
    assert model.torque(math.log(2.0), 2.0) == pytest.approx(2.5, rel=1e-14)
