"""Exception hierarchy of the twin: every error the library raises is a :class:`TwinError`."""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "AssemblyFailed",
    "ClosureFailed",
    "FrameNotFound",
    "JointNotFound",
    "SimulationDiverged",
    "SpecError",
    "TwinError",
]


class TwinError(Exception):
    """Base class of every error raised by :mod:`twin`."""


class SpecError(TwinError):
    """A URDF or closure specification is malformed or inconsistent."""


def _listing(names: Iterable[str]) -> str:
    return ", ".join(repr(name) for name in names)


class FrameNotFound(TwinError):
    """A frame named in a closure spec or a call does not exist in the model.

    Attributes:
        name: The frame that was asked for.
        available: Every frame of the model.
    """

    def __init__(self, name: str, available: Iterable[str]):
        self.name = name
        self.available = tuple(available)
        super().__init__(f"frame {name!r} not in model; frames: [{_listing(self.available)}]")


class JointNotFound(TwinError):
    """A joint named in a closure spec or a call does not exist in the model.

    Attributes:
        name: The joint that was asked for.
        available: Every joint of the model (``universe`` excluded).
    """

    def __init__(self, name: str, available: Iterable[str]):
        self.name = name
        self.available = tuple(available)
        super().__init__(f"joint {name!r} not in model; joints: [{_listing(self.available)}]")


class ClosureFailed(TwinError):
    """The loop-closure problem Φ(q) = 0 has no accepted solution at this crank angle.

    Attributes:
        theta: Crank angle asked for [rad].
        residual: Largest loop gap of the best configuration found [m].
        reachable: Reachable crank interval ``(theta_min, theta_max)`` [rad], when known.
    """

    def __init__(
        self,
        theta: float,
        residual: float,
        reachable: tuple[float, float] | None = None,
        reason: str = "",
    ):
        self.theta = float(theta)
        self.residual = float(residual)
        self.reachable = reachable
        message = (
            f"loop closure failed at crank angle {self.theta:.6g} rad: "
            f"residual {self.residual:.3g} m"
        )
        if reason:
            message += f" ({reason})"
        if reachable is not None:
            message += f"; reachable crank range is [{reachable[0]:.4f}, {reachable[1]:.4f}] rad"
        super().__init__(message)


class SimulationDiverged(TwinError):
    """The integration left the reachable range or produced a non-finite state.

    Attributes:
        time: Simulation time at which it happened [s].
    """

    def __init__(self, time: float, message: str):
        self.time = float(time)
        super().__init__(f"simulation stopped at t = {self.time:.4f} s: {message}")


class AssemblyFailed(SpecError):
    """No assembled (closed, within limits, well-conditioned) pose was found at load.

    Attributes:
        gaps: Largest gap of each loop in the best configuration found {loop: gap [m]}.
    """

    def __init__(self, message: str, gaps: dict[str, float] | None = None):
        self.gaps = dict(gaps or {})
        super().__init__(message)
