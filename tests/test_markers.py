"""The fast/slow split of the suite (tests/conftest.py): what ``-m "not slow"`` leaves out."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from _markers import SLOW_MODULES

REPO = Path(__file__).resolve().parents[1]


def _collected(*args: str) -> list[str]:
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return [line for line in result.stdout.splitlines() if "::" in line]


def test_every_slow_module_exists() -> None:
    present = {path.stem for path in (REPO / "tests").rglob("test_*.py")}
    assert present >= SLOW_MODULES, sorted(SLOW_MODULES - present)


def test_not_slow_leaves_out_a_slow_module_and_keeps_a_fast_one() -> None:
    files = ("tests/test_friction.py", "tests/test_api_security.py")
    fast = _collected(*files, "-m", "not slow")
    slow = _collected(*files, "-m", "slow")
    assert fast, "the fast module collected nothing"
    assert slow, "the slow module collected nothing"
    assert all(node.startswith("tests/test_friction.py::") for node in fast), fast
    assert all(node.startswith("tests/test_api_security.py::") for node in slow), slow
