"""Reduced 1-DoF dynamics of a closed chain: I_eff(θ) θ̈ = τ_m − τ_fric − τ_ext − τ_pass − proj.

The constrained multibody dynamics M q̈ + h = τ + Aᵀλ, A q̇ = 0 are projected on the null
space of A with q̇ = B θ̇ and q̈ = B θ̈ + (dB/dθ) θ̇² (paper §V). dB/dθ is exact (from
A (dB/dθ) = −Ȧ(q, B) B), so the projection term proj = Bᵀ[M (dB/dθ) θ̇² + h(q, Bθ̇)]
splits into Γ(θ) θ̇² + G(θ) with Γ = ½ dI_eff/dθ (the Lagrangian identity the tests check).
The loop multipliers λ (the cuff forces on the patient's phalanges) are recovered from the
KKT equation once θ̈ is known.

Actuator and joint dynamics: the reflected rotor inertia N²·J_rotor of the closure spec's
``actuator`` sits on the crank's diagonal of M (Pinocchio's armature), so I_eff grows by
exactly N²·J_rotor; URDF ``<dynamics damping=d_j friction=f_j>`` on any joint is a joint
torque τ_j = d_j q̇_j + f_j tanh(q̇_j/ε) (ε the crank friction's velocity scale), mapped to
the crank through B: Σ_j B_j τ_j = (Σ_j d_j B_j²) θ̇ + Σ_j B_j f_j tanh(B_j θ̇/ε), whose
power θ̇ Σ_j B_j τ_j = Σ_j q̇_j τ_j is the power the joints dissipate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from . import native as native_stage
from .contact import ContactModel, FreeMotion
from .exceptions import ClosureFailed, JointNotFound, SpecError
from .friction import CrankFriction
from .mechanism import CLOSURE_TOLERANCE, Mechanism
from .passive import PassiveJoint, has_builtin_law

__all__ = ["ReducedDynamics", "State", "ThetaTerms"]


def _wandered(difference: np.ndarray, revolute_q: np.ndarray) -> bool:
    """Whether a solve moved farther than the predictor's reach (revolute angles compared
    modulo 2π: a wrap into the joint limits is no jump)."""
    difference = np.array(difference, dtype=float)
    if len(revolute_q):
        turned = difference[revolute_q]
        difference[revolute_q] = turned - 2.0 * math.pi * np.round(turned / (2.0 * math.pi))
    return bool(np.abs(difference).max() > _PREDICTOR_REACH)


_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
#: Largest crank step [rad] over which the previous solution warm-starts the closure.
_PREDICTOR_REACH = 0.05


@dataclass(frozen=True)
class ThetaTerms:
    """Every quantity of the reduced model that depends on the crank angle alone.

    Attributes:
        theta: Crank angle [rad].
        q: Closed configuration (nq,).
        closure_residual: Largest loop gap [m].
        constraint_jacobian: A(q) (3·n_loops, nv) [m/rad].
        motion_direction: B (nv,).
        motion_direction_derivative: dB/dθ (nv,) [1/rad].
        mass_matrix: M(q) (nv, nv) [kg·m², kg·m, kg].
        effective_inertia: I_eff = Bᵀ M B [kg·m²].
        velocity_coefficient: Γ with proj = Γ θ̇² + G [kg·m²/rad].
        gravity_torque: G = Bᵀ g(q) [N·m].
        fingertip_position: Contact frame origin (3,) [m] (zeros without a contact frame).
        fingertip_lever: J_ce B, fingertip velocity per crank velocity (3,) [m/rad].
        human_angles: Human joint angles (n_h,) [rad].
        human_directions: B at the human joints (n_h,).
        gravity_vector: Generalized gravity g(q) (nv,) [N·m].
        velocity_bias: rnea(q, B, dB/dθ) − g(q) (nv,): the joint torques per θ̇² of a
            motion at unit crank velocity and zero crank acceleration [N·m·s²/rad²].
        fingertip_jacobian: Translational Jacobian of the contact frame J_ce (3, nv) [m/rad]
            (zeros without a contact frame).
        joint_damping: Σ_j d_j B_j², the URDF joint damping seen at the crank
            [N·m·s/rad].
    """

    theta: float
    q: np.ndarray
    closure_residual: float
    constraint_jacobian: np.ndarray
    motion_direction: np.ndarray
    motion_direction_derivative: np.ndarray
    mass_matrix: np.ndarray
    effective_inertia: float
    velocity_coefficient: float
    gravity_torque: float
    fingertip_position: np.ndarray
    fingertip_lever: np.ndarray
    human_angles: np.ndarray
    human_directions: np.ndarray
    gravity_vector: np.ndarray
    velocity_bias: np.ndarray
    fingertip_jacobian: np.ndarray
    joint_damping: float = 0.0

    @property
    def mechanical_advantage(self) -> float:
        """|J_ce B|⁻¹: fingertip force per crank torque [N/(N·m) = 1/m]."""
        return 1.0 / float(np.linalg.norm(self.fingertip_lever))


@dataclass(frozen=True)
class State:
    """The reduced model evaluated at one (θ, θ̇, τ_m).

    Attributes:
        terms: The θ-only terms.
        crank_velocity: θ̇ [rad/s].
        crank_acceleration: θ̈ [rad/s²].
        motor_torque: τ_m [N·m].
        friction_torque: τ_fric [N·m]: crank friction plus the URDF joint damping and
            friction mapped to the crank, Σ_j B_j τ_j.
        passive_torque: τ_pass = Σ B_i τ_i [N·m].
        passive_joint_torques: Resisting torque at each human joint τ_i (n_h,) [N·m].
        external_torque: τ_ext = (J_ce B)ᵀ f_tip [N·m].
        fingertip_force: Force the fingertip exerts on the environment (3,) [N].
        cuff_forces: Force the linkage exerts on the finger at each loop's frame_b
            (n_loops, 3) [N] (−λ from the KKT equation).
        kkt_residual: ‖Aᵀλ − (M q̈ + h − τ)‖, consistency of the multipliers [N·m].
        joint_dissipation_torques: τ_j = d_j q̇_j + f_j tanh(q̇_j/ε) at every joint from URDF
            ``<dynamics>`` (nv,) [N·m]; zeros without it.
    """

    terms: ThetaTerms
    crank_velocity: float
    crank_acceleration: float
    motor_torque: float
    friction_torque: float
    passive_torque: float
    passive_joint_torques: np.ndarray
    external_torque: float
    fingertip_force: np.ndarray
    cuff_forces: np.ndarray
    kkt_residual: float
    joint_dissipation_torques: np.ndarray | None = None

    @property
    def q(self) -> np.ndarray:
        """Closed configuration (nq,)."""
        return self.terms.q

    @property
    def joint_velocities(self) -> np.ndarray:
        """q̇ = B θ̇ (nv,) [rad/s]."""
        return self.terms.motion_direction * self.crank_velocity

    @property
    def closure_residual(self) -> float:
        """Largest loop gap [m]."""
        return self.terms.closure_residual

    @property
    def effective_inertia(self) -> float:
        """I_eff [kg·m²]."""
        return self.terms.effective_inertia


class ReducedDynamics:
    """Constraint-consistent reduced dynamics of a one-DoF closed chain.

    Args:
        mechanism: The closed-chain mechanism.
        gravity: Gravity in the model frame [m/s²] (the hand's orientation changes it).
        friction: Crank friction (none if omitted).
        passive: Passive torque models of human joints (none if omitted).
        contact: Fingertip contact (free motion if omitted).
        native: Use the compiled θ-terms stage (:mod:`twin.native`): ``None`` (default) when
            it is available, ``True`` to require it (raises
            :class:`~twin.native.NativeUnavailable` otherwise), ``False`` for the Python path.

    Without friction, passive or contact terms the model is rigid bodies plus gravity only.
    An instance keeps Pinocchio work data and a warm start: use one per thread (or a lock,
    as the planning service does).
    """

    def __init__(
        self,
        mechanism: Mechanism,
        gravity: Sequence[float] | np.ndarray = (0.0, 0.0, -9.81),
        friction: CrankFriction | None = None,
        passive: Sequence[PassiveJoint] = (),
        contact: ContactModel | None = None,
        native: bool | None = None,
    ):
        gravity = np.asarray(gravity, dtype=float)
        if gravity.shape != (3,) or not np.all(np.isfinite(gravity)):
            raise SpecError(f"gravity must be 3 finite numbers in m/s², got {gravity!r}")
        self.mechanism = mechanism
        self.gravity = gravity
        self.model = pin.Model(mechanism.model)
        self.model.gravity.linear = gravity
        self.data = self.model.createData()
        self.friction = friction or CrankFriction()
        self.passive = tuple(passive)
        human = mechanism.human_joints
        for model in self.passive:
            if model.joint not in human:
                raise JointNotFound(model.joint, human)
        self._passive_slots = [human.index(model.joint) for model in self.passive]
        self._passive_pairs = list(zip(self._passive_slots, self.passive, strict=True))
        self._passive_scalar = [
            (slot, model.scalar_torque() if has_builtin_law(model) else model.torque)
            for slot, model in self._passive_pairs
        ]
        self.contact = (contact or FreeMotion()).bind(mechanism)
        self._has_contact = not isinstance(self.contact, FreeMotion)
        if self._has_contact and mechanism.contact_frame_id is None:
            raise SpecError("a contact model needs 'contact_frame' in the closure spec")
        self._contact_id = mechanism.contact_frame_id
        self._contact_k = float(self.contact.stiffness)
        self._contact_c = float(self.contact.damping)
        # a contact subclass with its own force law is asked for it; the built-in law is
        # evaluated inline on the hot path
        self._builtin_contact_law = (
            type(self.contact).force_magnitude is ContactModel.force_magnitude
        )
        self._friction_torque = self.friction.torque
        self._joint_damping = np.array(mechanism.joint_damping, dtype=float)
        self._joint_friction = np.array(mechanism.joint_friction, dtype=float)
        self._has_joint_damping = bool(np.any(self._joint_damping))
        self._friction_joints = np.flatnonzero(self._joint_friction).tolist()
        self._friction_pairs = [
            (int(v), float(self._joint_friction[v])) for v in self._friction_joints
        ]
        self._inverse_epsilon = 1.0 / self.friction.epsilon
        self._range: tuple[float, float] | None = None
        self._human_v = np.array(mechanism.human_joint_indices, dtype=int)
        self._human_q = np.array(
            [self.model.joints[self.model.getJointId(n)].idx_q for n in human], dtype=int
        )
        self._theta_v = mechanism.independent_index
        self._lower = np.tril_indices(self.model.nv, -1)
        self._last: ThetaTerms | None = None
        # the terms of the compiled stage's current pose (theta_terms_continued)
        self._native_fresh: ThetaTerms | None = None
        self._native: native_stage.NativeChain | None = None
        self.native_status = "not requested (native=False)"
        if native is not False:
            try:
                self._native = native_stage.NativeChain(self.model, mechanism, _PREDICTOR_REACH)
                self.native_status = native_stage.status()
            except native_stage.NativeUnavailable as error:
                if native:
                    raise
                self.native_status = f"Python path: {error}"
        if self._native is not None:
            *self._slices, self._payload = self._native.layout.slices
        self._a_shape = (3 * mechanism.n_loops, self.model.nv)
        self._m_shape = (self.model.nv, self.model.nv)

    # ------------------------------------------------------------------ θ-only terms
    def theta_terms(self, theta: float, q_guess: np.ndarray | None = None) -> ThetaTerms:
        """Close the chain at θ [rad] and evaluate every θ-only term.

        Warm-started from the previous call with the second-order predictor
        q + B Δθ + ½ (dB/dθ) Δθ², unless ``q_guess`` is given. Without a guess, θ outside
        :meth:`~twin.mechanism.Mechanism.reachable_range` is a :class:`ClosureFailed`
        (a trajectory stops at the range ends, the same in every mode). Runs the compiled stage
        (:mod:`twin.native`) when it is available, the Python implementation otherwise;
        both perform the same algorithm on the same model.
        """
        theta = float(theta)
        last = self._last
        if q_guess is None and last is not None and last.theta == theta:
            return last  # same crank angle again (e.g. output state after a stage)
        reach = self._range
        if reach is None:
            reach = self._range = self.mechanism.reachable_range()
        if q_guess is None and not reach[0] - 1e-9 <= theta <= reach[1] + 1e-9:
            # a trajectory never leaves the range the mechanism reports
            raise ClosureFailed(theta, math.nan, reach, "outside the reachable range")
        if self._native is not None:
            terms = self._native_terms(theta, q_guess)
        else:
            terms = self._python_terms(theta, q_guess)
        self._last = terms
        return terms

    def theta_terms_continued(self, theta: float, q_guess: np.ndarray) -> ThetaTerms:
        """:meth:`theta_terms` at θ [rad] for a caller that follows one pose to the next.

        When ``q_guess`` is the pose of this instance's previous evaluation (the same array,
        ``terms.q`` of the last :meth:`theta_terms` result) and θ is within the predictor's
        reach of it, the compiled closure starts from the second-order predictor
        q + B Δθ + ½ (dB/dθ) Δθ² of that solution (one or two Gauss-Newton steps instead of
        several from ``q_guess``); every other case, and a predictor the compiled stage
        rejects (too long a step, a branch jump, a limit, no convergence), is exactly
        ``theta_terms(θ, q_guess=q_guess)``. Both solve the same closure to the same
        tolerance with the same limit checks.

        Args:
            theta: Crank angle [rad].
            q_guess: The previous pose (nq,), the fallback start.
        """
        theta = float(theta)
        last, native = self._last, self._native
        if (
            native is not None
            and last is not None
            and last.q is q_guess
            and abs(theta - last.theta) <= _PREDICTOR_REACH
        ):
            code, out = native.terms(theta, None, CLOSURE_TOLERANCE)
            if code == native_stage.OK:
                terms = self._unpack(theta, out)
                self._last = self._native_fresh = terms
                return terms
        self._native_fresh = None  # (outputs_continued then takes the general path)
        return self.theta_terms(theta, q_guess=q_guess)

    def _native_terms(self, theta: float, q_guess: np.ndarray | None) -> ThetaTerms:
        native, mech = self._native, self.mechanism
        assert native is not None
        if (
            q_guess is None
            and self._last is not None
            and abs(theta - self._last.theta) <= _PREDICTOR_REACH
        ):
            code, out = native.terms(theta, None, CLOSURE_TOLERANCE)
            if code == native_stage.OK:
                return self._unpack(theta, out)
            # otherwise the mechanism's continuation table keeps us on the reference branch
        guess = mech._branch_guess(theta) if q_guess is None else q_guess
        code, out = native.terms(theta, guess, CLOSURE_TOLERANCE)
        if code == native_stage.OK:
            return self._unpack(theta, out)
        payload = out[self._payload]
        if code == native_stage.LIMIT:
            raise mech._limit_failure(theta, float(payload[0]), int(payload[1]), float(payload[2]))
        if code == native_stage.NOT_CONVERGED:
            raise ClosureFailed(
                theta, float(payload[0]), mech._reachable, "Gauss-Newton did not converge"
            )
        native.forget()  # singular normal matrix: the Python path falls back to lstsq
        return self._python_terms(theta, q_guess)

    def _unpack(self, theta: float, out: np.ndarray) -> ThetaTerms:
        q_slice, b_slice, db_slice, a_slice, m_slice, scalars, tip, lever, g, bias, jac = (
            self._slices
        )
        q, B = out[q_slice], out[b_slice]
        residual, inertia, velocity_coefficient, gravity_torque = out[scalars].tolist()
        # the frozen dataclass filled in one step (its __init__ sets 17 fields one by one,
        # a measurable share of a compiled stage); same fields, same values
        terms = object.__new__(ThetaTerms)
        terms.__dict__.update(
            theta=theta,
            q=q,
            closure_residual=residual,
            constraint_jacobian=out[a_slice].reshape(self._a_shape),
            motion_direction=B,
            motion_direction_derivative=out[db_slice],
            mass_matrix=out[m_slice].reshape(self._m_shape),
            effective_inertia=inertia,
            velocity_coefficient=velocity_coefficient,
            gravity_torque=gravity_torque,
            fingertip_position=out[tip],
            fingertip_lever=out[lever],
            human_angles=q[self._human_q],
            human_directions=B[self._human_v],
            gravity_vector=out[g],
            velocity_bias=out[bias],
            fingertip_jacobian=out[jac].reshape(3, -1),
            joint_damping=float(self._joint_damping @ (B * B)) if self._has_joint_damping else 0.0,
        )
        return terms

    def _python_terms(self, theta: float, q_guess: np.ndarray | None) -> ThetaTerms:
        mech, model, data = self.mechanism, self.model, self.data
        predicted = None
        if q_guess is None and self._last is not None:
            step = theta - self._last.theta
            if abs(step) <= _PREDICTOR_REACH:
                tangent = step * (
                    self._last.motion_direction
                    + 0.5 * step * self._last.motion_direction_derivative
                )
                if np.abs(tangent).max() <= _PREDICTOR_REACH:
                    predicted = pin.integrate(model, self._last.q, tangent)
            # otherwise the mechanism's continuation table keeps us on the reference branch
        kin = None
        if predicted is not None:
            try:
                kin = mech.kinematics(theta, predicted)
            except ClosureFailed:
                kin = None
            # a solve that wandered far from its prediction may have changed branch
            if kin is not None and _wandered(kin.q - predicted, mech._revolute_q):
                kin = None
        if kin is None:
            kin = mech.kinematics(theta, q_guess)
        q, B, dB = kin.q, kin.motion_direction, kin.motion_direction_derivative
        M = pin.crba(model, data, q).copy()
        M[self._lower] = M.T[self._lower]  # CRBA fills the upper triangle
        inertia = float(B @ M @ B)
        gravity_vector = pin.computeGeneralizedGravity(model, data, q)
        gravity_torque = float(B @ gravity_vector)
        gravity_vector = gravity_vector.copy()
        velocity_bias = pin.rnea(model, data, q, B, dB) - gravity_vector
        velocity_coefficient = float(B @ velocity_bias)
        if self._contact_id is not None:
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            tip = data.oMf[self._contact_id].translation.copy()
            tip_jacobian = pin.getFrameJacobian(model, data, self._contact_id, _LWA)[:3].copy()
        else:
            tip, tip_jacobian = np.zeros(3), np.zeros((3, model.nv))
        lever = tip_jacobian @ B
        return ThetaTerms(
            theta=theta,
            q=q,
            closure_residual=kin.closure_residual,
            constraint_jacobian=kin.constraint_jacobian,
            motion_direction=B,
            motion_direction_derivative=dB,
            mass_matrix=M,
            effective_inertia=inertia,
            velocity_coefficient=velocity_coefficient,
            gravity_torque=gravity_torque,
            fingertip_position=tip,
            fingertip_lever=lever,
            human_angles=q[self._human_q],
            human_directions=B[self._human_v],
            gravity_vector=gravity_vector,
            velocity_bias=velocity_bias,
            fingertip_jacobian=tip_jacobian,
            joint_damping=float(self._joint_damping @ (B * B)) if self._has_joint_damping else 0.0,
        )

    # ------------------------------------------------------------------ generalized forces
    def joint_dissipation(self, direction: np.ndarray, theta_dot) -> np.ndarray:
        """URDF joint torques τ_j = d_j q̇_j + f_j tanh(q̇_j/ε) at q̇ = B θ̇, (…, nv) [N·m].

        Args:
            direction: B (…, nv).
            theta_dot: θ̇ (…) [rad/s].
        """
        velocity = (
            np.asarray(direction, dtype=float) * np.asarray(theta_dot, dtype=float)[..., None]
        )
        return self._joint_damping * velocity + self._joint_friction * np.tanh(
            velocity * self._inverse_epsilon
        )

    @property
    def has_joint_dissipation(self) -> bool:
        """Whether any joint has URDF ``<dynamics>`` damping or friction."""
        return self._has_joint_damping or bool(self._friction_pairs)

    def _load_torques(self, terms: ThetaTerms, theta_dot: float, contact_active=None):
        """(τ_fric, τ_pass, per-joint τ_i, τ_ext, f_tip) at this state."""
        friction = float(self.friction.torque(float(theta_dot)))
        if self.has_joint_dissipation:
            B = terms.motion_direction
            friction += float(B @ self.joint_dissipation(B, float(theta_dot)))
        joint_torques = np.zeros(len(terms.human_angles))
        for slot, model in zip(self._passive_slots, self.passive, strict=True):
            direction = terms.human_directions[slot]
            joint_torques[slot] += float(
                model.torque(terms.human_angles[slot], direction * theta_dot)
            )
        passive = float(terms.human_directions @ joint_torques) if len(joint_torques) else 0.0
        if self._has_contact:
            depth, gradient = self.contact.penetration(terms.fingertip_position)
            slope = float(gradient @ terms.fingertip_lever)
            force = self._contact_force(float(depth), slope, theta_dot, contact_active)
            fingertip_force = force * gradient
            external = float(terms.fingertip_lever @ fingertip_force)
        else:
            fingertip_force, external = np.zeros(3), 0.0
        return friction, passive, joint_torques, external, fingertip_force

    def _contact_force(
        self, depth: float, slope: float, theta_dot: float, contact_active: bool | None
    ) -> float:
        """Normal contact force F [N] from δ [m], dδ/dθ [m/rad] and θ̇ [rad/s].

        ``contact_active`` forces the regime (the integrator's two sides of an event): on,
        F = kδ + cδ̇ whatever its sign; off, 0; ``None``, the contact's own law. A subclass
        with its own law is always asked for it (off still means 0).
        """
        if contact_active is False:
            return 0.0
        if not self._builtin_contact_law:  # a subclass's own law decides, in either regime
            return float(self.contact.force_magnitude(depth, slope * theta_dot))
        force = self._contact_k * depth + self._contact_c * slope * theta_dot
        if contact_active or (depth > 0.0 and force > 0.0):
            return force
        return 0.0

    def acceleration_from_terms(
        self,
        terms: ThetaTerms,
        theta_dot: float,
        motor_torque: float,
        contact_active: bool | None = None,
    ) -> float:
        """θ̈ [rad/s²] from precomputed θ-only terms (paper eq. 18).

        The integrator's hot path: the same loads as :meth:`state_from_terms` in scalar
        float arithmetic (τ_ext = F ∇δ·J_ce B, only the crank-space sum is formed).
        """
        load = self._friction_torque(theta_dot)
        if self._has_joint_damping:
            load += terms.joint_damping * theta_dot
        if self._friction_pairs:
            directions = terms.motion_direction
            scale = self._inverse_epsilon * theta_dot
            for index, coulomb in self._friction_pairs:
                b = float(directions[index])
                load += b * coulomb * math.tanh(b * scale)
        if self._passive_scalar:
            angles = terms.human_angles.tolist()
            directions = terms.human_directions.tolist()
            for slot, torque in self._passive_scalar:
                direction = directions[slot]
                load += direction * torque(angles[slot], direction * theta_dot)
        if self._has_contact and contact_active is not False:
            depth, slope = self.contact.normal_kinematics(
                terms.fingertip_position, terms.fingertip_lever
            )
            load += self._contact_force(depth, slope, theta_dot, contact_active) * slope
        projection = terms.velocity_coefficient * theta_dot * theta_dot + terms.gravity_torque
        return (motor_torque - load - projection) / terms.effective_inertia

    def acceleration(
        self,
        theta: float,
        theta_dot: float,
        motor_torque: float,
        contact_active: bool | None = None,
    ) -> float:
        """Crank acceleration θ̈ [rad/s²] at θ [rad], θ̇ [rad/s], motor torque τ_m [N·m].

        ``contact_active`` forces the contact regime (used by the integrator on either side
        of a contact event); ``None`` decides from the state.
        """
        return self.acceleration_from_terms(
            self.theta_terms(theta), theta_dot, motor_torque, contact_active
        )

    def evaluate(self, theta: float, theta_dot: float, motor_torque: float) -> State:
        """Everything at one state, cuff forces (loop multipliers) included."""
        return self.state_from_terms(self.theta_terms(theta), theta_dot, motor_torque)

    def state_from_terms(self, terms: ThetaTerms, theta_dot: float, motor_torque: float) -> State:
        """Full :class:`State` from precomputed θ-only terms."""
        friction, passive, joint_torques, external, fingertip_force = self._load_torques(
            terms, theta_dot
        )
        projection = terms.velocity_coefficient * theta_dot * theta_dot + terms.gravity_torque
        theta_ddot = (
            motor_torque - friction - external - passive - projection
        ) / terms.effective_inertia
        B, dB = terms.motion_direction, terms.motion_direction_derivative
        generalized = np.zeros(self.model.nv)
        joint_dissipation = None
        if self.has_joint_dissipation:
            joint_dissipation = self.joint_dissipation(B, float(theta_dot))
            generalized[self._theta_v] = motor_torque - friction + float(B @ joint_dissipation)
            generalized -= joint_dissipation
        else:
            generalized[self._theta_v] = motor_torque - friction
        if len(self._human_v):
            generalized[self._human_v] -= joint_torques
        if self._has_contact:
            pin.computeJointJacobians(self.model, self.data, terms.q)
            pin.updateFramePlacements(self.model, self.data)
            jac = pin.getFrameJacobian(self.model, self.data, self._contact_id, _LWA)[:3]
            generalized -= jac.T @ fingertip_force
        q_ddot = B * theta_ddot + dB * theta_dot * theta_dot
        rhs = pin.rnea(self.model, self.data, terms.q, B * theta_dot, q_ddot) - generalized
        multipliers = self.mechanism.loop_multipliers(terms.constraint_jacobian, rhs)
        kkt_residual = float(np.linalg.norm(terms.constraint_jacobian.T @ multipliers - rhs))
        return State(
            terms=terms,
            crank_velocity=float(theta_dot),
            crank_acceleration=float(theta_ddot),
            motor_torque=float(motor_torque),
            friction_torque=friction,
            passive_torque=passive,
            passive_joint_torques=joint_torques,
            external_torque=external,
            fingertip_force=fingertip_force,
            cuff_forces=-multipliers.reshape(-1, 3),
            kkt_residual=kkt_residual,
            joint_dissipation_torques=joint_dissipation,
        )

    def outputs_from_terms(
        self, terms: ThetaTerms, theta_dot: float, motor_torque: float
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """θ̈, fingertip force and cuff forces from precomputed θ-only terms, without a State.

        The same quantities as :meth:`state_from_terms` (equal to rounding), for callers that
        need only these at a high rate (the live mirror): the inverse dynamics is formed from
        the stored terms, rnea(q, B θ̇, B θ̈ + (dB/dθ) θ̇²) = M B θ̈ + (velocity bias) θ̇² + g
        (no RNEA, no second Jacobian, no KKT residual, no :class:`State`).

        Args:
            terms: θ-only terms (from :meth:`theta_terms`).
            theta_dot: θ̇ [rad/s].
            motor_torque: τ_m [N·m].

        Returns:
            (θ̈ [rad/s²], fingertip force (3,) [N], cuff forces (n_loops, 3) [N]), the forces
            as :attr:`State.fingertip_force` and :attr:`State.cuff_forces`.
        """
        theta_ddot, fingertip_force, rhs = self._outputs_rhs(terms, theta_dot, motor_torque)
        multipliers = self.mechanism.loop_multipliers(terms.constraint_jacobian, rhs)
        return theta_ddot, fingertip_force, -multipliers.reshape(-1, 3)

    def outputs_continued(
        self, terms: ThetaTerms, theta_dot: float, motor_torque: float
    ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`outputs_from_terms` plus the world rotations of the loop and contact frames.

        When ``terms`` is the compiled result of the last :meth:`theta_terms_continued` call
        (nothing evaluated since), the multipliers and rotations come from one compiled call
        on that evaluation's pose and factored normal matrix (``exo_chain_multipliers``);
        otherwise the multipliers are :meth:`outputs_from_terms`'s and the rotations
        ``None`` (the caller takes them from its own forward kinematics).

        Args:
            terms: θ-only terms.
            theta_dot: θ̇ [rad/s].
            motor_torque: τ_m [N·m].

        Returns:
            (θ̈ [rad/s²], fingertip force (3,) [N], cuff forces (n_loops, 3) [N], rotations
            (n_loops [+ 1], 3, 3) of each loop's ``frame_b`` and then of the contact frame,
            or ``None``).
        """
        theta_ddot, fingertip_force, rhs = self._outputs_rhs(terms, theta_dot, motor_torque)
        native = self._native
        if native is not None and terms is self._last and terms is self._native_fresh:
            multipliers, rotations = native.multipliers(rhs)
            return theta_ddot, fingertip_force, -multipliers.reshape(-1, 3), rotations
        multipliers = self.mechanism.loop_multipliers(terms.constraint_jacobian, rhs)
        return theta_ddot, fingertip_force, -multipliers.reshape(-1, 3), None

    def _outputs_rhs(
        self, terms: ThetaTerms, theta_dot: float, motor_torque: float
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(θ̈, fingertip force, KKT right-hand side M q̈ + h − τ) for the outputs."""
        theta_dot = float(theta_dot)
        friction, passive, joint_torques, external, fingertip_force = self._load_torques(
            terms, theta_dot
        )
        projection = terms.velocity_coefficient * theta_dot * theta_dot + terms.gravity_torque
        theta_ddot = (
            motor_torque - friction - external - passive - projection
        ) / terms.effective_inertia
        B = terms.motion_direction
        # M B θ̈ + (velocity bias) θ̇² + g − generalized forces
        rhs = terms.mass_matrix @ (B * theta_ddot)
        rhs += terms.velocity_bias * (theta_dot * theta_dot)
        rhs += terms.gravity_vector
        if self.has_joint_dissipation:
            joint_dissipation = self.joint_dissipation(B, theta_dot)
            rhs[self._theta_v] -= motor_torque - friction + float(B @ joint_dissipation)
            rhs += joint_dissipation
        else:
            rhs[self._theta_v] -= motor_torque - friction
        if len(self._human_v):
            rhs[self._human_v] += joint_torques
        if self._has_contact:
            rhs += terms.fingertip_jacobian.T @ fingertip_force
        return float(theta_ddot), fingertip_force, rhs

    def human_joint_torques(self, angles, directions, theta_dot) -> np.ndarray:
        """Resisting passive torque at each human joint (…, n_h) [N·m], vectorised.

        Args:
            angles: Human joint angles (…, n_h) [rad].
            directions: B at the human joints (…, n_h).
            theta_dot: θ̇ (…) [rad/s].
        """
        angles = np.asarray(angles, dtype=float)
        out = np.zeros(angles.shape)
        for slot, model in self._passive_pairs:
            out[..., slot] += model.torque(angles[..., slot], directions[..., slot] * theta_dot)
        return out

    def loads_and_cuff_forces(
        self,
        terms: Sequence[ThetaTerms],
        theta_dot: np.ndarray,
        theta_ddot: np.ndarray,
        motor_torque: np.ndarray,
        fingertip_force: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip forces and cuff forces along a run, vectorised over its states.

        The same quantities as :meth:`state_from_terms` (per state), from the stored θ-only
        terms: with q̇ = B θ̇ and q̈ = B θ̈ + (dB/dθ) θ̇², the inverse dynamics is
        M B θ̈ + (velocity bias) θ̇² + g, and the multipliers solve A_depᵀ λ = f_dep.

        Args:
            terms: θ-only terms per state (n).
            theta_dot: θ̇ per state (n,) [rad/s].
            theta_ddot: θ̈ per state (n,) [rad/s²].
            motor_torque: τ_m per state (n,) [N·m].
            fingertip_force: Replaces the contact law's fingertip force (n, 3) [N] (a rigid
                hold's statics force).

        Returns:
            (fingertip force (n, 3) [N], cuff forces (n, n_loops, 3) [N]).
        """
        n, nv = len(terms), self.model.nv
        stacked = {
            "constraint_jacobian": np.array([t.constraint_jacobian for t in terms]).reshape(
                n, -1, nv
            ),
            "mass_matrix": np.array([t.mass_matrix for t in terms]).reshape(n, nv, nv),
            "motion_direction": np.array([t.motion_direction for t in terms]).reshape(n, nv),
            "velocity_bias": np.array([t.velocity_bias for t in terms]).reshape(n, nv),
            "gravity_vector": np.array([t.gravity_vector for t in terms]).reshape(n, nv),
        }
        if self.passive:
            stacked["human_angles"] = np.array([t.human_angles for t in terms]).reshape(n, -1)
            stacked["human_directions"] = np.array([t.human_directions for t in terms]).reshape(
                n, -1
            )
        if self._has_contact:
            stacked["fingertip_position"] = np.array([t.fingertip_position for t in terms]).reshape(
                n, 3
            )
            stacked["fingertip_lever"] = np.array([t.fingertip_lever for t in terms]).reshape(n, 3)
            stacked["fingertip_jacobian"] = np.array([t.fingertip_jacobian for t in terms]).reshape(
                n, 3, nv
            )
        return self.loads_and_cuff_forces_stacked(
            stacked, theta_dot, theta_ddot, motor_torque, fingertip_force
        )

    def loads_and_cuff_forces_stacked(
        self,
        stacked: dict[str, np.ndarray],
        theta_dot: np.ndarray,
        theta_ddot: np.ndarray,
        motor_torque: np.ndarray,
        fingertip_force: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`loads_and_cuff_forces` on θ-terms stacked per field (n, …) arrays.

        Args:
            stacked: ``constraint_jacobian`` (n, 3·n_loops, nv), ``mass_matrix`` (n, nv, nv),
                ``motion_direction``, ``velocity_bias``, ``gravity_vector`` (n, nv); with
                passive models ``human_angles`` [rad] and ``human_directions`` (n, n_h); with
                a contact ``fingertip_position`` [m], ``fingertip_lever`` [m/rad] (n, 3) and
                ``fingertip_jacobian`` (n, 3, nv) [m/rad] (the fields of
                :class:`ThetaTerms`, one row per state).
            theta_dot: θ̇ per state (n,) [rad/s].
            theta_ddot: θ̈ per state (n,) [rad/s²].
            motor_torque: τ_m per state (n,) [N·m].
            fingertip_force: Replaces the contact law's fingertip force (n, 3) [N].

        Returns:
            (fingertip force (n, 3) [N], cuff forces (n, n_loops, 3) [N]).
        """
        mech = self.mechanism
        jacobian = stacked["constraint_jacobian"]
        n, nv = len(jacobian), self.model.nv
        theta_dot = np.asarray(theta_dot, dtype=float)
        theta_ddot = np.asarray(theta_ddot, dtype=float)
        mass = stacked["mass_matrix"]
        direction = stacked["motion_direction"]
        bias = stacked["velocity_bias"]
        gravity = stacked["gravity_vector"]
        generalized = np.zeros((n, nv))
        generalized[:, self._theta_v] = np.asarray(motor_torque, dtype=float) - np.asarray(
            self.friction.torque(theta_dot), dtype=float
        )
        if self.has_joint_dissipation:
            generalized -= self.joint_dissipation(direction, theta_dot)
        if self.passive:
            angles, directions = stacked["human_angles"], stacked["human_directions"]
            generalized[:, self._human_v] -= self.human_joint_torques(angles, directions, theta_dot)
        given = fingertip_force
        fingertip_force = np.zeros((n, 3))
        if self._has_contact:
            tip, lever = stacked["fingertip_position"], stacked["fingertip_lever"]
            fingertip_force = (
                self.contact.fingertip_force(tip, lever, theta_dot)
                if given is None
                else np.asarray(given, dtype=float).reshape(n, 3)
            )
            generalized -= np.einsum("nij,ni->nj", stacked["fingertip_jacobian"], fingertip_force)
        rhs = (
            np.einsum("nij,nj->ni", mass, direction) * theta_ddot[:, None]
            + bias * (theta_dot**2)[:, None]
            + gravity
            - generalized
        )
        multipliers = self._least_norm_multipliers(jacobian, rhs)
        return fingertip_force, -multipliers.reshape(n, mech.n_loops, 3)

    def _least_norm_multipliers(self, jacobian: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """λ = A_dep (A_depᵀ A_dep)⁻¹ rhs_dep per state (n, 3·n_loops) [N]: compiled when the
        native stage is in use (one C call), else numpy's batched solve."""
        dependent = self.mechanism.dependent_indices
        if self._native is not None and len(jacobian):
            multipliers = native_stage.least_norm_multipliers(jacobian, rhs, dependent)
            if multipliers is not None:
                return multipliers
        jac_dep = jacobian[:, :, dependent]
        normal = np.einsum("nri,nrj->nij", jac_dep, jac_dep)
        solution = np.linalg.solve(normal, rhs[:, dependent, None])[..., 0]
        return np.einsum("nri,ni->nr", jac_dep, solution)

    def contact_gap(self, theta: float, theta_dot: float) -> float:
        """Contact gap g = min(δ, δ + (c/k) δ̇) [m]: the contact force acts iff g > 0."""
        if not self._has_contact:
            return -1.0
        terms = self.theta_terms(theta)
        depth, gradient = self.contact.penetration(terms.fingertip_position)
        return self.contact.gap(float(depth), float(gradient @ terms.fingertip_lever) * theta_dot)

    # ------------------------------------------------------------------ energy
    def energy(self, theta: float, theta_dot: float) -> tuple[float, float]:
        """(kinetic ½ I_eff θ̇², potential) [J] at θ [rad], θ̇ [rad/s]."""
        terms = self.theta_terms(theta)
        kinetic = 0.5 * terms.effective_inertia * theta_dot * theta_dot
        potential = float(pin.computePotentialEnergy(self.model, self.data, terms.q))
        return kinetic, potential

    def tabulate(self, theta_range: tuple[float, float] | None = None, points: int = 1025):
        """Tabulate every θ-only term once (see :class:`~twin.tabulated.TabulatedDynamics`)."""
        from .tabulated import TabulatedDynamics

        return TabulatedDynamics(self, theta_range=theta_range, points=points)

    def reset(self) -> None:
        """Forget the warm start (the next closure starts from the reference branch)."""
        self._last = None
        if self._native is not None:
            self._native.forget()

    @property
    def uses_native(self) -> bool:
        """Whether θ-terms are evaluated by the compiled stage (see :attr:`native_status`)."""
        return self._native is not None

    @property
    def has_contact(self) -> bool:
        """Whether a fingertip contact model is active."""
        return self._has_contact
