"""Crank friction: viscous plus a smooth (tanh) Coulomb term, paper eq. 19."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .exceptions import SpecError

__all__ = ["CrankFriction"]


@dataclass(frozen=True)
class CrankFriction:
    """τ_fric = b θ̇ + f_c tanh(θ̇ / ε), acting at the crank (B_θ = 1).

    Attributes:
        viscous: b [N·m·s/rad].
        coulomb: f_c [N·m].
        epsilon: ε, velocity scale of the tanh regularisation [rad/s].
    """

    viscous: float = 0.0
    coulomb: float = 0.0
    epsilon: float = 0.05

    def __post_init__(self) -> None:
        for name in ("viscous", "coulomb", "epsilon"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise SpecError(f"friction {name} must be finite and ≥ 0, got {value!r}")
        if self.epsilon == 0:
            raise SpecError("friction epsilon must be > 0 rad/s")

    def torque(self, crank_velocity):
        """Friction torque [N·m] at crank velocity θ̇ [rad/s] (scalar or array)."""
        if isinstance(crank_velocity, float | int):
            return self.viscous * crank_velocity + self.coulomb * math.tanh(
                crank_velocity / self.epsilon
            )
        velocity = np.asarray(crank_velocity, dtype=float)
        return self.viscous * velocity + self.coulomb * np.tanh(velocity / self.epsilon)
