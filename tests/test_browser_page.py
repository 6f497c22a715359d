"""The planning page in Debian's chromium (Playwright, ``executable_path``): sign in,
create a patient, run a plan, read the plotted force–angle data back from the page, see
the 3D view connect, compare two plans, download the CSV — without console errors."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _service_support import (
    PASSWORD,
    LiveServer,
    add_users,
    free_port,
    launch_chromium,
    make_settings,
)
from playwright.sync_api import Page, expect, sync_playwright

pytestmark = pytest.mark.browser


expect.set_options(timeout=30_000)  # a shared 2-core machine: fitting + tabulating can be slow


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    """A live server with the 3D view on its own free loopback port."""
    settings = make_settings(tmp_path, viewer_enabled=True, viewer_port=free_port())
    with LiveServer(settings) as live:
        add_users(live.app)
        yield live


@pytest.fixture
def page(server: LiveServer) -> Iterator[tuple[Page, list[str]]]:
    """A chromium page and the console errors / page errors it collected."""
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        context = browser.new_context(
            viewport={"width": 1400, "height": 1800}, accept_downloads=True
        )
        pg = context.new_page()
        pg.on(
            "console",
            lambda m: (
                errors.append(f"console {m.text} @ {m.location}") if m.type == "error" else None
            ),
        )
        pg.on("pageerror", lambda e: errors.append(f"pageerror {e}"))
        pg.set_default_timeout(60_000)
        yield pg, errors
        context.close()
        browser.close()


def _sign_in(pg: Page, url: str) -> None:
    pg.goto(url)
    expect(pg.locator("#prior-notice")).to_contain_text("planning prior, not clinical truth")
    expect(pg.locator("#login-section")).to_be_visible()
    pg.fill("#username", "alice")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    expect(pg.locator("#app-section")).to_be_visible()
    expect(pg.locator("#user-name")).to_have_text("alice")


def _run(pg: Page, expected_id: int) -> None:
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text(f"Simulation #{expected_id}")


def test_sign_in_patient_plan_run_plots_3d_compare_download(server, page):
    pg, errors = page
    _sign_in(pg, server.url)

    # create a patient with the anthropometry form
    pg.click("#patient-new summary")
    pg.fill("#p-code", "PW01")
    pg.select_option("#p-side", "left")
    pg.fill("#p-hand", "190")
    pg.fill("#p-mcp-min", "0")
    pg.fill("#p-mcp-max", "80")
    pg.click("#patient-save")
    expect(pg.locator("#patient-select option:checked")).to_contain_text("PW01 · left index")
    expect(pg.locator("#patient-info")).to_contain_text("Phalanges used")
    # the 3D view shows the fitted device sweeping its range within the patient's ROM
    viewer_body = pg.frame_locator("#viewer-frame").locator("body")
    pg.locator("#viewer-frame").scroll_into_view_if_needed()  # chromium throttles off-screen frames
    expect(viewer_body).to_contain_text("fitted device, range within ROM")

    # the plan preview (torque profile) is drawn before running (advanced: motor torque)
    pg.check("#mode-torque")
    pg.select_option("#fam-joint", "crank")  # the crank-angle view exists only in this mode
    preview = pg.evaluate("document.getElementById('plot-torque').data[0]")
    assert max(preview["y"]) == 0.05 and preview["x"][-1] == 10

    # run the plan: the force–angle map is drawn from the simulation's data
    _run(pg, 1)
    plot = pg.evaluate(
        """(() => {
        const g = document.getElementById('plot-force-angle');
        return {traces: g.data.length, x: g.data[0].x, y: g.data[0].y, cuff: g.data[1].y,
                color: g.data[0].marker.color, bar: g.data[0].marker.colorbar.title.text,
                showscale: g.data[0].marker.showscale,
                xtitle: g.layout.xaxis.title.text, ytitle: g.layout.yaxis.title.text,
                drawn: g.querySelectorAll('.scatterlayer .point').length};
        })()"""
    )
    api = pg.evaluate("fetch('/api/v1/simulations/1').then(r => r.json())")
    fam = api["result"]["force_angle_map"]
    assert plot["traces"] == 4  # fingertip, largest cuff, and the two force-limit lines
    assert plot["x"] == fam["crank_angle_deg"] and len(plot["x"]) > 500
    assert plot["y"] == fam["fingertip_force_n"]
    assert plot["cuff"] == fam["cuff_force_n"] and max(plot["cuff"]) > 0
    assert plot["color"] == fam["crank_velocity_deg_s"]
    assert plot["showscale"] is True and plot["bar"] == "speed (°/s)"
    assert plot["xtitle"] == "motor crank angle (°)" and plot["ytitle"] == "force (N)"
    assert plot["drawn"] > 500  # SVG markers really rendered

    joints = pg.evaluate("document.getElementById('plot-joints').data.map(t => t.name)")
    assert {"MCP", "PIP", "DIP", "MCP ROM", "PIP ROM", "DIP ROM"} <= set(joints)
    mcp_band = pg.evaluate(
        "document.getElementById('plot-joints').data.find(t => t.name === 'MCP ROM').y"
    )
    assert min(mcp_band) == 0 and max(mcp_band) == 80  # the patient's measured ROM
    forces = pg.evaluate("document.getElementById('plot-forces').data.map(t => t.name)")
    assert "fingertip" in forces and "cuff proximal" in forces
    expect(pg.locator("#ranges")).to_contain_text("MCP")

    # the 3D view: iframe connected to the viser server, the simulation loaded into it
    frame = pg.locator("#viewer-frame")
    src = frame.get_attribute("src")
    assert src.startswith("http://127.0.0.1:") and src != server.url
    headers = {"Authorization": "Bearer " + _token(server.url)}
    status = {}
    for _ in range(120):
        status = httpx.get(f"{server.url}/api/v1/utils/viewer", headers=headers).json()
        if status["clients"] >= 1 and status["scene_version"] >= 2:
            break
        pg.wait_for_timeout(500)
    assert status["clients"] >= 1 and status["scene_version"] >= 2, status
    pg.locator("#viewer-frame").scroll_into_view_if_needed()
    expect(viewer_body).to_contain_text("simulation #1")

    # a second plan (stronger, 2 repetitions), then compare the two runs
    pg.select_option("#plan-select", "")
    pg.fill("#plan-name", "stronger")
    pg.fill("#segments tbody tr:first-child input[data-k=peak_torque_nm]", "0.08")
    pg.fill("#plan-reps", "2")
    _run(pg, 2)
    expect(pg.locator("#cmp-b option")).to_have_count(2)
    pg.select_option("#cmp-a", "2")
    pg.select_option("#cmp-b", "1")
    pg.click("#cmp-btn")
    expect(pg.locator("#cmp-table")).to_contain_text("peak fingertip force")
    names = pg.evaluate("document.getElementById('plot-cmp-force').data.map(t => t.name)")
    runs = [n for n in names if n.startswith(("A ", "B "))]
    assert [n.split()[:2] for n in runs] == [["A", "#2"], ["B", "#1"]], names
    assert any("limit" in n and "N" in n for n in names), names  # the patient's force limit

    # downloads: CSV of the shown run, the one-page PNG report
    with pg.expect_download() as dl:
        pg.click("#csv-link")
    text = Path(dl.value.path()).read_text()
    assert text.startswith("# simulation: 2") and "crank_angle_deg" in text
    with pg.expect_download() as dl:
        pg.click("#report-link")
    assert Path(dl.value.path()).read_bytes()[:4] == b"\x89PNG"

    # the automatic uncertainty check of the 20 s plan (2 × 10 s) finishes: 500 samples ×
    # 20 000 steps exceed the server's sample-step limit, so the page asks for the 300 it
    # accepts (it used to ask for 500 and get a 422 whenever the test outlived the check)
    expect(pg.locator("#unc-progress-text")).to_contain_text("Checked over 300 samples")
    expect(pg.locator("#verdict-text")).not_to_contain_text("failed")
    assert errors == [], errors


def _token(url: str) -> str:
    r = httpx.post(f"{url}/api/v1/login", json={"username": "bob", "password": PASSWORD})
    return r.json()["access_token"]


def test_bad_patient_input_is_explained(server, page):
    pg, errors = page
    _sign_in(pg, server.url)
    pg.click("#patient-new summary")
    pg.fill("#p-code", "PW02")
    pg.fill("#p-mcp-min", "0")
    pg.fill("#p-mcp-max", "300")  # outside 0–130: the browser's own check is bypassed below
    pg.evaluate("document.getElementById('patient-form').noValidate = true")
    pg.click("#patient-save")
    expect(pg.locator("#patient-error")).to_contain_text("MCP max: at most 130°")
    expect(pg.locator("#p-mcp-max")).to_have_attribute("aria-invalid", "true")
    # corrected, it saves; an edit of the selected patient becomes version 2
    pg.fill("#p-mcp-max", "90")
    pg.click("#patient-save")
    expect(pg.locator("#patient-select option:checked")).to_contain_text(
        "PW02 · right index · HL 185 mm · v1"
    )
    pg.fill("#p-hand", "195")
    pg.click("#patient-save")
    expect(pg.locator("#patient-select option:checked")).to_contain_text("HL 195 mm · v2")
    expect(pg.locator("#patient-info")).to_contain_text("version 2")
    # the 422 itself is logged by chromium as a failed resource load; nothing else may be
    assert [e for e in errors if "status of 422" not in e] == [], errors
