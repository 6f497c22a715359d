"""Fingertip contact models: what the environment does to the fingertip.

Every model is penetration based: a depth δ(p) ≥ 0 of the fingertip p into an obstacle
and its gradient ∇δ (a unit vector). For a compliant contact (:class:`ElasticObject`) the
normal force magnitude is F = max(0, k δ + c δ̇) while δ > 0, and the force the
fingertip exerts on the obstacle is f_tip = F ∇δ; it enters the reduced equation as
τ_ext = (J_ce B)ᵀ f_tip = F dδ/dθ
(paper eq. 21). :class:`IsometricHold` is rigid: the integrator locks the crank on it and
the force comes from statics (see :mod:`twin.integrator`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .exceptions import SpecError

__all__ = ["ContactModel", "ElasticObject", "FreeMotion", "IsometricHold"]


def _check(name: str, value: float, positive: bool = False) -> None:
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise SpecError(
            f"contact {name} must be finite and {'> 0' if positive else '≥ 0'}, got {value!r}"
        )


class ContactModel:
    """Base class of penetration-based contacts.

    Attributes:
        stiffness: k [N/m].
        damping: c [N·s/m].
    """

    stiffness: float = 0.0
    damping: float = 0.0
    #: A rigid stop (locks the crank) rather than a penalty law.
    rigid: bool = False
    #: A rigid stop's hold pose: the crank angle where it holds the fingertip [rad] (NaN
    #: for a penalty contact).
    crank_angle: float = math.nan

    def bind(self, mechanism) -> ContactModel:
        """Resolve anything that depends on the mechanism (default: nothing)."""
        return self

    def penetration(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth δ [m] (…,) and unit gradient ∇δ (…, 3) at fingertip positions (…, 3) [m]."""
        raise NotImplementedError

    def crank_depth(self, theta):
        """A rigid stop's gap along the path at crank angles θ [rad] → [m] (…).

        Only a rigid stop (``rigid = True``, e.g. :class:`IsometricHold`) has one: the
        integrator locks the crank where it turns positive.

        Raises:
            SpecError: This is a penalty contact (``rigid = False``).
        """
        raise SpecError(
            f"{type(self).__name__} is a penalty contact (rigid = False): only a rigid stop "
            "such as IsometricHold has a crank-angle gap"
        )

    def normal_kinematics(self, position: np.ndarray, lever: np.ndarray) -> tuple[float, float]:
        """(δ [m], dδ/dθ = ∇δ · J_ce B [m/rad]) at one fingertip position (3,) [m].

        ``lever`` is the fingertip velocity per crank velocity J_ce B (3,) [m/rad]. Scalar
        hot path of the integrator; subclasses override it with plain float arithmetic.
        """
        depth, gradient = self.penetration(position)
        return float(depth), float(gradient @ lever)

    def fingertip_force(self, position, lever, crank_velocity) -> np.ndarray:
        """Force the fingertip exerts on the environment (…, 3) [N], vectorised.

        Args:
            position: Fingertip positions (…, 3) [m].
            lever: J_ce B at them (…, 3) [m/rad].
            crank_velocity: θ̇ (…) [rad/s].
        """
        depth, gradient = self.penetration(position)
        rate = (gradient * lever).sum(axis=-1) * crank_velocity
        return np.asarray(self.force_magnitude(depth, rate))[..., None] * gradient

    def gap(self, depth: float, depth_rate: float) -> float:
        """Contact gap g = min(δ, δ + (c/k) δ̇) [m]: the force acts iff g > 0 (scalars)."""
        if self.stiffness <= 0.0:
            return float(depth)
        return float(min(depth, depth + self.damping / self.stiffness * depth_rate))

    def force_magnitude(self, depth, depth_rate):
        """Normal force F [N] from depth δ [m] and its rate δ̇ [m/s] (scalar or arrays)."""
        if isinstance(depth, float) and isinstance(depth_rate, float):
            if depth <= 0.0:
                return 0.0
            return max(self.stiffness * depth + self.damping * depth_rate, 0.0)
        depth = np.asarray(depth, dtype=float)
        force = self.stiffness * depth + self.damping * np.asarray(depth_rate, dtype=float)
        return np.where(depth > 0.0, np.maximum(force, 0.0), 0.0)


@dataclass(frozen=True)
class FreeMotion(ContactModel):
    """No contact: the fingertip moves freely (f_tip = 0)."""

    def penetration(self, position):
        position = np.asarray(position, dtype=float)
        return np.full(position.shape[:-1], -1.0), np.zeros(position.shape)


@dataclass(frozen=True)
class ElasticObject(ContactModel):
    """An elastic cylinder (axis +y, the joint axes) that the fingertip presses into.

    Attributes:
        center: Cylinder axis position (x, z) in the model frame [m].
        radius: Cylinder radius [m].
        stiffness: k [N/m].
        damping: c [N·s/m].
    """

    center: tuple[float, float] = (0.08, -0.03)
    radius: float = 0.02
    stiffness: float = 2000.0
    damping: float = 2.0

    def __post_init__(self) -> None:
        _check("radius", self.radius, positive=True)
        _check("stiffness", self.stiffness)
        _check("damping", self.damping)

    @classmethod
    def touching_at(
        cls, mechanism, crank_angle: float, radius: float, stiffness: float, damping: float = 2.0
    ) -> ElasticObject:
        """An object whose surface the fingertip reaches at ``crank_angle`` [rad].

        The centre lies along the fingertip's direction of motion at that angle, one radius
        [m] beyond the fingertip.
        """
        q = mechanism.close(crank_angle)
        tip = mechanism.frame_position(q, mechanism.contact_frame)
        motion = mechanism.frame_jacobian(q, mechanism.contact_frame) @ mechanism.motion_direction(
            q
        )
        direction = motion / np.linalg.norm(motion)
        center = tip + radius * direction
        return cls((float(center[0]), float(center[2])), radius, stiffness, damping)

    def penetration(self, position):
        if isinstance(position, np.ndarray) and position.shape == (3,):  # scalar fast path
            dx, dz = position[0] - self.center[0], position[2] - self.center[1]
            distance = math.hypot(dx, dz)
            scale = -1.0 / max(distance, 1e-12)
            return self.radius - distance, np.array([dx * scale, 0.0, dz * scale])
        position = np.asarray(position, dtype=float)
        offset = np.stack(
            [
                position[..., 0] - self.center[0],
                np.zeros(position.shape[:-1]),
                position[..., 2] - self.center[1],
            ],
            axis=-1,
        )
        distance = np.sqrt((offset**2).sum(axis=-1))
        outward = offset / np.maximum(distance, 1e-12)[..., None]
        return self.radius - distance, -outward

    def normal_kinematics(self, position: np.ndarray, lever: np.ndarray) -> tuple[float, float]:
        x, _, z = position.tolist()
        lever_x, _, lever_z = lever.tolist()
        dx, dz = x - self.center[0], z - self.center[1]
        distance = math.hypot(dx, dz)
        return self.radius - distance, -(dx * lever_x + dz * lever_z) / max(distance, 1e-12)


@dataclass(frozen=True)
class IsometricHold(ContactModel):
    """A rigid unilateral stop that holds the fingertip where it is at ``crank_angle``.

    The stop is a plane normal to the fingertip's direction of motion at that crank angle.
    It is not a penalty wall: the integrator locks θ when the fingertip reaches it (a
    plastic impact: θ̇ → 0, the kinetic energy lost is reported), and while locked the
    fingertip force comes from statics, F = (τ_m − τ_pass(θ, 0) − G(θ) − τ_fric(0)) / (dδ/dθ),
    and the cuff forces from the loop multipliers at θ̇ = θ̈ = 0. The lock releases when F
    would turn negative. Its penalty law is zero everywhere (``stiffness = damping = 0``).

    The plane gives the force direction; whether the hold is reached is decided along the
    path, by the crank angle (:meth:`crank_depth`): the fingertip's path curves, so far from
    the hold pose it can lie on either side of the plane.

    Attributes:
        crank_angle: Crank angle at which the fingertip meets the stop [rad].
        point: Stop point (the fingertip at ``crank_angle``) [m]; set by :meth:`bind`.
        normal: Unit stop normal along the fingertip motion; set by :meth:`bind`.
        reach: |J_ce B| at ``crank_angle`` [m/rad] (fingertip travel per crank angle); set
            by :meth:`bind`.
    """

    crank_angle: float = 1.0
    point: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    reach: float | None = None
    rigid = True

    def __post_init__(self) -> None:
        if not math.isfinite(self.crank_angle):
            raise SpecError(f"isometric crank_angle must be finite, got {self.crank_angle!r}")

    def bind(self, mechanism) -> IsometricHold:
        q = mechanism.close(self.crank_angle)
        tip = mechanism.frame_position(q, mechanism.contact_frame)
        motion = mechanism.frame_jacobian(q, mechanism.contact_frame) @ mechanism.motion_direction(
            q
        )
        reach = float(np.linalg.norm(motion))
        normal = motion / reach
        return IsometricHold(self.crank_angle, tuple(tip.tolist()), tuple(normal.tolist()), reach)

    def crank_depth(self, theta):
        """How far past the hold pose the crank is, (θ − θ_hold)·|J_ce B|_hold [m] (…).

        The gap of the rigid stop: positive past the hold pose (the fingertip moves along
        the stop normal as θ grows there), equal to the plane's depth to first order.
        """
        if self.reach is None:
            raise SpecError("IsometricHold must be bound to a mechanism (ReducedDynamics does it)")
        return (np.asarray(theta, dtype=float) - self.crank_angle) * self.reach

    def penetration(self, position):
        if self.point is None or self.normal is None:
            raise SpecError("IsometricHold must be bound to a mechanism (ReducedDynamics does it)")
        position = np.asarray(position, dtype=float)
        normal = np.asarray(self.normal)
        depth = (position - np.asarray(self.point)) @ normal
        return depth, np.broadcast_to(normal, position.shape).copy()

    def normal_kinematics(self, position: np.ndarray, lever: np.ndarray) -> tuple[float, float]:
        if self.point is None or self.normal is None:
            raise SpecError("IsometricHold must be bound to a mechanism (ReducedDynamics does it)")
        x, y, z = position.tolist()
        lever_x, lever_y, lever_z = lever.tolist()
        px, py, pz = self.point
        nx, ny, nz = self.normal
        return (
            (x - px) * nx + (y - py) * ny + (z - pz) * nz,
            lever_x * nx + lever_y * ny + lever_z * nz,
        )
