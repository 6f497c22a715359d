"""Where the 500-sample uncertainty run's time goes outside the integration (issue 10).

The run of ``bench/bench_analysis.py`` (500 prior samples × the 5 s ramp–hold–release plan
at 1 kHz, free motion and an elastic object), split into its stages, each timed as process
CPU time (median of ``--repeat``; robust to the shared machine's load, unlike wall time):
the rest angles of every sample, the batch integration (``simulate_batch``), the derived
outputs at the 200 band rows (joint angles, fingertip and cuff forces), and the whole
``run_uncertainty``; "outside" is whole − integration. The script imports ``twin`` from
``PYTHONPATH``, so the same file measures another checkout side by side::

    PYTHONPATH=$PWD .venv/bin/python bench/bench_uncertainty_stages.py [--repeat 5] [--label x]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    Mechanism,
    RampHoldRelease,
    ReducedDynamics,
)
from twin.analysis.batch import BatchDynamics, simulate_batch
from twin.analysis.inverse import PlanLimits
from twin.analysis.uncertainty import prior_samples, run_uncertainty

HEALTHY = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
    "dip": (0.3496, 0.05, 1.17345, 0.05, 29.30, 16.31),
}
PLAN = RampHoldRelease(0.06, 1.0, 2.0, 1.0, rest=1.0)  # 5 s, as bench_analysis.py
R = math.radians
LIMITS = PlanLimits(
    10.0, 15.0, R(90), {"mcp": (0.0, R(90)), "pip": (0.0, R(100)), "dip": (0.0, R(90))}
)


def cpu(function, repeat: int) -> float:
    """Median process CPU time [s] of ``function()``."""
    times = []
    for _ in range(repeat):
        start = time.process_time()
        function()
        times.append(time.process_time() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--label", default="this checkout")
    args = parser.parse_args()
    from pathlib import Path

    import twin

    urdf = Path(twin.__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"
    mech = Mechanism.from_urdf(urdf)
    passive = [
        DoubleExponentialPassive.from_published(j, A, B, C, D, E, F, 5e-3)
        for j, (A, B, C, D, E, F) in HEALTHY.items()
    ]
    friction = CrankFriction(1e-3, 3e-3, 0.05)
    contact = ElasticObject.touching_at(mech, 1.1, 0.02, 2500.0, 2.0)
    tables = {
        "free motion": ReducedDynamics(mech, friction=friction, passive=passive),
        "elastic object": ReducedDynamics(
            mech, friction=friction, passive=passive, contact=contact
        ),
    }
    print(f"({args.label}; load average {os.getloadavg()[0]:.1f} at start)\n")
    print(
        "| scenario | rest angles | integration | outputs (200 rows) | whole run | "
        "outside the integration |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, dyn in tables.items():
        table = dyn.tabulate((-0.44, 1.84))
        params = prior_samples(table, 500, seed=1)
        batch = BatchDynamics(table)
        theta0 = batch.contact_start(batch.rest_angles(params))
        run = simulate_batch(table, PLAN, PLAN.duration, params, theta0=theta0, dynamics=batch)
        rows = np.unique(np.linspace(0, len(run.time) - 1, 200).round().astype(int))
        rest = cpu(lambda b=batch, p=params: b.rest_angles(p), args.repeat)
        integrate = cpu(
            lambda t=table, p=params, b=batch, s=theta0: simulate_batch(
                t, PLAN, PLAN.duration, p, theta0=s, dynamics=b
            ),
            args.repeat,
        )
        outputs = cpu(lambda r=run, i=rows: r.outputs(i), args.repeat)
        whole = cpu(
            lambda t=table, p=params, b=batch: run_uncertainty(t, PLAN, p, LIMITS, dynamics=b),
            args.repeat,
        )
        print(
            f"| {name} | {rest * 1e3:.0f} ms | {integrate:.3f} s | {outputs * 1e3:.0f} ms | "
            f"{whole:.3f} s | {(whole - integrate) * 1e3:.0f} ms |"
        )
    print(f"\n(load average {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
