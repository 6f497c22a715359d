"""Tabulated twin: every θ-only term sampled once on a uniform grid, then interpolated.

q(θ), B, dB/dθ, I_eff, Γ, G, the fingertip position and lever J_ce B, the passive lever
arms and the operators that map loads to loop multipliers depend on the crank angle alone
(design.md §3). They are computed once per fitted device with the direct model and stored
as piecewise cubics on a uniform grid: cubic Hermite where the exact derivative is known
(q with B, B with dB/dθ, I_eff with 2Γ, the fingertip with J_ce B), not-a-knot splines
otherwise. Evaluating the right-hand side then costs a few floating-point operations.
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
        low, high = theta_range if theta_range is not None else reachable
        if not (reachable[0] - 1e-9 <= low < high <= reachable[1] + 1e-9):
            raise SpecError(
                f"table range [{low:.4f}, {high:.4f}] rad is not inside the reachable range "
                f"[{reachable[0]:.4f}, {reachable[1]:.4f}] rad"
            )
        self.theta_range = (float(low), float(high))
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
        for slot, model in zip(dyn._passive_slots, dyn.passive, strict=True):
            angles = human_angles[:, slot]
            if has_builtin_law(model):
                joint_elastic = model.elastic_torque(angles)
            else:  # a custom law is tabulated iff it is elastic(q) + d q̇ with d = .damping
                joint_elastic = _separable_torque(model, angles)
            elastic += human_directions[:, slot] * joint_elastic
            damping += model.damping * human_directions[:, slot] ** 2
        channels = [inertia, gamma, gravity, elastic, damping]
        if dyn.has_contact:
            depth, gradient = dyn.contact.penetration(tip)
            channels += [depth, (gradient * lever).sum(axis=1)]
        self._rhs_channels = len(channels)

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
        self._acceleration = self._make_acceleration()

        # loop multipliers: λ = Λ_a θ̈ + Λ_v θ̇² + Λ_g − Λ_θ (τ_m − τ_fric) + Σ Λ_i τ_i + Λ_ce f_tip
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
            if dyn.has_contact:
                columns += list(terms.fingertip_jacobian)  # rows of J_ce = columns of J_ceᵀ
            operators.append(pinv @ np.stack(columns, axis=1))
        self._operators = CubicSpline(grid, np.array(operators), axis=0)

    # ------------------------------------------------------------------ scalar fast path
    def _make_acceleration(self):
        """Build the scalar θ̈(θ, θ̇, τ_m) with every constant bound as a local (hot path)."""
        table = self._rhs_table
        low, high = self.theta_range
        inverse_step, step = 1.0 / self._step, self._step
        last = len(table) - 1
        friction = self.dynamics.friction
        viscous, coulomb, epsilon = friction.viscous, friction.coulomb, friction.epsilon
        # a subclass with its own law is asked for it (as the direct model does); the
        # built-in laws are evaluated inline
        custom_friction = None
        if type(friction).torque is not CrankFriction.torque:
            custom_friction = friction.torque
        with_contact = self._rhs_channels > 5
        contact = self.dynamics.contact
        stiffness, damping_c = contact.stiffness, contact.damping
        custom_contact = None
        if type(contact).force_magnitude is not ContactModel.force_magnitude:
            custom_contact = contact.force_magnitude
        tanh = math.tanh
        theta_range = self.theta_range

        def acceleration(
            theta: float, theta_dot: float, motor_torque: float, contact_active: bool | None = None
        ) -> float:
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
                (c[4] + s * (c[5] + s * (c[6] + s * c[7]))) * theta_dot * theta_dot
                + c[8]
                + s * (c[9] + s * (c[10] + s * c[11]))
                + c[12]
                + s * (c[13] + s * (c[14] + s * c[15]))
                + (c[16] + s * (c[17] + s * (c[18] + s * c[19]))) * theta_dot
            )
            if with_contact and contact_active is not False:
                depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]))
                slope = c[24] + s * (c[25] + s * (c[26] + s * c[27]))
                if custom_contact is not None and contact_active is None:
                    load += float(custom_contact(depth, slope * theta_dot)) * slope
                elif depth > 0.0 or contact_active:
                    force = stiffness * depth + damping_c * slope * theta_dot
                    if force > 0.0 or contact_active:
                        load += force * slope
            return (motor_torque - load) / (c[0] + s * (c[1] + s * (c[2] + s * c[3])))

        return acceleration

    def contact_gap(self, theta: float, theta_dot: float) -> float:
        """Contact gap g = min(δ, δ + (c/k) δ̇) [m]: the contact force acts iff g > 0."""
        if self._rhs_channels <= 5:
            return -1.0
        low = self.theta_range[0]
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
        theta = np.asarray(theta, dtype=float)
        low, high = self.theta_range
        if np.any(theta < low - 1e-12) or np.any(theta > high + 1e-12):
            bad = theta[(theta < low - 1e-12) | (theta > high + 1e-12)].ravel()[0]
            raise OutOfTable(float(bad), self.theta_range)
        index = np.clip(((theta - low) / self._step).astype(int), 0, len(self._rhs_table) - 1)
        s = (theta - (low + index * self._step))[..., None]
        c = self._rhs_coefficients[index]  # (…, 4, channels)
        return c[..., 0, :] + s * (c[..., 1, :] + s * (c[..., 2, :] + s * c[..., 3, :]))

    def acceleration_array(self, theta, theta_dot, motor_torque) -> np.ndarray:
        """Vectorised :meth:`acceleration` over arrays of states → θ̈ [rad/s²]."""
        theta_dot = np.asarray(theta_dot, dtype=float)
        c = self.rhs_channels(theta)
        friction = self.dynamics.friction.torque(theta_dot)
        load = friction + c[..., 1] * theta_dot**2 + c[..., 2] + c[..., 3] + c[..., 4] * theta_dot
        if self._rhs_channels > 5:
            contact = self.dynamics.contact
            force = contact.force_magnitude(c[..., 5], c[..., 6] * theta_dot)
            load = load + force * c[..., 6]
        return (np.asarray(motor_torque, dtype=float) - load) / c[..., 0]

    def configuration(self, theta) -> np.ndarray:
        """Interpolated closed configurations q(θ), (…, nq)."""
        return self._q(theta)

    def motion_direction(self, theta) -> np.ndarray:
        """Interpolated B(θ), (…, nv)."""
        return self._direction(theta)

    def fingertip_position(self, theta) -> np.ndarray:
        """Interpolated contact-frame position, (…, 3) [m]."""
        return self._tip(theta)

    def fingertip_lever(self, theta) -> np.ndarray:
        """Interpolated J_ce B, (…, 3) [m/rad]."""
        return self._lever(theta)

    def multiplier_operators(self, theta) -> np.ndarray:
        """Interpolated load-to-multiplier operators, (…, m, 4 + n_h [+ 3])."""
        return self._operators(theta)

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

    def cuff_forces(self, theta, theta_dot, theta_ddot, motor_torque) -> np.ndarray:
        """Force of the linkage on the finger at each loop, (…, n_loops, 3) [N]."""
        theta = np.asarray(theta, dtype=float)
        operators = self.multiplier_operators(theta)
        n_h = len(self.mechanism.human_joints)
        friction = self.dynamics.friction.torque(np.asarray(theta_dot, dtype=float))
        loads = [
            np.asarray(theta_ddot, dtype=float),
            np.asarray(theta_dot, dtype=float) ** 2,
            np.ones_like(theta),
            -(np.asarray(motor_torque, dtype=float) - friction),
        ]
        joint_torques = self.human_joint_torques(theta, theta_dot)
        loads += [joint_torques[..., i] for i in range(n_h)]
        if self.dynamics.has_contact:
            force = self.fingertip_force(theta, theta_dot)
            loads += [force[..., i] for i in range(3)]
        weights = np.stack(np.broadcast_arrays(*loads), axis=-1)  # (…, k)
        multipliers = (operators * weights[..., None, :]).sum(axis=-1)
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
