"""Closed-chain models as published: load/assembly cost and close() cost over many turns.

Prints two tables (times are wall-clock medians on this machine; nothing is asserted):

1. load time of each hand-written test model in tests/urdf/ (URDF check, assembly,
   mobility check, reachable-range sweep) and where it assembled;
2. ``close(θ)`` without a guess on a fully rotating crank, for θ up to ten turns away from
   the reference: the cost must not grow with the turn count (periodic branch).

Run: ``PYTHONPATH=. .venv/bin/python bench/bench_models.py``.
"""

from __future__ import annotations

import contextlib
import math
import statistics
import time
from pathlib import Path

from twin import Mechanism, SpecError

ROOT = Path(__file__).resolve().parents[1]
MODELS = (
    "fourbar",
    "fourbar_stretched",
    "fourbar_collinear",
    "onshape_limits",
    "angle_wrap",
    "continuous_crank",
    "bad_inertia",
    "idle_spin",
)


def median_time(function, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def load_table() -> None:
    print("| model | load + range [ms] | outcome |")
    print("|---|---:|---|")
    for name in MODELS:
        path = ROOT / "tests" / "urdf" / f"{name}.urdf"

        def build(path=path):
            mech = Mechanism.from_urdf(path)
            mech.reachable_range()
            return mech

        try:
            mech = build()
            seconds = median_time(build, 5)
            low, high = mech.reachable_range()
            outcome = (
                f"range [{low:.3f}, {high:.3f}] rad, assembled at θ = {mech.reference_angle:.3f}"
            )
        except SpecError as error:
            seconds = median_time(lambda path=path: _refused(path), 5)
            outcome = f"refused: {str(error)[:70]}…"
        print(f"| {name} | {seconds * 1e3:.2f} | {outcome} |")


def _refused(path: Path) -> None:
    with contextlib.suppress(SpecError):
        Mechanism.from_urdf(path)


def close_table() -> None:
    print()
    print("| model | θ − θ0 [turns] | close(θ) [ms] |")
    print("|---|---:|---:|")
    for name in ("fourbar", "continuous_crank"):
        mech = Mechanism.from_urdf(ROOT / "tests" / "urdf" / f"{name}.urdf")
        mech.reachable_range()
        for turns in (0.1, 0.6, 1.6, 3.6, 10.6, -10.6):
            theta = mech.reference_angle + 2.0 * math.pi * turns
            seconds = median_time(lambda theta=theta, mech=mech: mech.close(theta), 50)
            print(f"| {name} | {turns:+.1f} | {seconds * 1e3:.3f} |")


if __name__ == "__main__":
    load_table()
    close_table()
