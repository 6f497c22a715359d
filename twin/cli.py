"""``exotwin simulate``: run a planned actuation sequence on a device model from the shell.

The argument parser lives in :mod:`app.cli_simulate` (so that ``exotwin --help`` and the
other sub-commands do not import the twin); this module does the work.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from .contact import ContactModel, ElasticObject, FreeMotion, IsometricHold
from .dynamics import ReducedDynamics
from .exceptions import TwinError
from .friction import CrankFriction
from .mechanism import Mechanism
from .passive import HEALTHY_INDEX, healthy_index_passive
from .profiles import ProfileSequence, RampHoldRelease
from .simulate import simulate

__all__ = ["DEFAULT_URDF", "run_simulate"]

#: The nominal device committed in the repository.
DEFAULT_URDF = Path(__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"


class _ProgressBar:
    """A text progress bar on stderr (only when the run is long enough to need one)."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.start = time.perf_counter()
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        elapsed = time.perf_counter() - self.start
        if elapsed < 0.5 and done < total and not self.shown:
            return
        interactive = self.stream.isatty()
        tenth = max(1, total // 10)
        if not interactive and done < total and done % tenth:
            return  # in logs: one line per 10 %
        self.shown = True
        width = 30
        filled = int(width * done / total)
        eta = elapsed / done * (total - done) if done else math.inf
        bar = "#" * filled + "." * (width - filled)
        line = f"simulating [{bar}] {done}/{total} steps, ETA {eta:4.1f} s"
        self.stream.write(f"\r{line}" if interactive else f"{line}\n")
        if interactive and done == total:
            self.stream.write("\n")
        self.stream.flush()


def run_simulate(args: argparse.Namespace) -> int:
    """Run the ``simulate`` sub-command; returns the exit code."""
    try:
        mechanism = Mechanism.from_urdf(args.urdf)
        segment = RampHoldRelease(
            args.peak_torque, args.ramp_up, args.hold, args.ramp_down, rest=args.rest
        )
        profile = ProfileSequence([segment], repetitions=args.repetitions)
        contact_angle = math.radians(args.contact_angle_deg)
        if args.contact == "object":
            contact: ContactModel = ElasticObject.touching_at(
                mechanism,
                contact_angle,
                radius=args.object_radius_mm * 1e-3,
                stiffness=args.contact_stiffness * 1e3,
                damping=args.contact_damping,
            )
        elif args.contact == "isometric":
            contact = IsometricHold(contact_angle)  # rigid: stiffness/damping do not apply
        else:
            contact = FreeMotion()
        passive = []
        if args.passive == "healthy":
            passive = healthy_index_passive(
                joints=tuple(j for j in HEALTHY_INDEX if j in mechanism.human_joints)
            )
        dynamics = ReducedDynamics(
            mechanism,
            gravity=args.gravity,
            friction=CrankFriction(args.viscous_friction, args.coulomb_friction),
            passive=passive,
            contact=contact,
        )
        duration = args.duration if args.duration is not None else profile.duration
        started = time.perf_counter()
        trajectory = simulate(
            dynamics,
            profile,
            duration,
            args.dt,
            mode=args.mode,
            progress=_ProgressBar(),
            **({"tolerance": args.tolerance} if getattr(args, "tolerance", None) else {}),
        )
        elapsed = time.perf_counter() - started
    except TwinError as error:
        print(f"exotwin simulate: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    trajectory.to_csv(args.out / "trajectory.csv")
    trajectory.to_json(args.out / "trajectory.json")
    written = ["trajectory.csv", "trajectory.json"]
    if not args.no_figure:
        from .figures import paper_figure

        paper_figure(
            trajectory, args.out / "figure.png", title=f"{mechanism.name}: {args.mode} mode"
        )
        written.append("figure.png")
    angles = trajectory.joint_angles
    summary = ", ".join(
        f"{name.upper()} {math.degrees(angles[name].min()):.1f}…"
        f"{math.degrees(angles[name].max()):.1f}°"
        for name in mechanism.human_joints
        if name in angles
    )
    mode = args.mode
    if mode == "direct":
        mode += ", compiled stage" if dynamics.uses_native else ", Python stage"
    print(
        f"simulated {trajectory.time[-1]:.3f} s in {len(trajectory)} steps ({mode}, "
        f"{elapsed:.2f} s wall); peak fingertip force "
        f"{trajectory.fingertip_force_norm.max():.2f} N; "
        f"max closure residual {trajectory.closure_residual.max():.1e} m"
    )
    if summary:
        print(f"joint ranges: {summary}")
    accuracy = trajectory.accuracy()
    if accuracy["max_local_error_rad"] is not None:
        relative = accuracy["energy_balance_relative"]
        print(
            f"accuracy: largest local error {accuracy['max_local_error_rad']:.1e} rad "
            f"(tolerance {accuracy['tolerance_rad_per_s']:.0e} rad/s), energy balance "
            f"residual {accuracy['energy_balance_residual_J']:.1e} J"
            + (f" ({relative:.1e} of peak KE)" if relative is not None else "")
            + f", impact loss {accuracy['impact_loss_J']:.3g} J"
        )
    if trajectory.termination:
        print(f"note: {trajectory.termination}")
    print(f"wrote {', '.join(str(args.out / name) for name in written)}")
    return 0
