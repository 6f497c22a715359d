"""Planned crank-torque profiles: ramp–hold–release segments and sequences of them."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .exceptions import SpecError

__all__ = ["ProfileSequence", "RampHoldRelease", "TorqueProfile"]


@dataclass(frozen=True)
class RampHoldRelease:
    """Linear ramp to a peak torque, hold, linear release, then rest at zero.

    Attributes:
        peak_torque: Motor torque held at the plateau [N·m] (negative extends).
        ramp_up: Ramp-up time [s].
        hold: Plateau time [s].
        ramp_down: Release time [s].
        rest: Zero-torque time after the release [s].
        start: Zero-torque time before the ramp [s].
    """

    peak_torque: float
    ramp_up: float = 0.5
    hold: float = 1.5
    ramp_down: float = 0.5
    rest: float = 0.0
    start: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.peak_torque):
            raise SpecError(f"peak_torque must be finite, got {self.peak_torque!r} N·m")
        for name in ("ramp_up", "hold", "ramp_down", "rest", "start"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise SpecError(f"{name} must be a finite time ≥ 0 s, got {value!r}")

    @property
    def duration(self) -> float:
        """Total time of the segment, rest included [s]."""
        return self.start + self.ramp_up + self.hold + self.ramp_down + self.rest

    def breakpoints(self) -> list[float]:
        """Times where the torque's slope changes [s]."""
        t1 = self.start
        t2 = t1 + self.ramp_up
        t3 = t2 + self.hold
        return [t1, t2, t3, t3 + self.ramp_down]

    def __call__(self, time: float) -> float:
        """Motor torque [N·m] at ``time`` [s] (zero outside the segment)."""
        t = time - self.start
        if t <= 0.0:
            return 0.0
        if t < self.ramp_up:
            return self.peak_torque * t / self.ramp_up
        t -= self.ramp_up
        if t <= self.hold:
            return self.peak_torque
        t -= self.hold
        if t < self.ramp_down:
            return self.peak_torque * (1.0 - t / self.ramp_down)
        return 0.0

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(times [s], torques [N·m]) of the piecewise-linear profile."""
        times = [0.0, *self.breakpoints(), self.duration]
        torques = [0.0, 0.0, self.peak_torque, self.peak_torque, 0.0, 0.0]
        return np.array(times), np.array(torques)

    def sample(self, times: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`__call__` over an array of times [s] → [N·m]."""
        return _sample_knots(self, times)


def _sample_knots(profile, times: np.ndarray) -> np.ndarray:
    knot_times, knot_torques = profile.knots()
    # np.interp needs increasing abscissae; zero-length phases make duplicates, which
    # np.interp resolves to the right-hand value, like __call__.
    return np.interp(np.asarray(times, dtype=float), knot_times, knot_torques, left=0.0, right=0.0)


@dataclass(frozen=True)
class ProfileSequence:
    """Segments played one after the other, the whole sequence repeated.

    Attributes:
        segments: The segments in order (each its own ``start`` and ``rest`` included).
        repetitions: How many times the sequence is played.
    """

    segments: tuple[RampHoldRelease, ...]
    repetitions: int = 1

    def __init__(self, segments: Sequence[RampHoldRelease], repetitions: int = 1):
        if not segments:
            raise SpecError("a profile sequence needs at least one segment")
        if not isinstance(repetitions, int) or repetitions < 1:
            raise SpecError(f"repetitions must be an integer ≥ 1, got {repetitions!r}")
        object.__setattr__(self, "segments", tuple(segments))
        object.__setattr__(self, "repetitions", repetitions)
        starts, t = [], 0.0
        for _ in range(repetitions):
            for segment in self.segments:
                starts.append(t)
                t += segment.duration
        object.__setattr__(self, "_starts", starts)
        object.__setattr__(self, "_duration", t)

    @property
    def duration(self) -> float:
        """Total time of the sequence [s]."""
        return self._duration  # type: ignore[attr-defined]

    def breakpoints(self) -> list[float]:
        """Times where the torque's slope changes [s]."""
        points: list[float] = []
        for index, start in enumerate(self._starts):  # type: ignore[attr-defined]
            segment = self.segments[index % len(self.segments)]
            points.extend(start + b for b in segment.breakpoints())
        return points

    def __call__(self, time: float) -> float:
        """Motor torque [N·m] at ``time`` [s]."""
        starts = self._starts  # type: ignore[attr-defined]
        index = bisect.bisect_right(starts, time) - 1
        if index < 0 or time >= self._duration:  # type: ignore[attr-defined]
            return 0.0
        return self.segments[index % len(self.segments)](time - starts[index])

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(times [s], torques [N·m]) of the piecewise-linear profile."""
        all_times, all_torques = [], []
        for index, start in enumerate(self._starts):  # type: ignore[attr-defined]
            times, torques = self.segments[index % len(self.segments)].knots()
            all_times.append(times + start)
            all_torques.append(torques)
        return np.concatenate(all_times), np.concatenate(all_torques)

    def sample(self, times: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`__call__` over an array of times [s] → [N·m]."""
        return _sample_knots(self, times)


TorqueProfile = RampHoldRelease | ProfileSequence
