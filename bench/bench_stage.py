"""The compiled θ-terms stage's cost: this tree against another checkout, side by side.

The bench_mujoco.py scenario (nominal device, hand hanging, ramp–hold–release 20 mN·m, 2 s) is
run by ``simulate(..., mode="direct")`` at Δt = 1 ms (the compiled DP5(4) loop) in child
processes that import ``twin`` from this tree or from ``--against`` (each with its own
compiled library), alternately, and MuJoCo's ``mj_step`` (defaults, ``mujoco.rollout``) on
the same model in this process between them (one ``mujoco.rollout`` call of the 2000 steps,
min of 3). Costs are process CPU time (``time.process_time``
around each run, so the shared machine's load inflates them less than wall time), median of
``--repeats`` alternations, per 1 ms step.

Run: ``.venv/bin/python bench/bench_stage.py --against /path/to/other/checkout``; build both
libraries first (``exotwin native build`` from each tree). Instructions per stage evaluation
come from ``bench/profile_stage.py`` under callgrind (its docstring says how).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from twin import CrankFriction, Mechanism, RampHoldRelease, ReducedDynamics, native, simulate
profile = RampHoldRelease(peak_torque=0.02, ramp_up=0.3, hold=0.7, ramp_down=0.3, rest=0.7)
mech = Mechanism.from_urdf(Path(sys.argv[1]) / "urdf" / "exo_finger.urdf")
dyn = ReducedDynamics(mech, gravity=(9.81, 0.0, 0.0), friction=CrankFriction(viscous=5e-3))
simulate(dyn, profile, profile.duration, 1e-3)  # warm-up
costs = []
for _ in range(int(sys.argv[2])):
    start = time.process_time()
    trajectory = simulate(dyn, profile, profile.duration, 1e-3)
    costs.append(time.process_time() - start)
print(json.dumps({"cpu": min(costs), "evaluations": int(trajectory.evaluations),
                  "gap": float(trajectory.closure_residual.max()),
                  "theta_end": float(trajectory.crank_angle[-1]), "status": native.status()}))
"""


def run_tree(root: Path, runs: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EXOTWIN_NATIVE_DIR")}
    if root == HERE and "EXOTWIN_NATIVE_DIR" in os.environ:
        env["EXOTWIN_NATIVE_DIR"] = os.environ["EXOTWIN_NATIVE_DIR"]
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(root), str(runs)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def mujoco_step_cpu() -> float:
    """CPU time per mj_step (defaults, one ``mujoco.rollout`` call) on the same model [s]."""
    sys.path.insert(0, str(HERE / "bench"))
    import mujoco
    import numpy as np
    from bench_mujoco import MujocoSetting, _controls, mjcf_from_mechanism, our_dynamics
    from mujoco import rollout

    m = MujocoSetting("defaults", 1e-3).model(mjcf_from_mechanism(our_dynamics().mechanism))
    steps = 2000
    d = mujoco.MjData(m)
    tau0, slope = _controls(m.opt.timestep, steps)
    d.act[0] = tau0
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    control = slope.reshape(1, steps, 1)
    rollout.rollout(m, d, state0, control)  # warm-up
    costs = []
    for _ in range(3):
        start = time.process_time()
        rollout.rollout(m, d, state0, control)
        costs.append(time.process_time() - start)
    return min(costs) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", type=Path, required=True, help="the other checkout")
    parser.add_argument("--repeats", type=int, default=5, help="alternations")
    parser.add_argument("--runs", type=int, default=3, help="runs per child (min taken)")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    trees = {"this tree": HERE, str(args.against): args.against.resolve()}
    samples: dict[str, list[float]] = {name: [] for name in trees}
    samples["mj_step"] = []
    info: dict[str, dict] = {}
    for _ in range(args.repeats):
        for name, root in trees.items():
            result = run_tree(root, args.runs)
            samples[name].append(result["cpu"] / 2000)
            info[name] = result
        samples["mj_step"].append(mujoco_step_cpu())
    med = {k: statistics.median(v) for k, v in samples.items()}
    print(
        f"Load average {load:.1f} at start, {os.getloadavg()[0]:.1f} at the end; CPU time, "
        f"median of {args.repeats} alternations (each the min of {args.runs} runs).\n"
    )
    print("| pipeline | per 1 ms step | per stage evaluation | vs `mj_step` | loop gap |")
    print("|---|---:|---:|---:|---:|")
    print(f"| MuJoCo `mj_step`, defaults, rollout | {med['mj_step'] * 1e6:.1f} µs | | 1.00× | |")
    for name in trees:
        per_step = med[name]
        evaluations = info[name]["evaluations"] / 2000
        print(
            f"| ours, direct, {name} ({evaluations:.2f} stages/step) | {per_step * 1e6:.1f} µs "
            f"| {per_step / evaluations * 1e6:.2f} µs | {per_step / med['mj_step']:.2f}× "
            f"| {info[name]['gap']:.1e} m |"
        )
    ends = [info[name]["theta_end"] for name in trees]
    print(f"\nθ(2 s): {ends[0]:.15f} vs {ends[1]:.15f} rad (|Δ| = {abs(ends[0] - ends[1]):.1e}).")
    for name in trees:
        print(f"- {name}: native {info[name]['status']}")


if __name__ == "__main__":
    main()
