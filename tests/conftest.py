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


#: Test modules that take long (a served app, databases, a browser, ROS 2, batch fits, or
#: many fitted devices). Their tests are marked ``slow`` at collection, so
#: ``pytest -m "not slow"`` is the quick loop while ``./scripts/test.sh`` still runs
#: everything. Browser and ROS tests count as slow wherever they are.
SLOW_MODULES = frozenset(
    {
        "test_api_analysis",
        "test_api_cli",
        "test_api_errors",
        "test_api_flow",
        "test_api_load",
        "test_api_migrations",
        "test_api_mirror",
        "test_api_postgres",
        "test_api_schemathesis",
        "test_api_security",
        "test_batch",
        "test_browser_live",
        "test_browser_page",
        "test_identify",
        "test_inverse",
        "test_markers",
        "test_mirror",
        "test_native",
        "test_patients_cli",
        "test_patients_scaling",
        "test_patients_store",
        "test_replay",
        "test_ros_bridge",
    }
)
_SLOW_KINDS = ("browser", "ros")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests of :data:`SLOW_MODULES` (and every browser/ROS test) ``slow``."""
    for item in items:
        if item.path.stem in SLOW_MODULES or any(
            item.get_closest_marker(kind) for kind in _SLOW_KINDS
        ):
            item.add_marker(pytest.mark.slow)
