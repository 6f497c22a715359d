"""Independent oracles of the load laws and of the constrained dynamics (issue 16).

Everything here is written from the formulas of the published method and docs/model/, never from the
code under test: the loads are computed from their parameters, the multibody terms from a
fresh Pinocchio model (its own gravity), and θ̈ from the full KKT system
[M Aᵀ; A 0][q̈; −λ] = [τ − h; −Ȧ q̇]. Only the closed configuration q(θ), the motion
direction B and the loop Jacobians come from :class:`twin.Mechanism` (checked against
Freudenstein and central differences in their own tests).

Load specifications are plain tuples so that one table of cases can build the twin's
objects *and* feed these formulas:

* passive: ``("exp", joint, k [N·m], α [1/rad], d [N·m·s/rad])`` or
  ``("dexp", joint, A [N·m], B [1/rad], C [N·m], D [1/rad], E [rad], F [rad], d)``;
* friction: ``(b [N·m·s/rad], f_c [N·m], ε [rad/s])``;
* contact: ``("cylinder", (x, z) [m], radius [m], k [N/m], c [N·s/m])``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from twin import CrankFriction, DoubleExponentialPassive, ElasticObject, ExponentialPassive

__all__ = [
    "LoadCase",
    "contact_oracle",
    "friction_oracle",
    "kkt_oracle",
    "passive_oracle",
    "pinocchio_loop_constraints",
]


def passive_oracle(spec: tuple, angle: float, velocity: float) -> float:
    """Resisting passive torque [N·m] at joint angle [rad] and joint velocity [rad/s].

    Paper eq. 20, τ = k (e^{αq} − 1) + d q̇; double exponential (docs/model/literature.md) with the
    published moment M = A (e^{−B(q−E)} − 1) − C (e^{D(q−F)} − 1) and τ = −M + d q̇.
    """
    if spec[0] == "exp":
        _, _, k, alpha, d = spec
        return k * (math.exp(alpha * angle) - 1.0) + d * velocity
    _, _, A, B, C, D, E, F, d = spec
    moment = A * (math.exp(-B * (angle - E)) - 1.0) - C * (math.exp(D * (angle - F)) - 1.0)
    return -moment + d * velocity


def friction_oracle(spec: tuple | None, crank_velocity: float) -> float:
    """Paper eq. 19: τ_fric = b θ̇ + f_c tanh(θ̇/ε) [N·m]."""
    if spec is None:
        return 0.0
    b, fc, eps = spec
    return b * crank_velocity + fc * math.tanh(crank_velocity / eps)


def contact_oracle(spec: tuple | None, tip: np.ndarray, tip_velocity: np.ndarray) -> np.ndarray:
    """Force the fingertip exerts on a cylinder (axis +y) [N], (3,).

    Depth δ = r − |p − c| (in the x-z plane), unit normal n = −(p − c)/|p − c| (the
    direction in which the depth grows), δ̇ = n · ṗ, F = max(0, k δ + c δ̇) for δ > 0.
    """
    if spec is None:
        return np.zeros(3)
    _, (cx, cz), radius, k, c = spec
    offset = np.array([tip[0] - cx, 0.0, tip[2] - cz])
    distance = float(np.linalg.norm(offset))
    depth = radius - distance
    if depth <= 0.0:
        return np.zeros(3)
    normal = -offset / distance
    force = max(0.0, k * depth + c * float(normal @ tip_velocity))
    return force * normal


@dataclass(frozen=True)
class LoadCase:
    """One row of the load table: gravity, friction, passive joints, contact."""

    name: str
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    friction: tuple | None = None
    passive: tuple[tuple, ...] = ()
    contact: tuple | None = None

    def twin_objects(self) -> dict:
        """The twin's own objects for this case (keyword arguments of ReducedDynamics)."""
        passive = []
        for spec in self.passive:
            if spec[0] == "exp":
                passive.append(ExponentialPassive(spec[1], spec[2], spec[3], spec[4]))
            else:
                passive.append(DoubleExponentialPassive(spec[1], *spec[2:8], damping=spec[8]))
        contact = None
        if self.contact is not None:
            _, center, radius, k, c = self.contact
            contact = ElasticObject(tuple(center), radius, k, c)
        return {
            "gravity": self.gravity,
            "friction": CrankFriction(*self.friction) if self.friction else None,
            "passive": passive,
            "contact": contact,
        }


def kkt_oracle(
    mech, case: LoadCase, theta: float, theta_dot: float, motor_torque: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """(θ̈ [rad/s²], cuff forces (n_loops, 3) [N], fingertip force (3,) [N]) from the KKT system.

    The generalized load τ is assembled here from the formulas of this module: the motor
    and friction at the crank, minus each passive torque at its human joint, minus
    J_ceᵀ f_tip; M and h = C q̇ + g come from a fresh Pinocchio model with the case's gravity.
    """
    model = pin.Model(mech.model)
    model.gravity.linear = np.asarray(case.gravity, dtype=float)
    data = model.createData()
    q = mech.close(theta)
    v = mech.motion_direction(q) * theta_dot
    tau = np.zeros(model.nv)
    tau[mech.independent_index] = motor_torque - friction_oracle(case.friction, theta_dot)
    for spec in case.passive:
        joint = model.joints[model.getJointId(spec[1])]
        tau[joint.idx_v] -= passive_oracle(spec, float(q[joint.idx_q]), float(v[joint.idx_v]))
    tip_force = np.zeros(3)
    if case.contact is not None:
        frame = model.getFrameId(mech.contact_frame)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        jacobian = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        tip_force = contact_oracle(case.contact, data.oMf[frame].translation, jacobian @ v)
        tau -= jacobian.T @ tip_force
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.rnea(model, data, q, v, np.zeros(model.nv))
    A = mech.constraint_jacobian(q)
    A_dot = mech.constraint_jacobian_time_variation(q, v)
    m = A.shape[0]
    kkt = np.block([[M, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([tau - h, -A_dot @ v])
    solution = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    q_ddot, multipliers = solution[: model.nv], -solution[model.nv :]
    return float(q_ddot[mech.independent_index]), -multipliers.reshape(-1, 3), tip_force


def pinocchio_loop_constraints(model, mech):
    """Pinocchio's own rigid loop constraints (3-D, world-aligned) for ``constraintDynamics``.

    Returns:
        ``(data, constraint_models, constraint_datas)`` initialised with
        ``pin.initConstraintDynamics``: an oracle independent of the reduced model.
    """
    data = model.createData()
    constraints = pin.StdVec_RigidConstraintModel()
    for frame_a, frame_b in mech.loop_frame_ids:
        a, b = model.frames[frame_a], model.frames[frame_b]
        constraints.append(
            pin.RigidConstraintModel(
                pin.ContactType.CONTACT_3D,
                model,
                a.parentJoint,
                a.placement,
                b.parentJoint,
                b.placement,
                pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
            )
        )
    constraint_data = pin.StdVec_RigidConstraintData()
    for constraint in constraints:
        constraint_data.append(constraint.createData())
    pin.initConstraintDynamics(model, data, constraints, constraint_data)
    return data, constraints, constraint_data
