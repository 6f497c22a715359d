"""Shared fixtures of the twin tests: the nominal device and a hand-written four-bar."""

from __future__ import annotations

from pathlib import Path

import pytest

from twin import Mechanism

REPO = Path(__file__).resolve().parents[1]
TEST_URDF = Path(__file__).resolve().parent / "urdf"


@pytest.fixture(scope="session")
def nominal_mechanism() -> Mechanism:
    """The committed nominal finger module (urdf/exo_finger.urdf)."""
    return Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")


@pytest.fixture(scope="session")
def fourbar() -> Mechanism:
    """A planar crank-rocker four-bar in the x-y plane with continuous joints."""
    return Mechanism.from_urdf(TEST_URDF / "fourbar.urdf")


from _markers import SLOW_MODULES  # noqa: E402  (tests/ is on sys.path for pytest)

_SLOW_KINDS = ("browser", "ros")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests of :data:`SLOW_MODULES` (and every browser/ROS test) ``slow``."""
    for item in items:
        if item.path.stem in SLOW_MODULES or any(
            item.get_closest_marker(kind) for kind in _SLOW_KINDS
        ):
            item.add_marker(pytest.mark.slow)
