"""The live mirror's per-output twin evaluation: the fast path against the full one, side by side.

What the ROS bridge runs once per output (``Mirror.evaluate_latest``: closure, joint states,
fingertip and cuff forces in world and frame axes, torque error), timed with
``time.thread_time`` (CPU of this thread) per evaluation, on a 1 kHz crank motion evaluated
every ``--every`` samples (10 = 100 Hz outputs):

- ``full``: the general path (``dyn.theta_terms(θ, q_guess=last_q)`` + ``dyn.state_from_terms``,
  a :class:`twin.State`), as on ``main`` before the fast path;
- ``fast``: ``Mirror._evaluate_fast`` (``dyn.theta_terms_continued`` + ``dyn.outputs_continued``).

Two regimes: ``hot`` (evaluations back to back) and ``paced`` (the thread sleeps the output
period between evaluations, as the bridge's device thread does: caches go cold, which is
most of the per-output cost in the bridge). Both paths run alternately in one process, so
the ratio is what means something on a loaded machine; the load average is printed.

Run: ``.venv/bin/python bench/bench_mirror_eval.py [--outputs 300] [--every 10]``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _mirror(fast: bool):
    from app.live.mirror import Mirror
    from twin import CrankFriction, Mechanism, ReducedDynamics
    from twin.passive import healthy_index_passive

    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    dyn = ReducedDynamics(
        mech, friction=CrankFriction(viscous=2e-3, coulomb=5e-3), passive=healthy_index_passive()
    )
    mirror = Mirror(mech, dyn)
    if not fast:
        mirror._outputs = None  # the general path (theta_terms + state_from_terms)
    return mirror


def _motion(n: int, reach: tuple[float, float]):
    lo, hi = reach
    t = 1e-3 * np.arange(n)
    mid, half = 0.5 * (lo + hi), 0.4 * (hi - lo)
    return t, mid + half * np.sin(1.3 * t), 1.3 * half * np.cos(1.3 * t), 0.02 * np.cos(0.7 * t)


def run(outputs: int, every: int, paced: bool) -> dict[str, float]:
    """Median and p90 CPU per evaluation [µs] of both paths, interleaved."""
    mirrors = {"full": _mirror(False), "fast": _mirror(True)}
    t, angle, velocity, torque = _motion(outputs * every + 1, mirrors["fast"].reachable)
    times: dict[str, list[float]] = {name: [] for name in mirrors}
    period = every * 1e-3
    for k in range(len(t)):
        for mirror in mirrors.values():
            assert mirror.admit_crank(50.0 + t[k], angle[k], velocity[k], torque[k])
        if k % every != every - 1:
            continue
        for name, mirror in mirrors.items():
            if paced:
                time.sleep(period / 2)
            start = time.thread_time()
            state = mirror.evaluate_latest()
            times[name].append(time.thread_time() - start)
            assert state is not None
    result: dict[str, float] = {}
    for name, values in times.items():
        values = values[5:]  # the first evaluations close from scratch
        result[f"{name}_p50"] = 1e6 * statistics.median(values)
        result[f"{name}_p90"] = 1e6 * float(np.quantile(values, 0.9))
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outputs", type=int, default=300, help="evaluations per path")
    parser.add_argument("--every", type=int, default=10, help="device samples per output")
    args = parser.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.1f} at start")
    print()
    print("| regime | full p50 µs | full p90 µs | fast p50 µs | fast p90 µs | ratio (p50) |")
    print("|---|---:|---:|---:|---:|---:|")
    for paced in (False, True):
        r = run(args.outputs, args.every, paced)
        ratio = r["full_p50"] / r["fast_p50"] if r["fast_p50"] > 0 else math.nan
        regime = f"paced ({args.every} ms apart)" if paced else "hot"
        print(
            f"| {regime} | {r['full_p50']:.1f} | {r['full_p90']:.1f} | {r['fast_p50']:.1f} "
            f"| {r['fast_p90']:.1f} | {ratio:.2f} |"
        )
    print()
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
