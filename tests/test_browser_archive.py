"""The page's patient archive in Debian's chromium: choose a patient, "Archive patient"
removes it from the list, "Show archived patients" lists it with "Restore patient", which
brings it back — against the real service, without console errors."""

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

pytestmark = pytest.mark.browser
expect.set_options(timeout=60_000)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with LiveServer(make_settings(tmp_path)) as live:
        add_users(live.app)
        yield live


def test_archive_and_restore_a_patient_on_the_page(server):
    h = http_login(server.url)
    kept = httpx.post(
        f"{server.url}/api/v1/patients/", json={**PATIENT, "code": "KEEP-1"}, headers=h
    ).json()
    gone = httpx.post(f"{server.url}/api/v1/patients/", json=PATIENT, headers=h).json()
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        pg = browser.new_page(viewport={"width": 1400, "height": 1400})
        pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(server.url)
        pg.fill("#username", "alice")
        pg.fill("#password", PASSWORD)
        pg.click("#login-btn")
        expect(pg.locator("#app-section")).to_be_visible()
        options = pg.locator("#patient-select option")
        expect(options).to_have_count(3)  # "— choose —" and two patients
        expect(pg.locator("#patient-archive-btn")).to_be_hidden()
        pg.select_option("#patient-select", gone["id"])
        expect(pg.locator("#patient-archive-btn")).to_have_text("Archive patient")
        pg.click("#patient-archive-btn")
        expect(options).to_have_count(2)
        expect(pg.locator(f'#patient-select option[value="{kept["id"]}"]')).to_have_count(1)
        pg.check("#patient-show-archived")
        expect(options).to_have_count(2)  # "— choose —" and the archived one
        pg.select_option("#patient-select", gone["id"])
        expect(pg.locator("#patient-archive-btn")).to_have_text("Restore patient")
        pg.click("#patient-archive-btn")
        expect(options).to_have_count(1)
        pg.uncheck("#patient-show-archived")
        expect(options).to_have_count(3)
        browser.close()
    listed = httpx.get(f"{server.url}/api/v1/patients/", headers=h).json()
    assert {p["code"] for p in listed["data"]} == {"KEEP-1", PATIENT["code"]}
    assert not errors, errors
