"""The compiled copies of the load laws, each checked directly at hand-picked points (issue 16).

``twin/tabulated_rk4.cpp`` carries its own copy of the crank friction (paper eq. 19), of the
penalty contact law and its gap, of the motor-torque profile and of the reduced equation of
motion; ``twin/closed_chain.cpp`` computes the θ-terms (I_eff, Γ, G, fingertip and lever).
Elsewhere they are checked through whole runs (test_load_laws, test_native); here each law
is called alone — the tabulated stage through its test entry point ``exo_tab_probe`` on a
hand-made table, the θ-terms through :class:`twin.native.NativeChain` — and compared with
:mod:`tests._oracles` or with a value computed here from the formula: the signs, the zero
branches (no Coulomb term, no contact channels, zero stiffness) and the thresholds (depth
and force at zero, the forced contact regimes, the table's ends).
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pinocchio as pin
import pytest
from _oracles import contact_oracle, friction_oracle, passive_oracle

from twin import native as native_stage

# channel order of the tabulated right-hand side (twin/tabulated.py)
INERTIA, GAMMA, GRAVITY, ELASTIC, DAMPING, DEPTH, SLOPE = range(7)


@pytest.fixture(scope="module")
def library() -> ctypes.CDLL:
    # the compiled library itself (built if missing; never a skip)
    lib = ctypes.CDLL(str(native_stage.build()))
    native_stage.declare_signatures(lib)
    return lib


class Table:
    """A hand-made table: ``cells`` cells of width ``step`` from ``low``, each channel a cubic
    c0 + c1 s + c2 s² + c3 s³ in s = θ − θ_k (the same in every cell unless given per cell)."""

    def __init__(
        self,
        library,
        channels: dict[int, tuple[float, ...]],
        *,
        n_channels: int = 7,
        cells: int = 2,
        low: float = 0.0,
        step: float = 0.5,
        friction: tuple[float, float, float] = (0.0, 0.0, 0.05),
        contact: tuple[float, float] = (0.0, 0.0),
        knots: tuple[tuple[float, float], ...] = (),
        per_cell: dict[tuple[int, int], tuple[float, ...]] | None = None,
    ) -> None:
        coefficients = np.zeros((cells, n_channels, 4))
        coefficients[:, INERTIA, 0] = 1.0
        for channel, cubic in channels.items():
            coefficients[:, channel, : len(cubic)] = cubic
        for (cell, channel), cubic in (per_cell or {}).items():
            coefficients[cell, channel, :] = 0.0
            coefficients[cell, channel, : len(cubic)] = cubic
        self.coefficients = np.ascontiguousarray(coefficients)
        times = np.ascontiguousarray([t for t, _ in knots] or [0.0], dtype=float)
        torques = np.ascontiguousarray([u for _, u in knots] or [0.0], dtype=float)
        points = np.zeros(1)
        split = np.zeros(1, dtype=np.int64)
        self._keep = (times, torques, points, split)
        self.library = library
        self.low, self.high = low, low + cells * step
        self.handle = library.exo_tab_create(
            self.coefficients.ctypes.data,
            cells,
            n_channels,
            low,
            self.high,
            step,
            *friction,
            *contact,
            times.ctypes.data,
            torques.ctypes.data,
            len(knots),
            points.ctypes.data,
            0,
            split.ctypes.data,
            0,
        )
        assert self.handle

    def probe(
        self, theta: float, v: float, tau: float, regime: int = -1, t: float = 0.0
    ) -> tuple[float, float, float, float]:
        """(θ̈ [rad/s²], power [W], gap [m], τ_m(t) [N·m]) from the compiled stage."""
        out = (ctypes.c_double * 4)(*[math.nan] * 4)
        code = self.library.exo_tab_probe(self.handle, theta, v, tau, regime, t, out)
        assert code == 0, f"θ = {theta} is outside the table"
        return tuple(out)

    def outside(self, theta: float) -> bool:
        out = (ctypes.c_double * 4)()
        return self.library.exo_tab_probe(self.handle, theta, 0.0, 0.0, -1, 0.0, out) == 1

    def __del__(self) -> None:
        if getattr(self, "handle", None):
            self.library.exo_tab_destroy(self.handle)


def contact_load(k: float, c: float, depth: float, slope: float, v: float) -> float:
    """Generalized contact load F dδ/dθ [N·m] from the oracle's cylinder law.

    The fingertip is put at depth δ inside a cylinder of radius 1 cm, moving along the inward
    normal at δ̇ = (dδ/dθ) θ̇; the oracle's force along that normal times dδ/dθ.
    """
    radius = 0.01
    tip = np.array([radius - depth, 0.0, 0.0])  # normal n = −x, depth = r − |p − c|
    tip_velocity = np.array([-slope * v, 0.0, 0.0])  # n · ṗ = slope θ̇
    force = contact_oracle(("cylinder", (0.0, 0.0), radius, k, c), tip, tip_velocity)
    return float(-force[0]) * slope


# ------------------------------------------------------------------ equation of motion
def test_reduced_equation_of_motion_and_its_signs(library):
    # θ̈ = (τ_m − τ_loads − Γ θ̇² − G) / I_eff: I = 2e-4, Γ = 3e-5, G = 0.01, τ_m = 0.05
    table = Table(library, {INERTIA: (2e-4,), GAMMA: (3e-5,), GRAVITY: (0.01,)})
    for v in (0.0, 2.0, -2.0):
        a, power, _, _ = table.probe(0.3, v, 0.05)
        assert a == pytest.approx((0.05 - 3e-5 * v * v - 0.01) / 2e-4, rel=1e-13)
        assert power == pytest.approx(0.05 * v, rel=1e-13)  # θ̇ τ_m: no dissipative load
    # θ̈ at θ̇ = 2: (0.05 − 1.2e-4 − 0.01)/2e-4 = 199.4 rad/s², written out
    assert table.probe(0.3, 2.0, 0.05)[0] == pytest.approx(199.4, rel=1e-12)
    # gravity G > 0 resists a positive motor torque; a negative one adds to it
    assert table.probe(0.3, 0.0, 0.0)[0] == pytest.approx(-50.0, rel=1e-13)
    assert table.probe(0.3, 0.0, -0.01)[0] == pytest.approx(-100.0, rel=1e-13)


def test_cells_are_cubics_in_the_local_coordinate(library):
    # inertia 1e-4 (1 + s + s² + s³) in every cell; a gravity of 0.02 in cell 0, 0.03 in cell 1
    table = Table(
        library,
        {INERTIA: (1e-4, 1e-4, 1e-4, 1e-4)},
        per_cell={(0, GRAVITY): (0.02,), (1, GRAVITY): (0.03, 0.01)},
    )
    # θ = 0.2 in cell 0 (s = 0.2); θ = 0.8 in cell 1 (s = 0.3)
    i0 = 1e-4 * (1 + 0.2 + 0.04 + 0.008)
    assert table.probe(0.2, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.02) / i0, rel=1e-13)
    i1 = 1e-4 * (1 + 0.3 + 0.09 + 0.027)
    g1 = 0.03 + 0.01 * 0.3
    assert table.probe(0.8, 0.0, 0.1)[0] == pytest.approx((0.1 - g1) / i1, rel=1e-13)
    # the high end itself belongs to the last cell (s = 0.5), the low end to the first
    i_end = 1e-4 * (1 + 0.5 + 0.25 + 0.125)
    assert table.probe(1.0, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.035) / i_end, rel=1e-13)
    assert table.probe(0.0, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.02) / 1e-4, rel=1e-13)
    # within 1e-12 rad of an end it is still the end cell; beyond it, outside the table
    assert table.probe(1.0 + 5e-13, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.035) / i_end, rel=1e-9)
    assert table.probe(-5e-13, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.02) / 1e-4, rel=1e-9)
    # below the low end, the cell index truncates toward zero as Python's int() does (the
    # Python stage): less than one cell below, the first cell's cubic is extended
    assert table.probe(-1e-9, 0.0, 0.1)[0] == pytest.approx((0.1 - 0.02) / 1e-4, rel=1e-8)
    for theta in (1.0 + 1e-9, -0.6, 2.0, -3.0, math.nan, math.inf, -math.inf):
        assert table.outside(theta), theta


# ------------------------------------------------------------------ crank friction
@pytest.mark.parametrize(
    ("b", "fc", "eps"),
    [(0.002, 0.0, 0.05), (0.0, 0.004, 0.05), (0.002, 0.004, 0.02), (1e-3, 0.01, 0.5)],
)
@pytest.mark.parametrize("v", [0.0, 0.01, -0.01, 0.3, -0.3, 5.0])
def test_crank_friction_is_the_oracle_law(library, b, fc, eps, v):
    # τ_fric = b θ̇ + f_c tanh(θ̇/ε), subtracted from τ_m: θ̈ = (τ_m − τ_fric)/I with I = 1
    table = Table(library, {}, friction=(b, fc, eps))
    a, power, _, _ = table.probe(0.4, v, 0.02)
    expected = friction_oracle((b, fc, eps), v)
    assert a == pytest.approx(0.02 - expected, rel=1e-13, abs=1e-16)
    assert power == pytest.approx((0.02 - expected) * v, rel=1e-13, abs=1e-16)


def test_crank_friction_opposes_the_motion_and_is_odd(library):
    table = Table(library, {}, friction=(0.002, 0.004, 0.05))
    # θ̇ = +0.05 rad/s: 0.002·0.05 + 0.004·tanh(1) = 1e-4 + 0.004·0.761594... N·m
    load = 1e-4 + 0.004 * 0.7615941559557649
    assert table.probe(0.4, 0.05, 0.0)[0] == pytest.approx(-load, rel=1e-13)
    assert table.probe(0.4, -0.05, 0.0)[0] == pytest.approx(load, rel=1e-13)
    assert table.probe(0.4, 0.0, 0.0)[0] == 0.0
    # the power of friction alone is −τ_fric θ̇ ≤ 0 in both directions
    for v in (0.05, -0.05, 3.0, -3.0):
        assert table.probe(0.4, v, 0.0)[1] < 0.0


# ------------------------------------------------------------------ passive (tabulated)
@pytest.mark.parametrize(
    "spec",
    [
        ("exp", "mcp", 0.0016, 3.2, 0.003),
        ("dexp", "pip", 0.03, 4.0, 0.02, 3.0, 0.6, 1.2, 0.002),
    ],
)
@pytest.mark.parametrize(("q", "v"), [(0.0, 0.0), (0.5, 0.7), (1.2, -0.4), (-0.3, 1.5)])
def test_passive_channels_enter_as_a_resisting_torque(library, spec, q, v):
    # one human joint with B_j = 1: the elastic channel is τ_pass(q, 0), the damping channel
    # d; the stage subtracts τ_pass(q, 0) + d θ̇ = the oracle's τ_pass(q, q̇)
    elastic = passive_oracle(spec, q, 0.0)
    table = Table(library, {ELASTIC: (elastic,), DAMPING: (spec[-1],)})
    a, _, _, _ = table.probe(0.7, v, 0.1)
    assert a == pytest.approx(0.1 - passive_oracle(spec, q, v), rel=1e-13, abs=1e-16)


# ------------------------------------------------------------------ penalty contact
K, C = 2500.0, 3.0  # N/m, N·s/m


@pytest.mark.parametrize(
    ("depth", "slope", "v"),
    [
        (0.002, 0.015, 0.0),  # pressed, at rest: F = k δ
        (0.002, 0.015, 1.0),  # pressing further: F = k δ + c δ̇
        (0.002, 0.015, -1.0),  # pulling out slowly: F still > 0
        (0.002, 0.015, -200.0),  # pulling out fast: k δ + c δ̇ < 0 → no pull
        (-0.001, 0.015, 1.0),  # not touching → 0
        (0.0, 0.015, 1.0),  # at the surface (δ = 0) → 0
        (0.003, -0.01, 0.5),  # the depth shrinking with θ: δ̇ < 0 when θ̇ > 0
    ],
)
def test_contact_load_is_the_oracle_force_times_the_lever(library, depth, slope, v):
    table = Table(library, {DEPTH: (depth,), SLOPE: (slope,)}, contact=(K, C))
    a, power, _, _ = table.probe(0.3, v, 0.0)
    load = contact_load(K, C, depth, slope, v)
    assert a == pytest.approx(-load, rel=1e-13, abs=1e-16)
    assert power == pytest.approx(-load * v, rel=1e-13, abs=1e-16)


def test_contact_force_hand_computed_and_its_thresholds(library):
    table = Table(library, {DEPTH: (0.002,), SLOPE: (0.015,)}, contact=(K, C))
    # F = 2500·0.002 + 3·0.015·1 = 5.045 N; load F δ' = 0.075675 N·m pushes θ̈ negative
    assert table.probe(0.3, 1.0, 0.0)[0] == pytest.approx(-0.075675, rel=1e-13)
    # the force is zero exactly where k δ + c δ' θ̇ = 0: θ̇* = −5/0.045 = −111.1 rad/s
    v_zero = -K * 0.002 / (C * 0.015)
    assert table.probe(0.3, v_zero * 0.999, 0.0)[0] < 0.0  # still pushing
    assert table.probe(0.3, v_zero * 1.001, 0.0)[0] == 0.0  # would pull: no force


def test_forced_contact_regimes(library):
    # regime 1 (a contact phase being integrated): k δ + c δ̇ acts even when it is ≤ 0 or
    # the depth is ≤ 0 (the penalty continues smoothly across the event); regime 0: none
    for depth, v in ((-0.001, 1.0), (0.002, -200.0), (0.002, 1.0)):
        table = Table(library, {DEPTH: (depth,), SLOPE: (0.015,)}, contact=(K, C))
        force = K * depth + C * 0.015 * v
        assert table.probe(0.3, v, 0.0, regime=1)[0] == pytest.approx(-force * 0.015, rel=1e-13)
        assert table.probe(0.3, v, 0.0, regime=0)[0] == 0.0
    # regime −1 decides from the state: the same as the oracle
    table = Table(library, {DEPTH: (0.002,), SLOPE: (0.015,)}, contact=(K, C))
    assert table.probe(0.3, 1.0, 0.0, regime=-1)[0] == pytest.approx(
        -contact_load(K, C, 0.002, 0.015, 1.0), rel=1e-13
    )


def test_without_contact_channels_there_is_no_contact_and_no_gap(library):
    # five channels: no depth/slope, the contact parameters are never read
    table = Table(library, {}, n_channels=5, contact=(K, C))
    a, _, gap, _ = table.probe(0.3, 1.0, 0.01, regime=1)
    assert a == pytest.approx(0.01, rel=1e-13) and gap == -1.0


@pytest.mark.parametrize(
    ("k", "c", "depth", "slope", "v", "expected"),
    [
        (K, C, 0.002, 0.015, 1.0, 0.002),  # approaching: δ + (c/k) δ̇ > δ → δ
        (K, C, 0.002, 0.015, -1.0, 0.002 - 3.0 / 2500.0 * 0.015),  # receding: the earlier
        (K, C, -0.001, 0.015, -10.0, -0.001 - 3.0 / 2500.0 * 0.15),  # zero of k δ + c δ̇
        (0.0, C, 0.002, 0.015, -1.0, 0.002),  # no stiffness: the depth itself
        (K, 0.0, 0.002, 0.015, -1.0, 0.002),  # no damping: the depth itself
    ],
)
def test_gap_hand_computed(library, k, c, depth, slope, v, expected):
    # g = min(δ, δ + (c/k) δ'θ̇) (ContactModel.gap): the force k δ + c δ̇ changes sign at g = 0
    table = Table(library, {DEPTH: (depth,), SLOPE: (slope,)}, contact=(k, c))
    assert table.probe(0.3, v, 0.0)[2] == pytest.approx(expected, rel=1e-13, abs=1e-18)


# ------------------------------------------------------------------ motor-torque profile
@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (-0.01, 0.0),  # before the first knot
        (0.0, 0.0),
        (0.05, 0.015),  # ramp 0 → 0.03 N·m over 0.1 s
        (0.1, 0.03),
        (0.2, 0.03),  # hold
        (0.25, 0.015),  # release over 0.1 s
        (0.3, 0.0),  # the last knot
        (0.31, 0.0),  # after it
    ],
)
def test_motor_torque_profile_interpolates_the_knots(library, t, expected):
    knots = ((0.0, 0.0), (0.1, 0.03), (0.2, 0.03), (0.3, 0.0))
    table = Table(library, {}, knots=knots)
    assert table.probe(0.3, 0.0, 0.0, t=t)[3] == pytest.approx(expected, rel=1e-12, abs=1e-18)


def test_a_profile_step_takes_the_right_value_and_no_knots_mean_no_torque(library):
    # two knots at the same time (a step 0 → 0.02 N·m at 0.1 s): the later value at the tie
    step = Table(library, {}, knots=((0.0, 0.0), (0.1, 0.0), (0.1, 0.02), (0.2, 0.02)))
    assert step.probe(0.3, 0.0, 0.0, t=0.1)[3] == 0.02
    assert step.probe(0.3, 0.0, 0.0, t=0.2)[3] == 0.02  # the last knot's own value
    assert step.probe(0.3, 0.0, 0.0, t=0.0999)[3] == 0.0
    assert Table(library, {}).probe(0.3, 0.0, 0.0, t=0.1)[3] == 0.0


# ------------------------------------------------------------------ closed_chain.cpp
@pytest.fixture(scope="module")
def chain(nominal_mechanism):
    model = pin.Model(nominal_mechanism.model)
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    return model, native_stage.NativeChain(model, nominal_mechanism, 0.2)


def _terms(chain, mech, theta: float) -> dict[str, np.ndarray]:
    _, compiled = chain
    code, out = compiled.terms(theta, mech.close(theta), 1e-12)
    assert code == 0
    names = ("q", "B", "dB", "A", "M", "scalars", "tip", "lever", "g", "bias", "J", "payload")
    blocks = {name: out[s] for name, s in zip(names, compiled.layout.slices, strict=True)}
    blocks["inertia"], blocks["gamma"], blocks["gravity"] = blocks["scalars"][1:4]
    return blocks


def _potential(model, q: np.ndarray) -> float:
    data = model.createData()
    return float(pin.computePotentialEnergy(model, data, q))


@pytest.mark.parametrize("theta", [0.15, 0.6, 1.1])
def test_compiled_theta_terms_are_the_lagrangian_ones(nominal_mechanism, chain, theta):
    """I_eff = Bᵀ M B (a fresh CRBA), G = dV/dθ, Γ = ½ dI_eff/dθ, lever = d(tip)/dθ.

    For the one-DoF reduced model, KE = ½ I_eff(θ) θ̇², so Lagrange gives
    I_eff θ̈ + ½ I_eff' θ̇² + dV/dθ = τ: Γ and G follow from I_eff and the potential by
    central differences along the closed configurations (h = 1e-5 rad).
    """
    model, _ = chain
    mech = nominal_mechanism
    terms = _terms(chain, mech, theta)
    q = mech.close(theta)
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    B = mech.motion_direction(q)
    assert terms["inertia"] == pytest.approx(float(B @ M @ B), rel=1e-10)
    assert terms["inertia"] > 0.0
    h = 1e-5
    q_plus, q_minus = mech.close(theta + h, q), mech.close(theta - h, q)
    dV = (_potential(model, q_plus) - _potential(model, q_minus)) / (2 * h)
    assert terms["gravity"] == pytest.approx(dV, rel=1e-6, abs=1e-9)
    i_plus = _terms(chain, mech, theta + h)["inertia"]
    i_minus = _terms(chain, mech, theta - h)["inertia"]
    assert terms["gamma"] == pytest.approx(0.5 * (i_plus - i_minus) / (2 * h), rel=1e-5, abs=1e-12)
    tip = mech.contact_frame
    lever = (mech.frame_position(q_plus, tip) - mech.frame_position(q_minus, tip)) / (2 * h)
    np.testing.assert_allclose(terms["tip"], mech.frame_position(q, tip), atol=1e-12)
    np.testing.assert_allclose(terms["lever"], lever, rtol=1e-6, atol=1e-10)


def test_compiled_gravity_torque_sign_and_zero_gravity(nominal_mechanism):
    # flipping gravity flips G; without gravity G = 0 and I_eff is unchanged
    mech = nominal_mechanism
    values = {}
    for name, g in (("down", -9.81), ("up", 9.81), ("none", 0.0)):
        model = pin.Model(mech.model)
        model.gravity.linear = np.array([0.0, 0.0, g])
        values[name] = _terms((model, native_stage.NativeChain(model, mech, 0.2)), mech, 0.6)
    assert values["down"]["gravity"] != 0.0
    assert values["up"]["gravity"] == pytest.approx(-values["down"]["gravity"], rel=1e-12)
    assert values["none"]["gravity"] == 0.0
    assert values["none"]["inertia"] == pytest.approx(values["down"]["inertia"], rel=1e-14)
    # V = −m gᵀ c summed over links: dV/dθ with the gravity of the "down" model, by hand
    model = pin.Model(mech.model)
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    h = 1e-5
    q = mech.close(0.6)
    q_plus, q_minus = mech.close(0.6 + h, q), mech.close(0.6 - h, q)

    def heights(qq):  # Σ m_i g z_i over the links' own centres of mass [J]
        data = model.createData()
        pin.forwardKinematics(model, data, qq)
        return sum(
            model.inertias[i].mass * 9.81 * (data.oMi[i].act(model.inertias[i].lever))[2]
            for i in range(1, model.njoints)
        )

    assert values["down"]["gravity"] == pytest.approx(
        (heights(q_plus) - heights(q_minus)) / (2 * h), rel=1e-6
    )
