"""``exotwin simulate`` end to end, as a user runs it (a real subprocess)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "simulate", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_simulate_writes_csv_json_and_the_paper_figure(tmp_path):
    result = run("--duration", "1.0", "--mode", "tabulated", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert "peak fingertip force" in result.stdout and "MCP" in result.stdout
    with (tmp_path / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 1001
    assert float(rows[-1]["time_s"]) == 1.0
    assert max(float(r["fingertip_force_N"]) for r in rows) > 0.5  # it reached the object
    payload = json.loads((tmp_path / "trajectory.json").read_text())
    assert payload["mode"] == "tabulated" and payload["termination"] is None
    png = (tmp_path / "figure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_simulate_modes_agree_from_the_command_line(tmp_path):
    outputs = {}
    for mode in ("direct", "tabulated"):
        folder = tmp_path / mode
        result = run("--duration", "0.4", "--mode", mode, "--no-figure", "--out", str(folder))
        assert result.returncode == 0, result.stderr
        data = np.loadtxt(folder / "trajectory.csv", delimiter=",", skiprows=1)
        outputs[mode] = data[:, 1]
    assert np.abs(outputs["direct"] - outputs["tabulated"]).max() < 1e-7


def test_bad_input_is_a_clear_error_not_a_traceback(tmp_path):
    result = run("--dt", "-1", "--out", str(tmp_path))
    assert result.returncode == 2
    assert "dt must be in (0, 0.05] s" in result.stderr
    assert "Traceback" not in result.stderr
    missing = run("--urdf", str(tmp_path / "nope.urdf"), "--out", str(tmp_path))
    assert missing.returncode == 2 and "not found" in missing.stderr
