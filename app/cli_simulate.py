"""``exotwin simulate``: the argument parser (the work is in :mod:`twin.cli`)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]

#: The nominal device committed in the repository.
DEFAULT_URDF = Path(__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"


def _run(args: argparse.Namespace) -> int:
    from twin.cli import run_simulate

    return run_simulate(args)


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
        "--urdf", type=Path, default=DEFAULT_URDF, help="URDF with NAME.closure.yaml beside it"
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
    parser.add_argument("--dt", type=float, default=1e-3, help="output step [s]")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="integrator local error per unit step [rad/s] (default 1e-8: θ error ≤ 1e-8 rad "
        "per second simulated; the step adapts inside each output step)",
    )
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
        "--contact-stiffness",
        type=float,
        default=2.5,
        help="object stiffness [N/mm] (the isometric hold is rigid)",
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
    parser.set_defaults(func=_run)

    native = subparsers.add_parser(
        "native",
        help="build or inspect the compiled θ-terms stage of the direct twin",
        description=(
            "Compile twin/closed_chain.cpp against the installed Pinocchio (about a "
            "minute, once per source/Pinocchio version), or say whether it is in use."
        ),
    )
    native.add_argument("action", choices=["build", "status"], help="what to do")
    native.add_argument("--force", action="store_true", help="rebuild even if cached")
    native.set_defaults(func=_native)


def _native(args: argparse.Namespace) -> int:
    from twin.native import main

    return main([args.action, *(["--force"] if args.force else [])])
