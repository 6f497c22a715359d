"""The printable one-page plan report (PDF): rendered by poppler's ``pdftoppm`` and read
back with ``pdftotext``; it holds the patient code, the plan version that ran, the predicted
ranges and forces against the limits, the warnings, each parameter's measured/prior status
and the disclaimer.

Real app, real SQLite, real fitted patient and twin, real poppler; no mocks.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import _service_support as support
import pytest
from _service_support import PATIENT, PLAN

client, auth, settings = support.client, support.auth, support.settings

API = "/api/v1"

pytestmark = pytest.mark.skipif(
    shutil.which("pdftoppm") is None or shutil.which("pdftotext") is None,
    reason="poppler-utils (pdftoppm, pdftotext) not installed: apt-get install poppler-utils",
)


def _text(pdf: Path) -> str:
    out = subprocess.run(["pdftotext", "-layout", str(pdf), "-"], capture_output=True, check=True)
    return out.stdout.decode()


def test_report_pdf_renders_one_page_with_the_warnings(client, auth, tmp_path: Path):
    # a measured PIP ROM of 0–40° and a strong torque: the run leaves the ROM (warnings)
    patient = {**PATIENT, "code": "PDF07", "rom": {"pip": {"min_deg": 0, "max_deg": 40}}}
    patient["phalanx_lengths"] = {"proximal_mm": 45}
    p = client.post(f"{API}/patients/", json=patient, headers=auth).json()
    seg = {**PLAN["segments"][0], "peak_torque_nm": 0.3}
    plan = client.post(
        f"{API}/plans/", json={**PLAN, "name": "strong", "segments": [seg]}, headers=auth
    ).json()
    sim = client.post(
        f"{API}/simulations/", json={"patient_id": p["id"], "plan_id": plan["id"]}, headers=auth
    ).json()
    assert sim["warnings"], sim["summary"]
    # renamed later: the report keeps the plan version that ran
    client.patch(f"{API}/plans/{plan['id']}", json={"version": 1, "name": "later"}, headers=auth)
    r = client.get(f"{API}/simulations/{sim['id']}/report.pdf", headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    assert r.content.startswith(b"%PDF")
    pdf = tmp_path / "report.pdf"
    pdf.write_bytes(r.content)
    subprocess.run(["pdftoppm", "-r", "40", "-png", str(pdf), str(tmp_path / "page")], check=True)
    pages = sorted(tmp_path.glob("page*.png"))
    assert len(pages) == 1, pages  # one printable page
    assert pages[0].stat().st_size > 5_000  # drawn, not blank
    text = _text(pdf)
    flat = " ".join(text.split())
    assert "patient PDF07" in flat and "strong · v1" in flat and "later" not in flat
    # every stored warning appears, in words with its severity
    for w in sim["warnings"]:
        if w["code"] == "rom_exceeded":
            shown = f"{w['value']:.1f}".rstrip("0").rstrip(".")
            assert f"{w['joint'].upper()} reaches {shown}°" in flat, w
    assert "STOP:" in flat or "CAUTION:" in flat
    assert "PIP range" in flat and "ROM 0–40°" in flat and "EXCEEDS" in flat
    assert "Peak fingertip force" in flat and "≤ 10 N" in flat
    # measured vs prior, per parameter
    assert "Phalanx length, proximal 45 mm measured" in flat
    assert "Phalanx length, middle" in flat and "prior: predicted from the hand length" in flat
    assert "PIP passive ROM 0–40° measured" in flat
    assert "MCP passive ROM 0–90° prior: AAOS normal" in flat
    assert "prior: literature (PMC7775510)" in flat
    assert "not a medical device" in flat  # the disclaimer
    assert client.get(f"{API}/simulations/{sim['id']}/report.pdf").status_code == 401
    assert client.get(f"{API}/simulations/999/report.pdf", headers=auth).status_code == 404
