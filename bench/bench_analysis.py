"""Benchmarks of identification, inverse planning and the uncertainty batch (issue 5).

Prints Markdown tables:
1. the batch twin: 500 parameter samples × a 5 s plan at 1 kHz, every sample error
   controlled (DP5(4), the compiled loop per sample): integration alone and the whole
   uncertainty run with bands and exceedance, wall and CPU time (the CPU time is less
   sensitive to the shared machine's load), against 500 serial ``simulate`` runs, and how
   far sample 0 is from the serial run of the same inputs;
2. inverse planning: wall time and simulations per target (tables prebuilt, as the service
   caches them);
3. identification: fit time of an 11 s session at 1 kHz and the coverage of its intervals
   over seeded noise trials.

Run: ``.venv/bin/python bench/bench_analysis.py`` (about a minute on 2 cores; the machine's
load average is printed with the numbers, since the cores are shared).
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    Mechanism,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    simulate,
)
from twin.analysis.batch import BatchDynamics, BatchParameters, simulate_batch
from twin.analysis.identify import identify, synthetic_dataset
from twin.analysis.inverse import Infeasible, PlanLimits, Target, plan_inverse, rest_crank_angle
from twin.analysis.uncertainty import prior_samples, run_uncertainty

REPO = Path(__file__).resolve().parents[1]
HEALTHY = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
    "dip": (0.3496, 0.05, 1.17345, 0.05, 29.30, 16.31),
}
PLAN = RampHoldRelease(0.06, 1.0, 2.0, 1.0, rest=1.0)  # 5 s
R = math.radians
LIMITS = PlanLimits(
    10.0, 15.0, R(90), {"mcp": (0.0, R(90)), "pip": (0.0, R(100)), "dip": (0.0, R(90))}
)


def passive(scale=None, shift=None):
    scale, shift = scale or {}, shift or {}
    return [
        DoubleExponentialPassive.from_published(
            j,
            A * scale.get(j, 1),
            B,
            C * scale.get(j, 1),
            D,
            E + shift.get(j, 0),
            F + shift.get(j, 0),
            5e-3,
        )
        for j, (A, B, C, D, E, F) in HEALTHY.items()
    ]


def timed(function, repeat: int = 3) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def timed_cpu(function, repeat: int = 3) -> tuple[float, object]:
    """Median process CPU time [s] of ``function`` (less sensitive to a loaded machine)."""
    times, result = [], None
    for _ in range(repeat):
        start = time.process_time()
        result = function()
        times.append(time.process_time() - start)
    return statistics.median(times), result


def main() -> None:
    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    friction = CrankFriction(1e-3, 3e-3, 0.05)
    free = ReducedDynamics(mech, friction=friction, passive=passive()).tabulate((-0.44, 1.84))
    contact = ElasticObject.touching_at(mech, 1.1, 0.02, 2500.0, 2.0)
    touching = ReducedDynamics(mech, friction=friction, passive=passive(), contact=contact)
    touching = touching.tabulate((-0.44, 1.84))
    print(
        f"# exotwin analysis benchmark — {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f} at start\n"
    )

    print("## Uncertainty batch: 500 samples × 5 s plan at 1 kHz (5001 steps, DP5(4) per sample)\n")
    print(
        "| scenario | integration (batch) | whole run (bands, map, exceedance) | "
        "integration, CPU | whole run, CPU | outside the integration, CPU | "
        "500 × serial `simulate` (est.) | speed-up | sample 0 vs serial run |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, table in (("free motion", free), ("elastic object", touching)):
        params = prior_samples(table, 500, seed=1)
        batch = BatchDynamics(table)
        theta0 = batch.contact_start(batch.rest_angles(params))
        integrate, _ = timed(
            lambda t=table, p=params, b=batch, s=theta0: simulate_batch(
                t, PLAN, PLAN.duration, p, theta0=s, dynamics=b
            )
        )
        whole, _ = timed(
            lambda t=table, p=params, b=batch: run_uncertainty(t, PLAN, p, LIMITS, dynamics=b)
        )
        cpu, _ = timed_cpu(
            lambda t=table, p=params, b=batch: run_uncertainty(t, PLAN, p, LIMITS, dynamics=b)
        )
        cpu_integrate, _ = timed_cpu(
            lambda t=table, p=params, b=batch, s=theta0: simulate_batch(
                t, PLAN, PLAN.duration, p, theta0=s, dynamics=b
            )
        )
        serial, reference = timed(
            lambda t=table: simulate(t, PLAN, PLAN.duration, theta0=rest_crank_angle(t)), 10
        )
        one = simulate_batch(
            table,
            PLAN,
            PLAN.duration,
            BatchParameters.nominal(table, 1),
            theta0=rest_crank_angle(table),
            dynamics=batch,
        )
        gap = float(np.abs(one.crank_angle[:, 0] - reference.crank_angle).max())
        print(
            f"| {name} | {integrate:.2f} s | {whole:.2f} s | {cpu_integrate:.2f} s | {cpu:.2f} s | "
            f"{cpu - cpu_integrate:.3f} s | {500 * serial:.1f} s | "
            f"{500 * serial / whole:.0f}× | {gap:.1e} rad |"
        )
    print(f"\n(target ≤ 0.5 s; load average now {os.getloadavg()[0]:.1f})\n")

    print("## Inverse planning (tables prebuilt; target ≤ 1 s)\n")
    print("| target | contact | result | peak torque | simulations | wall time (median of 3) |")
    print("|---|---|---|---:|---:|---:|")
    targets = [
        (Target.joint_angle("mcp", R(55)), free, "free"),
        (Target.joint_angle("pip", R(80)), free, "free"),
        (Target.joint_angle("mcp", R(15)), free, "free"),
        (Target.joint_angle("mcp", R(84)), free, "free"),
        (Target.joint_angle("mcp", R(95)), free, "free"),
        (Target.fingertip_force(2.0), touching, "elastic object"),
        (Target.fingertip_force(4.0), touching, "elastic object"),
    ]
    for target, table, label in targets:

        def attempt(target=target, table=table):
            try:
                return plan_inverse(table, target, LIMITS)
            except Infeasible as error:
                return error

        wall, result = timed(attempt)
        if isinstance(result, Infeasible):
            text, torque, runs = f"infeasible: {result.binding}", "—", "—"
        else:
            text = f"reached {target.describe(result.achieved)}"
            torque, runs = f"{result.profile.peak_torque:.4f} N·m", str(result.evaluations)
        print(
            f"| {target.describe()} | {label} | {text} | {torque} | {runs} | {wall * 1e3:.0f} ms |"
        )
    print()

    print("## Identification (11 s session at 1 kHz, σ_τ = 2 mN·m, σ_θ = 1e-4 rad)\n")
    truth_scale = {"mcp": 2.0, "pip": 1.5, "dip": 1.5}
    truth_shift = {"mcp": 10.0, "pip": 5.0, "dip": 5.0}
    truth_table = ReducedDynamics(
        mech, friction=CrankFriction(2e-3, 4e-3, 0.05), passive=passive(truth_scale, truth_shift)
    ).tabulate((-0.44, 1.84))
    excitation = ProfileSequence(
        [
            RampHoldRelease(0.08, 1.0, 1.0, 1.0, rest=1.0),
            RampHoldRelease(-0.06, 1.0, 1.0, 1.0, rest=1.0),
            RampHoldRelease(0.04, 0.5, 1.0, 0.5, rest=1.0),
        ]
    )
    session = simulate(
        truth_table, excitation, excitation.duration, theta0=rest_crank_angle(truth_table)
    )
    prior = ReducedDynamics(mech, passive=passive()).tabulate((-0.44, 1.84))
    truth = {
        "viscous": 2e-3,
        "coulomb": 4e-3,
        "scale_mcp": 2.0,
        "scale_pip_dip": 1.5,
        "shift_mcp": R(10),
        "shift_pip_dip": R(5),
    }
    trials, inside, inside_all, walls = 50, {k: 0 for k in truth}, 0, []
    for seed in range(1000, 1000 + trials):
        start = time.perf_counter()
        result = identify(prior, synthetic_dataset(session, seed=seed))
        walls.append(time.perf_counter() - start)
        ok = True
        for p in result.parameters:
            inside[p.name] += p.low <= truth[p.name] <= p.high
            ok &= p.joint_low <= truth[p.name] <= p.joint_high
        inside_all += ok
    print(f"fit time: median {statistics.median(walls) * 1e3:.0f} ms per session\n")
    print(f"| parameter | truth | 95 % interval covers the truth ({trials} seeded trials) |")
    print("|---|---:|---:|")
    for name, value in truth.items():
        shown = f"{math.degrees(value):.1f}°" if name.startswith("shift") else f"{value:g}"
        print(f"| {name} | {shown} | {inside[name] / trials:.0%} |")
    print(f"| whole vector (simultaneous 95 % box) | | {inside_all / trials:.0%} |")
    print(f"\n(load average at the end {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
