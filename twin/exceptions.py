"""Exception hierarchy of the twin: every error the library raises is a :class:`TwinError`."""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "AssemblyFailed",
    "Cancelled",
    "ClosureFailed",
    "FrameNotFound",
    "JointNotFound",
    "SimulationDiverged",
    "SpecError",
    "StartsInContact",
    "ToleranceNotMet",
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


class ToleranceNotMet(TwinError):
    """The integrator cannot meet its error tolerance within its work limit.

    Attributes:
        tolerance: Requested local error per unit step [rad/s].
        time: Simulation time where it gave up [s].
        theta: Crank angle there [rad].
        reason: Which work limit was hit.
    """

    def __init__(self, tolerance: float, time: float, theta: float, reason: str):
        self.tolerance = float(tolerance)
        self.time = float(time)
        self.theta = float(theta)
        self.reason = reason
        super().__init__(
            f"the integrator cannot meet tolerance={self.tolerance:g} rad per second simulated "
            f"at t = {self.time:.6f} s, crank angle {self.theta:.6f} rad: {reason}; this is "
            "a stiff passage, not an end stop. Loosen `tolerance`, raise `max_substeps` / "
            "`max_evaluations`, or check the model there (inertia ratio, contact stiffness)"
        )


class StartsInContact(SpecError):
    """The run would start with the fingertip already inside a contact (wall or object).

    Attributes:
        theta0: Start crank angle [rad].
        contact_angle: Crank angle where the contact begins [rad] (NaN if unknown).
        depth: Penetration at the start [m].
    """

    def __init__(self, theta0: float, contact_angle: float, depth: float, what: str):
        self.theta0 = float(theta0)
        self.contact_angle = float(contact_angle)
        self.depth = float(depth)
        if what.startswith("isometric"):
            message = (
                f"the start crank angle {self.theta0:.4f} rad is already past the isometric "
                f"hold pose at crank angle {self.contact_angle:.4f} rad "
                f"({self.depth * 1e3:.3g} mm of fingertip travel); start below the hold "
                "angle (move theta0 or the hold) so the finger reaches it during the run"
            )
        else:
            where = (
                f" (the contact begins at crank angle {self.contact_angle:.4f} rad)"
                if self.contact_angle == self.contact_angle
                else ""
            )
            message = (
                f"the start crank angle {self.theta0:.4f} rad is already "
                f"{self.depth * 1e3:.3g} mm inside the {what}{where}; start outside it "
                f"(move theta0 or the {what}) so the finger reaches it during the run"
            )
        super().__init__(message)


class Cancelled(TwinError):
    """A long run was stopped by its caller's ``cancelled()`` check (nobody wants its result).

    Attributes:
        done: Work units finished when it stopped (e.g. samples of a batch).
        total: Work units of the whole run.
    """

    def __init__(self, done: int, total: int):
        self.done = int(done)
        self.total = int(total)
        super().__init__(f"cancelled by the caller after {self.done} of {self.total} samples")
