"""Passive (elastic + viscous) torques of the patient's finger joints.

Two forms are provided, both returning the *resisting* joint torque (positive opposes
flexion) that enters the reduced equation as τ_pass = Σ_i B_i τ_i (paper eq. 20):

* :class:`ExponentialPassive`, the paper's form τ = k (e^{α q} − 1) + d q̇;
* :class:`DoubleExponentialPassive`, the double-exponential fits of Kuo & Deshpande type
  (docs/model/literature.md), M(θ) = A (e^{−B(θ−E)} − 1) − C (e^{D(θ−F)} − 1). With the published
  index-finger parameters, M > 0 below the rest angle (it pulls an extended finger into
  flexion) and M < 0 above it, so the resisting torque is −M.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .exceptions import SpecError

__all__ = [
    "HEALTHY_INDEX",
    "DoubleExponentialPassive",
    "ExponentialPassive",
    "PassiveJoint",
    "has_builtin_law",
    "healthy_index_passive",
]

_DEG = math.pi / 180.0


def _check_finite(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise SpecError(f"{owner} {name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class ExponentialPassive:
    """Paper eq. 20: τ = k (e^{α q} − 1) + d q̇.

    Attributes:
        joint: Human joint name (e.g. ``"mcp"``).
        stiffness: k [N·m].
        alpha: α [1/rad].
        damping: d [N·m·s/rad].
    """

    joint: str
    stiffness: float
    alpha: float
    damping: float = 0.0

    def __post_init__(self) -> None:
        _check_finite("passive", stiffness=self.stiffness, alpha=self.alpha, damping=self.damping)

    def elastic_torque(self, angle):
        """Resisting elastic torque [N·m] at joint angle q [rad] (scalar or array)."""
        return self.stiffness * (np.exp(self.alpha * np.asarray(angle)) - 1.0)

    def torque(self, angle, angular_velocity):
        """Resisting torque [N·m] at q [rad], q̇ [rad/s]."""
        if isinstance(angle, float) and isinstance(angular_velocity, float):
            return (
                self.stiffness * (math.exp(self.alpha * angle) - 1.0)
                + self.damping * angular_velocity
            )
        return self.elastic_torque(angle) + self.damping * np.asarray(angular_velocity)

    def stiffness_at(self, angle: float) -> float:
        """dτ/dq [N·m/rad] at q [rad]."""
        return float(self.stiffness * self.alpha * math.exp(self.alpha * angle))

    def rest_angle(self) -> float:
        """Angle of zero elastic torque [rad]."""
        return 0.0

    def scalar_torque(self) -> Callable[[float, float], float]:
        """:meth:`torque` for float arguments with the parameters bound (integrator hot path)."""
        stiffness, alpha, damping, exp = self.stiffness, self.alpha, self.damping, math.exp

        def torque(angle: float, angular_velocity: float) -> float:
            return stiffness * (exp(alpha * angle) - 1.0) + damping * angular_velocity

        return torque


@dataclass(frozen=True)
class DoubleExponentialPassive:
    """Double-exponential passive moment, SI parameters.

    M(q) = A (e^{−B (q − E)} − 1) − C (e^{D (q − F)} − 1); resisting torque −M(q) + d q̇.

    Attributes:
        joint: Human joint name.
        A: Extension-side amplitude [N·m].
        B: Extension-side rate [1/rad].
        C: Flexion-side amplitude [N·m].
        D: Flexion-side rate [1/rad].
        E: Extension-side offset angle [rad].
        F: Flexion-side offset angle [rad].
        damping: d [N·m·s/rad].
    """

    joint: str
    A: float
    B: float
    C: float
    D: float
    E: float
    F: float
    damping: float = 0.0

    def __post_init__(self) -> None:
        _check_finite(
            "passive",
            A=self.A,
            B=self.B,
            C=self.C,
            D=self.D,
            E=self.E,
            F=self.F,
            damping=self.damping,
        )

    @classmethod
    def from_published(
        cls,
        joint: str,
        A_Nmm: float,
        B_per_deg: float,
        C_Nmm: float,
        D_per_deg: float,
        E_deg: float,
        F_deg: float,
        damping: float = 0.0,
    ) -> DoubleExponentialPassive:
        """Build from the published units (θ in degrees, moment in N·mm).

        Args:
            joint: Human joint name.
            A_Nmm: A [N·mm].
            B_per_deg: B [1/deg].
            C_Nmm: C [N·mm].
            D_per_deg: D [1/deg].
            E_deg: E [deg].
            F_deg: F [deg].
            damping: d [N·m·s/rad].
        """
        return cls(
            joint,
            A=A_Nmm * 1e-3,
            B=B_per_deg / _DEG,
            C=C_Nmm * 1e-3,
            D=D_per_deg / _DEG,
            E=E_deg * _DEG,
            F=F_deg * _DEG,
            damping=damping,
        )

    def moment(self, angle):
        """Published-sign passive moment M(q) [N·m] (positive pulls toward flexion)."""
        if isinstance(angle, float):
            return self.A * (math.exp(-self.B * (angle - self.E)) - 1.0) - self.C * (
                math.exp(self.D * (angle - self.F)) - 1.0
            )
        q = np.asarray(angle)
        return self.A * (np.exp(-self.B * (q - self.E)) - 1.0) - self.C * (
            np.exp(self.D * (q - self.F)) - 1.0
        )

    def elastic_torque(self, angle):
        """Resisting elastic torque −M(q) [N·m] at q [rad]."""
        return -self.moment(angle)

    def torque(self, angle, angular_velocity):
        """Resisting torque [N·m] at q [rad], q̇ [rad/s]."""
        if isinstance(angle, float) and isinstance(angular_velocity, float):
            return -self.moment(angle) + self.damping * angular_velocity
        return self.elastic_torque(angle) + self.damping * np.asarray(angular_velocity)

    def stiffness_at(self, angle: float) -> float:
        """dτ/dq [N·m/rad] of the resisting torque at q [rad]."""
        return float(
            self.A * self.B * math.exp(-self.B * (angle - self.E))
            + self.C * self.D * math.exp(self.D * (angle - self.F))
        )

    def rest_angle(self) -> float:
        """Angle of zero passive moment [rad] (searched in [−90°, 180°])."""
        return float(brentq(lambda q: float(self.moment(q)), -math.pi / 2, math.pi))

    def scalar_torque(self) -> Callable[[float, float], float]:
        """:meth:`torque` for float arguments with the parameters bound (integrator hot path)."""
        A, B, C, D, E, F = self.A, self.B, self.C, self.D, self.E, self.F
        damping, exp = self.damping, math.exp

        def torque(angle: float, angular_velocity: float) -> float:
            moment = A * (exp(-B * (angle - E)) - 1.0) - C * (exp(D * (angle - F)) - 1.0)
            return damping * angular_velocity - moment

        return torque


PassiveJoint = ExponentialPassive | DoubleExponentialPassive


def has_builtin_law(model) -> bool:
    """Whether ``model`` computes its torque with the built-in formula of its class.

    False for a subclass that overrides :meth:`torque`, :meth:`elastic_torque` or
    :meth:`scalar_torque` (its own law), and for any other object with a ``torque`` method;
    the fast paths that inline the built-in formula must ask such a model for its torque.
    """
    for base in (ExponentialPassive, DoubleExponentialPassive):
        if isinstance(model, base):
            kind = type(model)
            return all(
                getattr(kind, name) is getattr(base, name)
                for name in ("torque", "elastic_torque", "scalar_torque")
            )
    return False


#: Healthy index finger, published units (A N·mm, B 1/deg, C N·mm, D 1/deg, E deg, F deg):
#: Kuo & Deshpande-type double-exponential fits (docs/model/literature.md; no DIP fit exists;
#: patients/literature.py documents the DIP assumption used for patient profiles).
HEALTHY_INDEX: dict[str, tuple[float, float, float, float, float, float]] = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
}


def healthy_index_passive(
    damping: float = 5e-3, joints: tuple[str, ...] = ("mcp", "pip")
) -> list[DoubleExponentialPassive]:
    """Passive models of a healthy index finger's MCP and PIP.

    Args:
        damping: Joint damping d [N·m·s/rad].
        joints: Which of :data:`HEALTHY_INDEX` to include.
    """
    return [
        DoubleExponentialPassive.from_published(joint, *HEALTHY_INDEX[joint], damping=damping)
        for joint in joints
    ]
