"""Driver for callgrind: the bench_mujoco.py scenario's direct simulate at Δt = 1 ms, once.

Run under valgrind, collecting only inside the compiled direct loop::

    valgrind --tool=callgrind --toggle-collect=exo_direct_run \
        --callgrind-out-file=/tmp/cg.out .venv/bin/python bench/profile_stage.py
    callgrind_annotate --inclusive=yes /tmp/cg.out | head -40

It prints the stage evaluations and closures of the run, so instructions per stage
evaluation = the total of ``exo_direct_run`` / evaluations.
"""

from __future__ import annotations

import sys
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


def main() -> None:
    dyn = our_dynamics()
    dt = float(sys.argv[1]) if len(sys.argv) > 1 else 1e-3
    trajectory = simulate(dyn, PROFILE, DURATION, dt)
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
