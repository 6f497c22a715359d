"""``exotwin simulate``: run a planned actuation sequence on a device model from the shell."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from .contact import ElasticObject, FreeMotion, IsometricHold
from .dynamics import ReducedDynamics
from .exceptions import TwinError
from .friction import CrankFriction
from .mechanism import Mechanism
from .passive import DoubleExponentialPassive
from .profiles import ProfileSequence, RampHoldRelease
from .simulate import simulate

__all__ = ["register", "run_simulate"]

_REPO = Path(__file__).resolve().parents[1]
_DEFAULT_URDF = _REPO / "urdf" / "exo_finger.urdf"

#: Healthy index finger (design.md §4; Kuo & Deshpande-type double-exponential fits).
HEALTHY_INDEX = (
    ("mcp", 1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    ("pip", 0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``simulate`` to the ``exotwin`` command line."""
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a ramp–hold–release plan on a device model",
        description=(
            "Simulate a ramp–hold–release crank-torque plan and write trajectory.csv, "
            "trajectory.json and figure.png (the paper's Figs. 2–5)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--urdf", type=Path, default=_DEFAULT_URDF, help="URDF with NAME.closure.yaml beside it"
    )
    parser.add_argument("--peak-torque", type=float, default=0.3, help="plateau motor torque [N·m]")
    parser.add_argument("--ramp-up", type=float, default=0.5, help="ramp-up time [s]")
    parser.add_argument("--hold", type=float, default=1.5, help="hold time [s]")
    parser.add_argument("--ramp-down", type=float, default=0.5, help="release time [s]")
    parser.add_argument("--rest", type=float, default=0.5, help="rest after each release [s]")
    parser.add_argument(
        "--repetitions", type=int, default=1, help="how many times the segment is played"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="simulated time [s] (default: the plan's)"
    )
    parser.add_argument("--dt", type=float, default=1e-3, help="integration step [s]")
    parser.add_argument("--mode", choices=["direct", "tabulated", "paper"], default="direct")
    parser.add_argument(
        "--contact",
        choices=["object", "free", "isometric"],
        default="object",
        help="fingertip scenario: an elastic object, free motion, or an isometric hold",
    )
    parser.add_argument(
        "--contact-angle-deg",
        type=float,
        default=57.0,
        help="crank angle where the fingertip meets the object/wall [deg]",
    )
    parser.add_argument(
        "--object-radius-mm", type=float, default=20.0, help="elastic object radius [mm]"
    )
    parser.add_argument(
        "--contact-stiffness", type=float, default=2.5, help="object or wall stiffness [N/mm]"
    )
    parser.add_argument(
        "--contact-damping", type=float, default=2.0, help="contact damping [N·s/m]"
    )
    parser.add_argument(
        "--passive",
        choices=["healthy", "none"],
        default="healthy",
        help="finger passive stiffness (healthy index MCP/PIP fits)",
    )
    parser.add_argument(
        "--viscous-friction", type=float, default=1e-3, help="crank viscous friction [N·m·s/rad]"
    )
    parser.add_argument(
        "--coulomb-friction", type=float, default=0.0, help="crank Coulomb friction [N·m]"
    )
    parser.add_argument(
        "--gravity",
        type=float,
        nargs=3,
        default=(0.0, 0.0, -9.81),
        metavar=("GX", "GY", "GZ"),
        help="gravity in the model frame [m/s²]",
    )
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder")
    parser.add_argument("--no-figure", action="store_true", help="skip figure.png")
    parser.set_defaults(func=run_simulate)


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
            contact = ElasticObject.touching_at(
                mechanism,
                contact_angle,
                radius=args.object_radius_mm * 1e-3,
                stiffness=args.contact_stiffness * 1e3,
                damping=args.contact_damping,
            )
        elif args.contact == "isometric":
            contact = IsometricHold(
                contact_angle, args.contact_stiffness * 1e3, args.contact_damping
            )
        else:
            contact = FreeMotion()
        passive = []
        if args.passive == "healthy":
            passive = [
                DoubleExponentialPassive.from_published(*row, damping=5e-3)
                for row in HEALTHY_INDEX
                if row[0] in mechanism.human_joints
            ]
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
            dynamics, profile, duration, args.dt, mode=args.mode, progress=_ProgressBar()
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
    print(
        f"simulated {trajectory.time[-1]:.3f} s in {len(trajectory)} steps ({args.mode}, "
        f"{elapsed:.2f} s wall); peak fingertip force "
        f"{trajectory.fingertip_force_norm.max():.2f} N; "
        f"max closure residual {trajectory.closure_residual.max():.1e} m"
    )
    if summary:
        print(f"joint ranges: {summary}")
    if trajectory.termination:
        print(f"note: {trajectory.termination}")
    print(f"wrote {', '.join(str(args.out / name) for name in written)}")
    return 0
