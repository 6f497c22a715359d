"""The ``exotwin`` command line: one sub-command family per module in ``_COMMAND_MODULES``.

Each listed module exposes ``register(subparsers)`` which adds its sub-commands; every
sub-command sets ``func(args) -> int``. Modules are imported lazily so that
``exotwin simulate`` does not pay for FastAPI or rclpy.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["build_parser", "main"]

_COMMAND_MODULES: tuple[str, ...] = (
    "app.cli_simulate",
    "app.cli_patients",
    "app.cli_ros",
    "app.cli_serve",
    "app.cli_demo",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="exotwin",
        description="Digital twin of a closed-chain hand exoskeleton and its planning service.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in _COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``exotwin`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
