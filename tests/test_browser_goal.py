"""Plan by goal in Debian's chromium (Playwright, ``executable_path``), as a therapist.

Create a patient, plan "PIP to 60° in 2 s, hold 3 s" without typing a torque, see the joint
plot with the 60° target, the PIP ROM band and the patient's force-limit lines, and read the
plotted PIP angle back from the page (peak within 2° of the target); an impossible goal is
refused beside the goal with the binding limit in words; an empty torque field in the
advanced editor is refused beside the field and nothing runs. Accessibility: axe-core
(``axe-playwright-python``, bundled, no network) finds no serious/critical violation on the
sign-in, patient and plan/result views; keyboard-only sign-in lands on the main heading; no
horizontal scroll at 390 / 768 / 1280 px. The screenshots of the user guide
(docs/therapists/img/) are taken here: ``EXOTWIN_DOCS_SCREENSHOTS=1 pytest
tests/test_browser_goal.py`` rewrites them.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from _service_support import PASSWORD, LiveServer, add_users, launch_chromium, make_settings
from axe_playwright_python.sync_playwright import Axe
from PIL import Image
from playwright.sync_api import Page, expect, sync_playwright

pytestmark = pytest.mark.browser
expect.set_options(timeout=60_000)  # a shared 2-core machine: fitting + tabulating can be slow

#: The user guide's screenshots are rewritten only when asked (EXOTWIN_DOCS_SCREENSHOTS=1),
#: so a test run leaves the working tree clean; otherwise they go to a temporary folder and
#: are still checked (≤ 150 KB).
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "therapists" / "img"
IMG = (
    DOCS_IMG
    if os.environ.get("EXOTWIN_DOCS_SCREENSHOTS") == "1"
    else Path(tempfile.mkdtemp(prefix="exotwin-shots-"))
)
MAX_PNG_BYTES = 150_000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(make_settings(tmp_path_factory.mktemp("goal"))) as live:
        add_users(live.app)
        yield live


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


def _page(browser: Any, width: int, errors: list[str], height: int = 900) -> Page:
    context = browser.new_context(viewport={"width": width, "height": height})
    pg = context.new_page()
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(f"pageerror {e}"))
    pg.set_default_timeout(60_000)
    return pg


def _sign_in(pg: Page, url: str) -> None:
    pg.goto(url)
    pg.fill("#username", "bob")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    expect(pg.locator("#app-section")).to_be_visible()


def _axe_serious(pg: Page) -> list[str]:
    results = Axe().run(pg)
    return [
        f"{v['id']} ({v['impact']}): {v['help']} — {[n['target'] for n in v['nodes']][:3]}"
        for v in results.response["violations"]
        if v["impact"] in ("serious", "critical")
    ]


def _no_horizontal_scroll(pg: Page) -> tuple[int, int]:
    return pg.evaluate("[document.documentElement.scrollWidth, window.innerWidth]")


def _shot(pg: Page, name: str, locator: str | None = None) -> None:
    """A small PNG (≤ 150 KB, 1280 px wide for a viewport shot) for the user guide."""
    if locator:  # the page's full width, the element's height (at most 1100 px)
        box = pg.locator(locator).bounding_box()
        scroll = pg.evaluate("window.scrollY")
        clip = {"x": 0, "y": box["y"] + scroll - 8, "width": pg.viewport_size["width"]}
        clip["height"] = min(box["height"] + 16, 1100)
        raw = pg.screenshot(full_page=True, clip=clip)
    else:
        raw = pg.screenshot()
    image = Image.open(io.BytesIO(raw)).convert("RGB").quantize(colors=64)
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=True)
    IMG.mkdir(parents=True, exist_ok=True)
    (IMG / name).write_bytes(buf.getvalue())
    assert len(buf.getvalue()) <= MAX_PNG_BYTES, (name, len(buf.getvalue()))


def _create_patient(pg: Page, code: str) -> None:
    pg.click("#patient-new summary")
    pg.fill("#p-code", code)
    pg.fill("#p-pip-min", "0")
    pg.fill("#p-pip-max", "80")
    pg.click("#patient-save")
    expect(pg.locator("#patient-select option:checked")).to_contain_text(f"{code} · right index")
    expect(pg.locator("#patient-ok")).to_contain_text(f"Saved patient {code}")


def _goal_row(pg: Page, target: str, value: str, reach: str, hold: str) -> None:
    row = "#goals tbody tr:first-child"
    pg.select_option(f"{row} select[data-k=target]", target)
    pg.fill(f"{row} input[data-k=value]", value)
    pg.fill(f"{row} input[data-k=ramp_s]", reach)
    pg.fill(f"{row} input[data-k=hold_s]", hold)


def _sim_count(url: str) -> int:
    r = httpx.post(f"{url}/api/v1/login", json={"username": "bob", "password": PASSWORD})
    headers = {"Authorization": f"Bearer {r.json()['access_token']}"}
    return httpx.get(f"{url}/api/v1/simulations/", headers=headers).json()["count"]


def test_goal_plan_target_band_limits_refusals(server, browser):
    errors: list[str] = []
    pg = _page(browser, 1280, errors)
    _sign_in(pg, server.url)
    assert _axe_serious(pg) == [], "plan view before a patient"
    _create_patient(pg, "PG01")
    _shot(pg, "1-patient.png", "#patient-card")
    assert _axe_serious(pg) == [], "patient view"

    # goal mode is the default: no torque field is visible, nothing about N·m is typed
    expect(pg.locator("#mode-goal")).to_be_checked()
    expect(pg.locator("#segments")).to_be_hidden()
    _goal_row(pg, "pip", "60", "2", "3")
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text("Simulation #1")
    expect(pg.locator("#goal-derived")).to_contain_text("Segment 1: PIP 60°")
    expect(pg.locator("#goals tbody tr:first-child .goal-result")).to_contain_text("→")

    plot = pg.evaluate(
        """(() => {
        const d = document.getElementById('plot-joints').data;
        const by = (n) => d.find(t => t.name === n);
        return {names: d.map(t => t.name), pip: by('PIP').y, t: by('PIP').x,
                target: by('PIP target 60°'), band: by('PIP ROM').y,
                colors: ['MCP ROM', 'PIP ROM', 'DIP ROM'].map(n => by(n).fillcolor),
                axes: ['MCP ROM', 'PIP ROM', 'DIP ROM'].map(n => by(n).yaxis || 'y'),
                fam: document.getElementById('plot-force-angle').data.map(t => t.name),
                famx: document.getElementById('plot-force-angle').layout.xaxis.title.text,
                forces: document.getElementById('plot-forces').data.map(t => t.name)};
        })()"""
    )
    assert abs(max(plot["pip"]) - 60) <= 2, max(plot["pip"])  # the plotted simulated PIP
    assert plot["target"]["y"] == [60, 60]
    assert min(plot["band"]) == 0 and max(plot["band"]) == 80  # the patient's PIP ROM
    assert len(set(plot["colors"])) == 3 and len(set(plot["axes"])) == 3  # distinct, apart
    for names in (plot["fam"], plot["forces"]):
        assert "fingertip force limit 10 N" in names and "cuff force limit 15 N" in names
    assert plot["famx"] == "PIP flexion (°)"  # clinical axis by default, no crank angle
    sim = pg.evaluate("fetch('/api/v1/simulations/1').then(r => r.json())")
    assert plot["pip"] == sim["result"]["series"]["joint_angles_deg"]["pip"]
    # the torque the service derived is shown, with its sign
    expect(pg.locator("#plot-torque-summary")).to_contain_text("flexion")
    expect(pg.locator("#warnings li").first).to_be_visible()
    assert pg.get_attribute("#verdict", "aria-live") == "polite"
    expect(pg.locator("#plot-joints-summary")).to_contain_text("PIP target 60°")
    expect(pg.locator("#plot-forces-summary")).to_contain_text("with the motor off, the cuffs")
    _shot(pg, "2-goal-plan.png", "#plan-card")
    _shot(pg, "3-result.png", "#run-card")
    _shot(pg, "4-plots.png", "#plots")
    _shot(pg, "5-joint-plot.png", "#plot-joints")
    assert _axe_serious(pg) == [], "plan/result view"

    # an impossible goal: refused beside the goal, the binding limit in words and degrees
    _goal_row(pg, "pip", "95", "2", "3")
    pg.click("#run-btn")
    err = pg.locator("#goals tbody tr.row-msg .field-error").first
    expect(err).to_contain_text("Segment 1 · target value")
    expect(err).to_contain_text("binding limit: the patient's passive PIP ROM")
    expect(err).to_contain_text("limit 80°")
    expect(pg.locator("#goals tbody tr:first-child input[data-k=value]")).to_have_attribute(
        "aria-invalid", "true"
    )
    _shot(pg, "6-impossible-goal.png", "#plan-card")
    assert _sim_count(server.url) == 1

    # advanced mode: sign convention stated; an empty torque is refused beside the field
    pg.check("#mode-torque")
    expect(pg.locator("#torque-sign")).to_contain_text("+ torque = flexion")
    pg.fill("#segments tbody tr:first-child input[data-k=peak_torque_nm]", "")
    pg.click("#run-btn")
    field_err = pg.locator("#segments tbody tr.row-msg .field-error").first
    expect(field_err).to_contain_text("Segment 1 · peak torque: enter a number")
    expect(pg.locator("#run-error")).to_contain_text("Segment 1 · peak torque")
    assert _sim_count(server.url) == 1  # nothing ran
    # an API 422 is shown beside the field with its label, 1-based, with the unit
    pg.fill("#segments tbody tr:first-child input[data-k=peak_torque_nm]", "3")
    pg.evaluate("document.querySelector('#segments input[data-k=peak_torque_nm]').max = ''")
    pg.click("#run-btn")
    expect(pg.locator("#run-error")).to_contain_text("Segment 1 · peak torque: at most 1 N·m")
    # corrected: the stale message goes, the run happens
    pg.fill("#segments tbody tr:first-child input[data-k=peak_torque_nm]", "0.05")
    expect(pg.locator("#run-error")).to_have_text("")
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text("Simulation #2")
    _shot(pg, "7-advanced-torque.png", "#plan-card")
    # a strong torque drives the finger into the end stop: a STOP warning, the run shown as
    # cut short ("stopped at … s of … s"), degrees not radians
    pg.fill("#segments tbody tr:first-child input[data-k=peak_torque_nm]", "0.6")
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text("Simulation #3")
    stop = pg.locator("#warnings li.stop[data-code=end_stop]")
    expect(stop).to_contain_text("STOP")
    expect(stop).to_contain_text(" s of 10 s")
    text = pg.locator("#warnings").inner_text()
    caution = text.find("CAUTION")
    assert "rad" not in text and (caution == -1 or text.index("STOP") < caution)  # stops first
    sim3 = pg.evaluate("fetch('/api/v1/simulations/3').then(r => r.json())")
    assert sim3["summary"]["termination"] and sim3["duration_s"] < 10
    # a limit warning says when it starts and for how long, not only the peak
    expect(pg.locator("#warnings li[data-code=rom_exceeded]").first).to_contain_text(" s for ")
    _shot(pg, "8-stop-warning.png", "#run-card")

    # grasp by goal: the object's position is given as a PIP angle, not a crank angle
    pg.check("#mode-goal")
    pg.select_option("#contact-kind", "elastic")
    expect(pg.locator("#c-angle")).to_be_hidden()
    pg.fill("#c-touch-pip", "65")
    _goal_row(pg, "force", "2", "2", "2")
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text("Simulation #4")
    expect(pg.locator("#goal-derived")).to_contain_text("fingertip 2 N")
    out = pg.evaluate(
        """(async () => {
        const sim = await (await fetch('/api/v1/simulations/4')).json();
        const plan = await (await fetch('/api/v1/plans/' + sim.plan_id)).json();
        const pid = document.getElementById('patient-select').value;
        const map = await (await fetch('/api/v1/plans/goal/joint-map?patient_id=' + pid)).json();
        return {crank: plan.contact.contact_crank_angle_deg, map, kind: plan.contact.kind};
        })()"""
    )
    crank, pip = out["map"]["crank_angle_deg"], out["map"]["joint_angles_deg"]["pip"]
    k = min(range(len(crank)), key=lambda i: abs(crank[i] - out["crank"]))
    assert out["kind"] == "elastic" and abs(pip[k] - 65) <= 1.5, (out["crank"], pip[k])
    achieved = float(pg.locator("#goals tbody tr:first-child .goal-result").inner_text()[2:-2])
    assert abs(achieved - 2) <= 0.3, achieved
    assert [e for e in errors if "status of 422" not in e] == [], errors
    pg.context.close()


def test_keyboard_sign_in_focus_and_layouts(server, browser):
    errors: list[str] = []
    pg = _page(browser, 1280, errors)
    pg.goto(server.url)
    expect(pg.locator("#login-section")).to_be_visible()
    assert _axe_serious(pg) == [], "sign-in view"
    _shot(pg, "0-sign-in.png")
    pg.keyboard.press("Tab")
    assert pg.evaluate("document.activeElement.id") == "username"
    pg.keyboard.type("bob")
    pg.keyboard.press("Tab")
    pg.keyboard.type(PASSWORD)
    pg.keyboard.press("Enter")
    expect(pg.locator("#app-section")).to_be_visible()
    expect(pg.locator("#app-heading")).to_be_focused()
    # the 3D frame is out of the Tab order (it would take many stops) and has a title
    assert pg.get_attribute("#viewer-frame", "tabindex") == "-1"
    assert pg.get_attribute("#viewer-frame", "title")
    # every input of the segment tables has an accessible name
    unnamed = pg.evaluate(
        """[...document.querySelectorAll('#goals input, #goals select, #segments input')]
           .filter(e => !e.getAttribute('aria-label')).length"""
    )
    assert unnamed == 0
    pg.select_option("#patient-select", index=1)  # PG01 from the first test, or none
    pg.wait_for_timeout(200)
    if pg.locator("#patient-select option").count() > 1:
        pg.click("#run-btn")
        expect(pg.locator("#run-status")).to_contain_text("Simulation #")
    for width in (390, 768, 1280):
        pg.set_viewport_size({"width": width, "height": 900})
        pg.wait_for_timeout(300)  # plotly's responsive relayout
        scroll, inner = _no_horizontal_scroll(pg)
        assert scroll <= inner, (width, scroll, inner)
        if width == 390:
            assert _axe_serious(pg) == [], "phone layout with a result"
    pg.set_viewport_size({"width": 768, "height": 1024})
    pg.wait_for_timeout(300)
    _shot(pg, "9-tablet.png")
    assert [e for e in errors if "status of 422" not in e] == [], errors
    pg.context.close()
