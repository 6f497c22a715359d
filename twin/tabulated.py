"""Tabulated twin: every θ-only term sampled once on a uniform grid, then interpolated.

q(θ), B, dB/dθ, I_eff, Γ, G, the fingertip position and lever J_ce B, the passive lever
arms and the operators that map loads to loop multipliers depend on the crank angle alone
(docs/model/reduced-dynamics.md). They are computed once per fitted device with the direct
model and stored
as piecewise cubics on a uniform grid: cubic Hermite where the exact derivative is known
(q with B, B with dB/dθ, I_eff with 2Γ, the fingertip with J_ce B), not-a-knot splines
otherwise. Evaluating the right-hand side then costs a few floating-point operations.

A fully rotating crank (:attr:`Mechanism.period <twin.mechanism.Mechanism.period>`) gets a
periodic table: one turn [θ0, θ0 + 2π] is tabulated and θ is wrapped into it (q is shifted
back by the whole turns of each revolute joint), so a run may turn the crank any number of
times. URDF joint damping enters the damping channel D(θ) as Σ_j d_j B_j²; URDF joint
Coulomb friction adds one channel B_j per such joint. The compiled loop
(:mod:`twin.tabulated_compiled`) runs both.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline

from .contact import ContactModel
from .exceptions import SpecError
from .friction import CrankFriction
from .passive import has_builtin_law

if TYPE_CHECKING:  # the direct model builds tables; the table never builds a model
    from .dynamics import ReducedDynamics

__all__ = ["TabulatedDynamics"]


def _coefficients(poly) -> np.ndarray:
    """Local power coefficients (cells, 4, channels) with value = Σ c_m s^m, s = θ − θ_k."""
    c = np.asarray(poly.c)  # (4, cells, ...) highest power first
    c = c.reshape(4, c.shape[1], -1)
    return np.ascontiguousarray(c[::-1].transpose(1, 0, 2))


def _separable_torque(model, angles: np.ndarray) -> np.ndarray:
    """Elastic part τ(q, 0) [N·m] of a custom passive law at ``angles`` [rad].

    Raises:
        SpecError: The law is not τ(q, q̇) = τ(q, 0) + d q̇ with d = ``model.damping`` (the
            table bakes exactly that form): such a law needs the direct model.
    """
    zero = np.zeros_like(angles)
    elastic = np.asarray(model.torque(angles, zero), dtype=float)
    damping = float(getattr(model, "damping", 0.0))
    for speed in (-2.0, 1.0):
        moving = np.asarray(model.torque(angles, zero + speed), dtype=float)
        if not np.allclose(moving - elastic, damping * speed, rtol=1e-9, atol=1e-12):
            raise SpecError(
                f"the passive law {type(model).__name__} at {model.joint!r} is not "
                f"elastic(q) + damping·q̇ with damping = {damping!r} N·m·s/rad, so it cannot be "
                "tabulated: simulate the direct model (simulate(ReducedDynamics(...), ...)) "
                "or give the law that form"
            )
    return elastic


class TabulatedDynamics:
    """Interpolated θ-only terms of a :class:`~twin.dynamics.ReducedDynamics`.

    Args:
        dynamics: The direct model the tables are computed from (its loads are reused).
        theta_range: Crank interval to tabulate [rad]; the reachable range by default.
        points: Grid points (uniform).

    Attributes:
        grid: Crank angles of the samples [rad].
    """

    def __init__(
        self,
        dynamics: ReducedDynamics,
        theta_range: tuple[float, float] | None = None,
        points: int = 1025,
    ):
        if points < 8:
            raise SpecError(f"a table needs at least 8 points, got {points}")
        self.dynamics = dynamics
        self.mechanism = mech = dynamics.mechanism
        reachable = mech.reachable_range()
        #: Whether θ is wrapped into one tabulated crank turn (a fully rotating crank).
        self.periodic = theta_range is None and mech.period is not None
        if self.periodic and mech.period is not None:
            theta_range = (mech.reference_angle, mech.reference_angle + float(mech.period))
        low, high = theta_range if theta_range is not None else reachable
        if not (reachable[0] - 1e-9 <= low < high <= reachable[1] + 1e-9):
            raise SpecError(
                f"table range [{low:.4f}, {high:.4f}] rad is not inside the reachable range "
                f"[{reachable[0]:.4f}, {reachable[1]:.4f}] rad"
            )
        self.theta_range = (float(low), float(high))
        self._period = float(high - low) if self.periodic else 0.0
        self.grid = np.linspace(low, high, points)
        self._step = float(self.grid[1] - self.grid[0])
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        dyn, mech = self.dynamics, self.mechanism
        dyn.reset()
        samples = []
        q = None
        for theta in self.grid:
            terms = dyn.theta_terms(theta, q)
            samples.append(terms)
            q = None  # warm start + predictor from the previous sample
        dyn.reset()
        grid = self.grid
        stack = np.array
        q_grid = stack([t.q for t in samples])
        direction = stack([t.motion_direction for t in samples])
        direction_derivative = stack([t.motion_direction_derivative for t in samples])
        inertia = stack([t.effective_inertia for t in samples])
        gamma = stack([t.velocity_coefficient for t in samples])
        gravity = stack([t.gravity_torque for t in samples])
        tip = stack([t.fingertip_position for t in samples])
        lever = stack([t.fingertip_lever for t in samples])
        human_angles = stack([t.human_angles for t in samples]).reshape(len(grid), -1)
        human_directions = stack([t.human_directions for t in samples]).reshape(len(grid), -1)
        self.closure_residual_max = float(max(t.closure_residual for t in samples))

        # passive loads folded into θ-only channels: P(θ) elastic, D(θ) damping
        elastic = np.zeros(len(grid))
        damping = np.zeros(len(grid))
        n_h = len(mech.human_joints)
        joint_elastic_grid = np.zeros((len(grid), n_h))  # τ_i(q_i(θ), 0) per human joint
        joint_damping_grid = np.zeros((len(grid), n_h))  # d_i B_i: τ_i's part per unit θ̇
        for slot, model in zip(dyn._passive_slots, dyn.passive, strict=True):
            angles = human_angles[:, slot]
            if has_builtin_law(model):
                joint_elastic = model.elastic_torque(angles)
            else:  # a custom law is tabulated iff it is elastic(q) + d q̇ with d = .damping
                joint_elastic = _separable_torque(model, angles)
            elastic += human_directions[:, slot] * joint_elastic
            joint_elastic_grid[:, slot] += joint_elastic
            joint_damping_grid[:, slot] += model.damping * human_directions[:, slot]
            damping += model.damping * human_directions[:, slot] ** 2
        damping += (direction**2) @ mech.joint_damping  # URDF joint damping Σ d_j B_j²
        channels = [inertia, gamma, gravity, elastic, damping]
        self._with_contact = dyn.has_contact
        if dyn.has_contact:
            depth, gradient = dyn.contact.penetration(tip)
            if dyn.contact.rigid:  # the rigid stop's gap runs along the path (crank angle)
                depth = dyn.contact.crank_depth(grid)
            channels += [depth, (gradient * lever).sum(axis=1)]
        #: (channel, f_j) of each joint with URDF Coulomb friction: its B_j is tabulated.
        self._friction_channels = []
        for index, coulomb in dyn._friction_pairs:
            self._friction_channels.append((len(channels), coulomb))
            channels.append(direction[:, index])
        #: Whether the compiled tabulated loop cannot run this table: never since it wraps θ
        #: (periodic tables) and has the joint Coulomb-friction channels (kept for callers).
        self.needs_python_loop = False
        self._rhs_channels = len(channels)

        if self.periodic:
            self._winding = mech.wind(np.zeros(mech.nq), 1)
        if mech.nq == mech.nv:
            self._q = CubicHermiteSpline(grid, q_grid, direction, axis=0)
        else:
            self._q = CubicSpline(grid, q_grid, axis=0)
        self._direction = CubicHermiteSpline(grid, direction, direction_derivative, axis=0)
        self._tip = CubicHermiteSpline(grid, tip, lever, axis=0)
        self._lever = CubicSpline(grid, lever, axis=0)
        inertia_poly = CubicHermiteSpline(grid, inertia, 2.0 * gamma)
        rest = CubicSpline(grid, np.stack(channels[1:], axis=1), axis=0)
        coefficients = np.concatenate([_coefficients(inertia_poly), _coefficients(rest)], axis=2)
        self._rhs_coefficients = coefficients  # (cells, 4, channels)
        self._rhs_table = [tuple(cell.T.ravel().tolist()) for cell in coefficients]
        self._stage = self._make_stage()
        self._acceleration = self._make_acceleration()
        # gravity potential as the integral of the interpolated G (the ODE's own potential)
        self._potential = CubicSpline(grid, gravity).antiderivative()

        # loop multipliers: λ = Λ_a θ̈ + Λ_v θ̇² + Λ_g − Λ_θ (τ_m − τ_fric) + Σ Λ_i τ_i
        #   + Σ Λ_j τ_j (URDF joint dissipation) + Λ_ce f_tip
        self._dissipative_joints = np.flatnonzero(
            (mech.joint_damping != 0) | (mech.joint_friction != 0)
        ).tolist()
        operators = []
        nv = mech.nv
        for terms in samples:
            pinv = np.linalg.pinv(terms.constraint_jacobian.T)  # (m, nv)
            M, B = terms.mass_matrix, terms.motion_direction
            columns = [
                M @ B,
                terms.velocity_bias,
                terms.gravity_vector,
                np.eye(nv)[mech.independent_index],
            ]
            columns += [np.eye(nv)[i] for i in mech.human_joint_indices]
            columns += [np.eye(nv)[i] for i in self._dissipative_joints]
            if dyn.has_contact:
                columns += list(terms.fingertip_jacobian)  # rows of J_ce = columns of J_ceᵀ
            operators.append(pinv @ np.stack(columns, axis=1))
        self._operators = CubicSpline(grid, np.array(operators), axis=0)
        # the same operators with the table's passive loads folded in (θ-only): columns
        # Λ_a, Λ_v, Λ_g + Σ Λ_i τ_i(q_i, 0), Λ_θ, Σ Λ_i d_i B_i (per unit θ̇), the URDF
        # dissipation columns and Λ_ce: what cuff_forces evaluates (fewer channels)
        ops = np.array(operators)  # (points, m, k)
        human = ops[:, :, 4 : 4 + n_h]
        folded = [
            ops[:, :, 0],
            ops[:, :, 1],
            ops[:, :, 2] + np.einsum("pmi,pi->pm", human, joint_elastic_grid),
            ops[:, :, 3],
            np.einsum("pmi,pi->pm", human, joint_damping_grid),
        ]
        rest = ops[:, :, 4 + n_h :]
        self._folded_operators = CubicSpline(
            grid, np.concatenate([np.stack(folded, axis=-1), rest], axis=-1), axis=0
        )
        #: Their cells for the compiled products (twin.tabulated_compiled.cuff_forces).
        self._compiled_operators: tuple | None = None

    # ------------------------------------------------------------------ scalar fast path
    def _make_acceleration(self):
        """The scalar θ̈(θ, θ̇, τ_m) [rad/s²]: the integrator's stage without its power."""
        stage = self._stage

        def acceleration(
            theta: float, theta_dot: float, motor_torque: float, contact_active: bool | None = None
        ) -> float:
            return stage(theta, theta_dot, motor_torque, contact_active)[0]

        return acceleration

    def _make_stage(self):
        """The integrator's stage: (θ̈ [rad/s²], power of the non-conservative loads [W]).

        The one scalar evaluation of the tabulated right-hand side (every constant bound as a
        local: the hot path; :meth:`acceleration` is its first half). The power is
        θ̇ (τ_m − τ_fric − τ_pass − τ_ext), the integrand of the work balance. Subclassed
        friction and contact laws are asked for their own force (as the direct model does).
        """
        table = self._rhs_table
        low, high = self.theta_range
        inverse_step, step = 1.0 / self._step, self._step
        last = len(table) - 1
        friction = self.dynamics.friction
        viscous, coulomb, epsilon = friction.viscous, friction.coulomb, friction.epsilon
        with_contact = self._with_contact
        joint_friction = [(4 * channel, f) for channel, f in self._friction_channels]
        inverse_epsilon = 1.0 / epsilon
        period = self._period
        contact = self.dynamics.contact
        stiffness, damping_c = contact.stiffness, contact.damping
        custom_friction = None  # subclasses with their own law are asked for it
        if type(friction).torque is not CrankFriction.torque:
            custom_friction = friction.torque
        custom_contact = None
        if type(contact).force_magnitude is not ContactModel.force_magnitude:
            custom_contact = contact.force_magnitude
        tanh = math.tanh
        theta_range = self.theta_range

        def stage(
            theta: float, theta_dot: float, motor_torque: float, contact_active: bool | None
        ) -> tuple[float, float]:
            if period and not low <= theta < high:
                theta = low + (theta - low) % period
            index = int((theta - low) * inverse_step)
            if index < 0 or index > last:
                if not low - 1e-12 <= theta <= high + 1e-12:
                    raise OutOfTable(theta, theta_range)
                index = 0 if index < 0 else last
            s = theta - (low + index * step)
            c = table[index]
            if custom_friction is not None:
                load = float(custom_friction(theta_dot))
            else:
                load = viscous * theta_dot + (
                    coulomb * tanh(theta_dot / epsilon) if coulomb else 0.0
                )
            load += (
                c[12]
                + s * (c[13] + s * (c[14] + s * c[15]))
                + (c[16] + s * (c[17] + s * (c[18] + s * c[19]))) * theta_dot
            )
            if with_contact and contact_active is not False:
                depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]))
                if custom_contact is not None:  # the subclass's own law decides
                    slope = c[24] + s * (c[25] + s * (c[26] + s * c[27]))
                    load += float(custom_contact(depth, slope * theta_dot)) * slope
                elif depth > 0.0 or contact_active:
                    slope = c[24] + s * (c[25] + s * (c[26] + s * c[27]))
                    force = stiffness * depth + damping_c * slope * theta_dot
                    if force > 0.0 or contact_active:
                        load += force * slope
            for k, f in joint_friction:
                b = c[k] + s * (c[k + 1] + s * (c[k + 2] + s * c[k + 3]))
                load += b * f * tanh(b * theta_dot * inverse_epsilon)
            net = motor_torque - load
            conservative = (c[4] + s * (c[5] + s * (c[6] + s * c[7]))) * theta_dot * theta_dot + (
                c[8] + s * (c[9] + s * (c[10] + s * c[11]))
            )
            return (net - conservative) / (
                c[0] + s * (c[1] + s * (c[2] + s * c[3]))
            ), net * theta_dot

        return stage

    def closure_residual_along(self, theta) -> np.ndarray:
        """Loop gap of the interpolated q(θ) in θ's table cell [m], vectorised over θ [rad].

        The interpolated configuration's gap depends on θ alone: it vanishes at the grid
        nodes and peaks mid-cell. Φ is evaluated once per table at every cell's midpoint and
        each θ reads its cell's value (a per-cell bound, the largest gap in that cell up to
        the interpolation error's shape), wrapped into the turn for a periodic table.
        """
        if getattr(self, "_cell_residual", None) is None:
            middles = 0.5 * (self.grid[:-1] + self.grid[1:])
            q = self.configuration(middles)
            self._cell_residual = np.array([self.mechanism.closure_residual(row) for row in q])
        low = self.theta_range[0]
        theta = self._wrap(np.asarray(theta, dtype=float))
        cells = len(self._cell_residual)
        index = np.clip(((theta - low) / self._step).astype(int), 0, cells - 1)
        return self._cell_residual[index]

    def gravity_potential(self, theta) -> np.ndarray:
        """Gravity potential ∫ G dθ from the table's low end [J] (…), vectorised."""
        return self._potential(self._wrap(np.asarray(theta, dtype=float)))

    def contact_slope(self, theta: float) -> float:
        """dδ/dθ at θ [m/rad] (interpolated; 0 without contact)."""
        if not self._with_contact:
            return 0.0
        return float(self.rhs_channels(np.asarray(theta, dtype=float))[..., 6])

    def effective_inertia(self, theta: float) -> float:
        """I_eff at θ [kg·m²] (interpolated)."""
        return float(self.rhs_channels(np.asarray(theta, dtype=float))[..., 0])

    def contact_gap(self, theta: float, theta_dot: float) -> float:
        """Contact gap g = min(δ, δ + (c/k) δ̇) [m]: the contact force acts iff g > 0."""
        if not self._with_contact:
            return -1.0
        low = self.theta_range[0]
        if self._period:
            theta = low + (theta - low) % self._period
        index = min(max(int((theta - low) / self._step), 0), len(self._rhs_table) - 1)
        s = theta - (low + index * self._step)
        c = self._rhs_table[index]
        depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]))
        slope = c[24] + s * (c[25] + s * (c[26] + s * c[27]))
        return self.dynamics.contact.gap(depth, slope * theta_dot)

    def acceleration(
        self,
        theta: float,
        theta_dot: float,
        motor_torque: float,
        contact_active: bool | None = None,
    ) -> float:
        """Crank acceleration θ̈ [rad/s²] at θ [rad], θ̇ [rad/s], τ_m [N·m] (interpolated).

        ``contact_active`` forces the contact regime (the integrator does so on either side
        of a contact event); ``None`` decides from the state.

        Raises:
            OutOfTable: θ outside the tabulated range.
        """
        return self._acceleration(theta, theta_dot, motor_torque, contact_active)

    # ------------------------------------------------------------------ vectorised outputs
    def rhs_channels(self, theta: np.ndarray) -> np.ndarray:
        """Right-hand-side channels at crank angles (…,) → (…, channels).

        Channel order: I_eff [kg·m²], Γ [kg·m²/rad], G [N·m], passive elastic P [N·m],
        passive damping D [N·m·s/rad], then (with contact) depth δ [m] and dδ/dθ [m/rad].
        """
        theta = self._wrap(theta)
        low, high = self.theta_range
        if np.any(theta < low - 1e-12) or np.any(theta > high + 1e-12):
            bad = theta[(theta < low - 1e-12) | (theta > high + 1e-12)].ravel()[0]
            raise OutOfTable(float(bad), self.theta_range)
        index = np.clip(((theta - low) / self._step).astype(int), 0, len(self._rhs_table) - 1)
        s = (theta - (low + index * self._step))[..., None]
        c = self._rhs_coefficients[index]  # (…, 4, channels)
        return c[..., 0, :] + s * (c[..., 1, :] + s * (c[..., 2, :] + s * c[..., 3, :]))

    def acceleration_array(self, theta, theta_dot, motor_torque, channels=None) -> np.ndarray:
        """Vectorised :meth:`acceleration` over arrays of states → θ̈ [rad/s²].

        ``channels``: :meth:`rhs_channels` at ``theta`` when the caller has them already.
        """
        theta_dot = np.asarray(theta_dot, dtype=float)
        c = self.rhs_channels(theta) if channels is None else channels
        friction = self.dynamics.friction.torque(theta_dot)
        load = friction + c[..., 1] * theta_dot**2 + c[..., 2] + c[..., 3] + c[..., 4] * theta_dot
        inverse_epsilon = 1.0 / self.dynamics.friction.epsilon
        for channel, coulomb in self._friction_channels:
            b = c[..., channel]
            load = load + b * coulomb * np.tanh(b * theta_dot * inverse_epsilon)
        if self._with_contact:
            contact = self.dynamics.contact
            force = contact.force_magnitude(c[..., 5], c[..., 6] * theta_dot)
            load = load + force * c[..., 6]
        return (np.asarray(motor_torque, dtype=float) - load) / c[..., 0]

    def _wrap(self, theta) -> np.ndarray:
        """θ [rad] wrapped into the tabulated turn (periodic tables; unchanged otherwise)."""
        theta = np.asarray(theta, dtype=float)
        if not self._period:
            return theta
        low, high = self.theta_range
        inside = (theta >= low) & (theta < high)
        return np.where(inside, theta, low + np.mod(theta - low, self._period))

    def configuration(self, theta) -> np.ndarray:
        """Interpolated closed configurations q(θ), (…, nq) (revolute angles unwrapped)."""
        if not self._period:
            return self._q(theta)
        theta = np.asarray(theta, dtype=float)
        turns = np.floor((theta - self.theta_range[0]) / self._period)
        return self._q(self._wrap(theta)) + turns[..., None] * self._winding

    def motion_direction(self, theta) -> np.ndarray:
        """Interpolated B(θ), (…, nv)."""
        return self._direction(self._wrap(theta))

    def fingertip_position(self, theta) -> np.ndarray:
        """Interpolated contact-frame position, (…, 3) [m]."""
        return self._tip(self._wrap(theta))

    def fingertip_lever(self, theta) -> np.ndarray:
        """Interpolated J_ce B, (…, 3) [m/rad]."""
        return self._lever(self._wrap(theta))

    def multiplier_operators(self, theta) -> np.ndarray:
        """Interpolated load-to-multiplier operators, (…, m, 4 + n_h + n_d [+ 3])."""
        return self._operators(self._wrap(theta))

    def human_joint_torques(self, theta, theta_dot) -> np.ndarray:
        """Resisting torque at each human joint, (…, n_h) [N·m]."""
        dyn = self.dynamics
        q = self.configuration(theta)
        B = self.motion_direction(theta)
        return dyn.human_joint_torques(q[..., dyn._human_q], B[..., dyn._human_v], theta_dot)

    def fingertip_force(self, theta, theta_dot) -> np.ndarray:
        """Force the fingertip exerts on the environment, (…, 3) [N]."""
        dyn = self.dynamics
        theta = np.asarray(theta, dtype=float)
        if not dyn.has_contact:
            return np.zeros((*theta.shape, 3))
        return dyn.contact.fingertip_force(
            self.fingertip_position(theta), self.fingertip_lever(theta), theta_dot
        )

    def cuff_loads(self, theta, theta_dot, theta_ddot, motor_torque, fingertip_force=None):
        """Loads (…, k) the folded cuff operators act on (see :meth:`cuff_forces`)."""
        theta = np.asarray(theta, dtype=float)
        theta_dot = np.asarray(theta_dot, dtype=float)
        friction = self.dynamics.friction.torque(theta_dot)
        loads = [
            np.asarray(theta_ddot, dtype=float),
            theta_dot**2,
            np.ones_like(theta),
            -(np.asarray(motor_torque, dtype=float) - friction),
            theta_dot,
        ]
        if self._dissipative_joints:
            dissipation = self.dynamics.joint_dissipation(self.motion_direction(theta), theta_dot)
            loads += [dissipation[..., j] for j in self._dissipative_joints]
        if self.dynamics.has_contact:
            force = (
                self.fingertip_force(theta, theta_dot)
                if fingertip_force is None
                else np.asarray(fingertip_force, dtype=float)
            )
            loads += [force[..., i] for i in range(3)]
        return np.stack(np.broadcast_arrays(*loads), axis=-1)

    def cuff_forces(
        self, theta, theta_dot, theta_ddot, motor_torque, fingertip_force=None
    ) -> np.ndarray:
        """Force of the linkage on the finger at each loop, (…, n_loops, 3) [N].

        ``fingertip_force`` (…, 3) [N] replaces the contact law's force (a rigid hold's
        statics force). The table's passive loads are folded into the operators
        (``_folded_operators``: Λ_g + Σ Λ_i τ_i(q_i, 0) and Σ Λ_i d_i B_i per unit θ̇).
        """
        theta = np.asarray(theta, dtype=float)
        weights = self.cuff_loads(theta, theta_dot, theta_ddot, motor_torque, fingertip_force)
        operators = self._folded_operators(self._wrap(theta))
        multipliers = np.matmul(operators, weights[..., None])[..., 0]
        return -multipliers.reshape(*theta.shape, -1, 3)


class OutOfTable(SpecError):
    """A crank angle outside the tabulated (reachable) range."""

    def __init__(self, theta: float, theta_range: tuple[float, float]):
        self.theta = theta
        self.theta_range = theta_range
        super().__init__(
            f"crank angle {theta:.4f} rad is outside the tabulated range "
            f"[{theta_range[0]:.4f}, {theta_range[1]:.4f}] rad"
        )
