"""Process-CPU cost of the three loops that dense output changed (issue 10), for side-by-side runs.

Prints one Markdown table row per scenario: the direct compiled loop on bench_mujoco's 2 s
swing (per 1 ms output step), the 500-sample × 5 s uncertainty run of bench_analysis (free
motion and elastic object: the batch integration alone and the whole run), and
bench_twin's 10 s tabulated plan with every output — each with right-hand-side evaluations
per output step. Process CPU time (best of several), so that runs on a shared machine can
be compared: run it in two checkouts alternately, in the same minutes (the load average is
printed with the table).

Run: ``PYTHONPATH=$PWD .venv/bin/python bench/bench_dense.py [label]`` (about a minute).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_analysis as analysis
import bench_mujoco as swing
import bench_twin as twin_bench
import numpy as np

from twin import (
    CrankFriction,
    ElasticObject,
    Mechanism,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    simulate,
)
from twin.analysis.batch import BatchDynamics, simulate_batch


def best_cpu(function, repeat: int) -> tuple[float, object]:
    """(least process CPU time [s] over ``repeat`` calls, the last result)."""
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.process_time()
        result = function()
        best = min(best, time.process_time() - start)
    return best, result


def mj_step_cpu(dyn, steps: int) -> float:
    """Least process CPU time [s] of MuJoCo's rollout of bench_mujoco's swing (defaults)."""
    import mujoco
    from mujoco import rollout

    m = swing.MujocoSetting("MuJoCo defaults (Euler)", 1e-3).model(
        swing.mjcf_from_mechanism(dyn.mechanism)
    )
    d = mujoco.MjData(m)
    tau0, slope = swing._controls(m.opt.timestep, steps)
    d.act[0] = tau0
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    control = slope.reshape(1, steps, 1)
    return best_cpu(lambda: rollout.rollout(m, d, state0, control), 7)[0]


def main() -> None:
    label = sys.argv[1] if len(sys.argv) > 1 else "this checkout"
    rows: list[tuple[str, str, str]] = []
    # 1. the direct compiled loop, per output step
    dyn = swing.our_dynamics()
    simulate(dyn, swing.PROFILE, swing.DURATION, 1e-3)
    direct, run = best_cpu(lambda: simulate(dyn, swing.PROFILE, swing.DURATION, 1e-3), 5)
    steps = len(run.time) - 1
    reference = mj_step_cpu(dyn, steps)
    rows.append(
        (
            "MuJoCo `mj_step` (defaults, `mujoco.rollout`), same model, per 1 ms step",
            f"{reference / steps * 1e6:.1f} µs",
            "1 (Euler)",
        )
    )
    rows.append(
        (
            "direct compiled loop, 2 s swing, per 1 ms step",
            f"{direct / steps * 1e6:.1f} µs",
            f"{run.evaluations / steps:.2f}",
        )
    )
    # 2. the uncertainty batch
    mech = Mechanism.from_urdf(analysis.REPO / "urdf" / "exo_finger.urdf")
    friction = CrankFriction(1e-3, 3e-3, 0.05)
    free = ReducedDynamics(mech, friction=friction, passive=analysis.passive())
    contact = ElasticObject.touching_at(mech, 1.1, 0.02, 2500.0, 2.0)
    touching = ReducedDynamics(mech, friction=friction, passive=analysis.passive(), contact=contact)
    for name, table in (
        ("free motion", free.tabulate((-0.44, 1.84))),
        ("elastic object", touching.tabulate((-0.44, 1.84))),
    ):
        params = analysis.prior_samples(table, 500, seed=1)
        batch = BatchDynamics(table)
        theta0 = batch.contact_start(batch.rest_angles(params))
        integration, result = best_cpu(
            lambda t=table, p=params, b=batch, s=theta0: simulate_batch(
                t, analysis.PLAN, analysis.PLAN.duration, p, theta0=s, dynamics=b
            ),
            3,
        )
        whole, _ = best_cpu(
            lambda t=table, p=params, b=batch: analysis.run_uncertainty(
                t, analysis.PLAN, p, analysis.LIMITS, dynamics=b
            ),
            3,
        )
        per_step = float(np.mean(result.evaluations)) / (result.crank_angle.shape[0] - 1)
        rows.append(
            (
                f"500 × 5 s uncertainty, {name}: integration / whole run",
                f"{integration:.3f} s / {whole:.3f} s",
                f"{per_step:.2f}",
            )
        )
    # 3. the 10 s tabulated plan with every output
    table = twin_bench.scenario().tabulate()
    plan = ProfileSequence([RampHoldRelease(0.3, 0.5, 1.5, 0.5, rest=0.5)], repetitions=4)
    simulate(table, plan, 10.0, 1e-3)
    cpu, run = best_cpu(lambda: simulate(table, plan, 10.0, 1e-3), 7)
    rows.append(
        (
            "10 s tabulated plan, every output",
            f"{cpu * 1e3:.1f} ms",
            f"{run.evaluations / (len(run.time) - 1):.2f}",
        )
    )
    print(
        f"| {label} (load {os.getloadavg()[0]:.1f}) | process CPU, best | RHS evaluations per output step |"
    )
    print("|---|---:|---:|")
    for row in rows:
        print(f"| {' | '.join(row)} |")
    print(f"\ndirect compiled loop / `mj_step` (process CPU, same run): {direct / reference:.2f}×")


if __name__ == "__main__":
    main()
