"""Isometric holds in the uncertainty batch: how many samples fail (issue 10, twin trust).

A rigid hold released on τ_m(t) left the crank on the stop with a gap of rounding size; the
lock test re-locked it there at once, lock → release → lock with no time passing, until
"more than 20000 sub-steps" (first seen: sample 253 of ``prior_samples(table, 300, seed=1)``
with ``IsometricHold(0.9)`` under bench/bench_analysis.py's 5 s plan). This sweeps hold
angles and seeds of that batch and counts the samples that raise ``ToleranceNotMet`` (a
failing sample is dropped and the rest re-run, so every failure is counted), with the
process CPU time of the sweep.

Run: ``.venv/bin/python bench/bench_hold.py`` (about half a minute on 2 cores; the load
average is printed, since the cores are shared). ``--quick`` runs one hold angle.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_analysis import LIMITS, PLAN, REPO, passive

from twin import CrankFriction, IsometricHold, Mechanism, ReducedDynamics
from twin.analysis.batch import BatchDynamics
from twin.analysis.uncertainty import prior_samples, run_uncertainty
from twin.exceptions import ToleranceNotMet

HOLDS = (0.8, 0.9, 1.0, 1.1, 1.2)
SEEDS = (0, 1, 2, 3)
SAMPLES = 300


def failures(table, seed: int) -> list[int]:
    """Indices of the samples of ``prior_samples(table, SAMPLES, seed)`` that fail."""
    params = prior_samples(table, SAMPLES, seed=seed)
    dynamics = BatchDynamics(table)
    keep = np.arange(SAMPLES)
    failed: list[int] = []
    while len(keep):
        try:
            run_uncertainty(table, PLAN, params.take(keep), LIMITS, dynamics=dynamics)
            break
        except ToleranceNotMet as error:
            k = int(str(error.reason).split("batch sample ", 1)[1].split(":", 1)[0])
            failed.append(int(keep[k]))
            keep = np.delete(keep, k)
    return sorted(failed)


def main() -> None:
    holds = HOLDS[1:2] if "--quick" in sys.argv else HOLDS
    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    friction = CrankFriction(1e-3, 3e-3, 0.05)
    print(
        f"# isometric holds in the uncertainty batch — {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.1f} at start\n"
    )
    print(f"{SAMPLES} prior samples × the 5 s plan of bench_analysis.py, seeds {list(SEEDS)}\n")
    print("| hold angle | failing samples (seed: indices) | of | sweep CPU time |")
    print("|---:|---|---:|---:|")
    for hold in holds:
        table = ReducedDynamics(
            mech, friction=friction, passive=passive(), contact=IsometricHold(hold)
        ).tabulate((-0.44, 1.84))
        start = time.process_time()
        found = {seed: failures(table, seed) for seed in SEEDS}
        cpu = time.process_time() - start
        text = ", ".join(f"{s}: {v}" for s, v in found.items() if v) or "none"
        total = sum(len(v) for v in found.values())
        print(f"| {hold:.2f} rad | {total} ({text}) | {SAMPLES * len(SEEDS)} | {cpu:.1f} s |")
    print(f"\n(load average at the end {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
