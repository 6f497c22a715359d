"""Driver for callgrind: the bench_mujoco.py scenario's direct simulate at Δt = 1 ms.

One warm-up run (the library loaded, the continuation table built), then ``--runs`` measured
runs with callgrind's instrumentation switched on around them only (``callgrind_control``),
so the count is that of whole ``simulate`` calls — the compiled loop and the Python that
builds the outputs — without the imports::

    valgrind --tool=callgrind --trace-children=yes --instr-atstart=no \
        --trace-children-skip='*callgrind_control*,*vgdb*,*perl*' \
        --callgrind-out-file=/tmp/cg.%p.out .venv/bin/python bench/profile_stage.py --runs 3
    callgrind_annotate --inclusive=yes "$(ls -S /tmp/cg.*.out | head -1)" | head -40

(``--trace-children=yes`` and ``%p``: the venv's interpreter is started through a child
process, and valgrind writes nothing for the first one.) Outside valgrind it just runs. It
prints the stage evaluations of one run, so instructions per step = total / (runs · steps).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
from pathlib import Path

from twin import CrankFriction, Mechanism, RampHoldRelease, ReducedDynamics, native, simulate

# bench/bench_mujoco.py's scenario (repeated here: importing it would load MuJoCo)
REPO = Path(__file__).resolve().parents[1]
GRAVITY = (9.81, 0.0, 0.0)  # m/s², hand hanging
CRANK_DAMPING = 5e-3  # N·m·s/rad
PROFILE = RampHoldRelease(peak_torque=0.02, ramp_up=0.3, hold=0.7, ramp_down=0.3, rest=0.7)
DURATION = PROFILE.duration  # 2 s


def our_dynamics() -> ReducedDynamics:
    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    return ReducedDynamics(mech, gravity=GRAVITY, friction=CrankFriction(viscous=CRANK_DAMPING))


def _instrument(on: bool) -> None:
    """Switch callgrind's instrumentation of this process on or off (no-op outside it)."""
    if shutil.which("callgrind_control") is None:
        return
    state = "on" if on else "off"
    subprocess.run(
        ["callgrind_control", "-i", state, str(os.getpid())], capture_output=True, check=False
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dt", type=float, default=1e-3, help="output step [s]")
    parser.add_argument("--runs", type=int, default=1, help="measured simulate calls")
    args = parser.parse_args()
    dyn = our_dynamics()
    dt = args.dt
    trajectory = simulate(dyn, PROFILE, DURATION, dt)  # warm-up
    _instrument(True)
    for _ in range(args.runs):
        trajectory = simulate(dyn, PROFILE, DURATION, dt)
    _instrument(False)
    steps = round(DURATION / dt)
    print(f"native: {native.status()}")
    print(
        f"steps {steps} evaluations {trajectory.evaluations} "
        f"({trajectory.evaluations / steps:.2f}/step) "
        f"largest loop gap {float(trajectory.closure_residual.max()):.1e} m "
        f"final θ {float(trajectory.crank_angle[-1]):.15f} rad"
    )


if __name__ == "__main__":
    main()
