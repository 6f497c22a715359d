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
