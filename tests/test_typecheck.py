"""mypy is clean on twin/, patients/ and app/ with the configuration in pyproject.toml."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("package", ["twin/", "patients/", "app/"])
def test_mypy_is_clean(package: str) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mypy", package],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Success: no issues found" in result.stdout, result.stdout
