"""The course section of the page in Debian's chromium: record two sessions from their
recordings, show the course (table, narrative, plotted stiffness with intervals), accept the
measured stiffness and then the crank friction into new profile versions, the exports, and a
replay as live recorded from the page whose measures follow (pending → ready) — without
console errors."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _service_support import (
    PASSWORD,
    PATIENT,
    LiveServer,
    add_users,
    http_login,
    launch_chromium,
    make_settings,
)
from playwright.sync_api import expect, sync_playwright
from test_course import recording, simulate_course

pytestmark = pytest.mark.browser

expect.set_options(timeout=60_000)  # a shared 2-core machine: fitting + tabulating can be slow


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with LiveServer(make_settings(tmp_path / "server")) as live:
        add_users(live.app)
        yield live


def test_record_show_accept_and_export_the_course(server, tmp_path):
    course = simulate_course(tmp_path, sessions=2)
    files = []
    for k, run in enumerate(course["runs"]):
        path = tmp_path / f"week-{k + 1}.csv"
        path.write_text(recording(run, k).to_csv_text())
        files.append(path)
    headers = http_login(server.url)
    patient = httpx.post(f"{server.url}/api/v1/patients/", json=PATIENT, headers=headers).json()
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        context = browser.new_context(viewport={"width": 1400, "height": 1800})
        pg = context.new_page()
        pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(server.url)
        pg.fill("#username", "alice")
        pg.fill("#password", PASSWORD)
        pg.click("#login-btn")
        expect(pg.locator("#app-section")).to_be_visible()
        pg.select_option("#patient-select", patient["id"])
        expect(pg.locator("#patient-info")).to_contain_text("Phalanges used")

        pg.click("#course-show")
        expect(pg.locator("#course-table")).to_contain_text("No recorded sessions yet")
        for k, path in enumerate(files):
            pg.set_input_files("#course-file", str(path))
            pg.select_option("#course-kind", "replay")
            pg.fill("#course-start", f"2026-11-{10 + 7 * k}T10:00")
            pg.click("#course-btn")
            expect(pg.locator("#course-table tbody tr.course-line")).to_have_count(k + 1)
        lines = pg.locator("#course-table tr.course-line")
        expect(lines.nth(0)).to_contain_text("PIP active range")
        expect(lines.nth(1)).to_contain_text("(7 days earlier)")
        expect(lines.nth(1)).to_contain_text("no limit exceeded")
        plot = pg.evaluate(
            """(() => { const g = document.getElementById('plot-course-stiffness');
               return g.data.map(t => ({name: t.name, y: t.y, plus: t.error_y.array})); })()"""
        )
        api = httpx.get(
            f"{server.url}/api/v1/patients/{patient['id']}/course", headers=headers
        ).json()
        drawn = {t["name"]: t for t in plot}
        values = [s["stiffness"]["pip_dip"]["value"] for s in api["sessions"]]
        assert drawn["pip+dip"]["y"] == values
        assert all(p > 0 for p in drawn["pip+dip"]["plus"])  # interval bars drawn
        href = pg.get_attribute("#course-fhir", "href")
        assert href == f"/api/v1/patients/{patient['id']}/course/fhir"
        bundle = pg.evaluate(f"fetch('{href}').then(r => r.json())")
        assert bundle["resourceType"] == "Bundle" and len(bundle["entry"]) > 10

        # accept the latest session's stiffness: a new version, its provenance shown
        pg.locator(".course-accept[data-parts='stiffness']").last.click()
        expect(pg.locator("#course-status")).to_contain_text("measured on 2026-11-17 from session")
        expect(pg.locator("#patient-select option:checked")).to_contain_text("v2")
        expect(pg.locator("#course-table")).to_contain_text("accepted → v2 (stiffness)")
        # its crank friction (absolute) may still be accepted alone: v3, provenance shown
        friction = pg.locator(".course-accept[data-parts='crank_friction']")
        expect(friction).to_have_count(2)
        friction.last.click()
        expect(pg.locator("#course-status")).to_contain_text("replaces the device's nominal")
        expect(pg.locator("#patient-select option:checked")).to_contain_text("v3")
        expect(pg.locator("#course-table")).to_contain_text(
            "accepted → v3 (crank friction + stiffness)"
        )
        context.close()
        browser.close()
    assert errors == []


def test_a_replay_as_live_is_recorded_and_its_measures_follow_on_the_page(server, tmp_path):
    from test_api_mirror import mcap_bytes, ramp

    bag = tmp_path / "week-1.mcap"
    bag.write_bytes(mcap_bytes(tmp_path, ramp(2.5)))
    headers = http_login(server.url)
    patient = httpx.post(f"{server.url}/api/v1/patients/", json=PATIENT, headers=headers).json()
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        context = browser.new_context(viewport={"width": 1400, "height": 1800})
        pg = context.new_page()
        pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(server.url)
        pg.fill("#username", "alice")
        pg.fill("#password", PASSWORD)
        pg.click("#login-btn")
        expect(pg.locator("#app-section")).to_be_visible()
        pg.select_option("#patient-select", patient["id"])
        expect(pg.locator("#patient-info")).to_contain_text("Phalanges used")
        expect(pg.locator("#live-record")).to_be_checked()  # the page records by default
        pg.set_input_files("#live-file", str(bag))
        pg.fill("#live-speed", "10")
        pg.click("#live-replay-btn")
        expect(pg.locator("#live-status")).to_contain_text("as live")
        pg.wait_for_timeout(1000)  # 2.5 s at ×10
        pg.click("#live-stop-btn")
        # the stop answers with the record; the panel follows it to ready
        expect(pg.locator("#live-status")).to_contain_text("measures ready")
        expect(pg.locator("#live-status")).to_contain_text("stopped · record #")
        pg.click("#course-show")
        expect(pg.locator("#course-table tbody tr.course-line")).to_have_count(1)
        expect(pg.locator("#course-table tr.course-line")).to_contain_text("PIP active range")
        context.close()
        browser.close()
    rows = httpx.get(
        f"{server.url}/api/v1/patients/{patient['id']}/sessions", headers=headers
    ).json()
    assert [(r["kind"], r["measures_state"]) for r in rows] == [("replay", "ready")]
    assert errors == []
