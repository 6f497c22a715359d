"""CPU cost of a recorded replay's twin prediction against the bag's length (issue 13).

``replay_bag`` (app/live/replay.py) runs the twin under the recorded motor torques twice per
session (re-anchored every 0.5 s, and open loop from the first sample). A held command that
changes at every 1 kHz sample used to collapse the integrator's sub-step at each change;
this bench replays crank-ramp bags (the ramp of tests/test_api_mirror.py: crank 0.1 → 0.7 rad,
torque 0.02 + 0.005 sin(k / 80) N·m, a new value every sample) and a held-crank bag of the
same length, and prints the process CPU time of ``replay_bag`` per tree, each run in its own
interpreter, trees alternated for every bag (the machine is shared: CPU time, side by side).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_replay_cost.py --trees /work/main . \\
        --seconds 2 10 30

A tree slower than ``--budget`` CPU seconds for a bag is stopped and shown as "> budget".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

START_NS = 1_700_000_000 * 10**9

_CHILD = r"""
import json, math, sys, time
from pathlib import Path
from app.live.mirror import Mirror
from app.live.replay import replay_bag
from twin import CrankFriction, DoubleExponentialPassive, Mechanism, ReducedDynamics

mech = Mechanism.from_urdf(Path("urdf/exo_finger.urdf"))
passive = [
    DoubleExponentialPassive.from_published(
        "mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68, damping=0.005),
    DoubleExponentialPassive.from_published(
        "pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31, damping=0.005),
]
mirror = Mirror(mech, ReducedDynamics(mech, friction=CrankFriction(viscous=0.01), passive=passive))
c0 = time.process_time()
report = replay_bag(sys.argv[1], mirror).report
cpu = time.process_time() - c0
print(json.dumps({"cpu": cpu, "rmse": report.crank_rmse, "open": report.open_loop_rmse,
                  "compared": report.compared, "horizons": report.horizons,
                  "accepted": report.accepted}))
"""


def ramp_records(seconds: float, held: bool):
    from app.live.replay import JointStateRecord

    n = round(seconds * 1000)
    out = []
    for k in range(n):
        t = START_NS + k * 1_000_000
        torque = 0.02 if held else 0.02 + 0.005 * math.sin(k / 80.0)
        angle = 0.4 if held else 0.1 + 0.6 * k / n
        out.append(
            JointStateRecord(
                stamp_sec=t // 10**9,
                stamp_nanosec=t % 10**9,
                names=("crank",),
                positions=(angle,),
                velocities=(0.0 if held else 0.6 / seconds,),
                efforts=(torque,),
                log_time=t,
            )
        )
    return out


def run(tree: Path, bag: Path, budget: float) -> dict | None:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _CHILD, str(bag)],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
            timeout=budget * 20 + 60,  # wall clock on a loaded machine
        )
    except subprocess.TimeoutExpired:
        return None
    if done.returncode:
        raise SystemExit(done.stderr)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", nargs="+", type=Path, default=[Path(".")])
    parser.add_argument("--seconds", nargs="+", type=float, default=[2.0, 10.0, 30.0])
    parser.add_argument("--budget", type=float, default=600.0, help="CPU seconds per run")
    args = parser.parse_args()
    from app.live.replay import write_joint_states

    trees = [t.resolve() for t in args.trees]
    print(f"load average at start: {os.getloadavg()[0]:.1f}\n")
    names = " | ".join(f"CPU {t.name} [s] | RMSE {t.name} [°]" for t in trees)
    print(f"| bag | {names} |")
    print("|---|" + "---:|" * (2 * len(trees)))
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in args.seconds:
            for held in (False, True):
                kind = "held crank" if held else "crank ramp"
                bag = write_joint_states(
                    Path(tmp) / f"{kind}-{seconds:g}".replace(" ", "_"),
                    ramp_records(seconds, held),
                )
                cells = []
                for tree in trees:
                    out = run(tree, bag, args.budget)
                    if out is None:
                        cells += [f"> {args.budget:g}", "–"]
                        continue
                    cells += [f"{out['cpu']:.2f}", f"{math.degrees(out['rmse']):.6f}"]
                print(f"| {kind} {seconds:g} s, 1 kHz | " + " | ".join(cells) + " |", flush=True)
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
