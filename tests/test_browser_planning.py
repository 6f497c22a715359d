"""Plan history, compare and the reconciled verdict in Debian's chromium (Playwright), as a
therapist (issue 12).

A goal plan run twice unchanged keeps its version; a changed goal makes a new one; a plan
edited elsewhere in between is a conflict that names the plan and keeps the therapist's
edit to reapply; renaming the plan relabels none of the old runs; archive and restore from
the page; the comparison has rows for the parameters (in clinical words), each joint's
range, the peak forces, the warnings and the patient version, and overlaid plots. After
each run the plan is checked over 500 samples of the patient's uncertainty with progress
shown, and one verdict reconciles both; its suggestion ("lowering the PIP target by about
N°") is followed and checked to bring the risk under 5 %.
"""

from __future__ import annotations

import io
import os
import re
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
expect.set_options(timeout=90_000)  # a shared 2-core machine: 500-sample checks are slow


#: As in tests/test_browser_goal.py: the user guide's screenshots are rewritten only with
#: EXOTWIN_DOCS_SCREENSHOTS=1 (else a temporary folder), each ≤ 150 KB.
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "therapists" / "img"
IMG = (
    DOCS_IMG
    if os.environ.get("EXOTWIN_DOCS_SCREENSHOTS") == "1"
    else Path(tempfile.mkdtemp(prefix="exotwin-shots-"))
)


def _shot(pg: Page, name: str, locator: str) -> None:
    box = pg.locator(locator).bounding_box()
    scroll = pg.evaluate("window.scrollY")
    clip = {"x": 0, "y": box["y"] + scroll - 8, "width": pg.viewport_size["width"]}
    clip["height"] = min(box["height"] + 16, 1100)
    image = Image.open(io.BytesIO(pg.screenshot(full_page=True, clip=clip)))
    buf = io.BytesIO()
    image.convert("RGB").quantize(colors=64).save(buf, format="PNG", optimize=True)
    IMG.mkdir(parents=True, exist_ok=True)
    (IMG / name).write_bytes(buf.getvalue())
    assert len(buf.getvalue()) <= 150_000, (name, len(buf.getvalue()))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(make_settings(tmp_path_factory.mktemp("planning"))) as live:
        add_users(live.app)
        yield live


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


def _bob(url: str) -> dict[str, str]:
    r = httpx.post(f"{url}/api/v1/login", json={"username": "bob", "password": PASSWORD})
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def _run(pg: Page, n: int) -> None:
    pg.click("#run-btn")
    expect(pg.locator("#run-status")).to_contain_text(f"Simulation #{n}:")


def _verdict(pg: Page) -> str:
    expect(pg.locator("#unc-progress-text")).to_contain_text("Checked over 500 samples")
    return pg.locator("#verdict-text").inner_text()


def test_history_compare_and_reconciled_verdict(server, browser):
    errors: list[str] = []
    pg = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(f"pageerror {e}"))
    pg.set_default_timeout(90_000)
    pg.goto(server.url)
    pg.fill("#username", "bob")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    expect(pg.locator("#app-section")).to_be_visible()
    pg.click("#patient-new summary")
    pg.fill("#p-code", "PV01")
    pg.fill("#p-pip-min", "0")
    pg.fill("#p-pip-max", "75")
    pg.click("#patient-save")
    expect(pg.locator("#patient-ok")).to_contain_text("Saved patient PV01")
    row = "#goals tbody tr:first-child"
    pg.fill(f"{row} input[data-k=value]", "72")
    pg.fill(f"{row} input[data-k=ramp_s]", "2")
    pg.fill(f"{row} input[data-k=hold_s]", "3")

    # 1 · the reconciled verdict: progress while the 500 samples run, then one sentence.
    # The check takes well under a second, so the progress lines are recorded as they are
    # written (a MutationObserver) instead of being caught on screen in passing.
    pg.evaluate(
        """() => {
        window.__progress = [];
        const el = document.getElementById("unc-progress-text");
        new MutationObserver(() => window.__progress.push(el.textContent))
            .observe(el, {childList: true, characterData: true, subtree: true});
    }"""
    )
    _run(pg, 1)
    _verdict(pg)
    expect(pg.locator("#unc-progress-text")).to_contain_text("Lower target checked")
    progress = pg.evaluate("window.__progress")
    first = next(i for i, t in enumerate(progress) if "Checking the plan over 500 samples" in t)
    search = next(i for i, t in enumerate(progress) if "Finding how much lower the PIP" in t)
    assert first < search, progress
    verdict = pg.locator("#verdict-text").inner_text()
    unc = pg.evaluate("state.unc.unc.exceedance['rom:pip']")
    assert unc["probability"] >= 0.05, unc  # a softer finger overshoots 75°
    assert verdict.startswith("Within limits for the nominal patient;"), verdict
    shown = re.search(r"(\d+(?:\.\d)?) % chance to exceed the PIP ROM given the stiffness", verdict)
    assert shown and abs(float(shown.group(1)) - 100 * unc["probability"]) < 0.51, verdict
    lower = re.search(
        r"— lowering the PIP target by (\d+)° \(to (\d+)°\) brings it under 5 % "
        r"\(checked: (\d(?:\.\d)?|< 1) % over 500 samples\)\.$",
        verdict,
    )
    assert lower and int(lower.group(2)) == 72 - int(lower.group(1)), verdict
    assert pg.get_attribute("#verdict", "aria-live") == "polite"
    _shot(pg, "10-verdict.png", "#run-card")

    # 2 · the same goals again: no new version, a new run of version 1
    _run(pg, 2)
    expect(pg.locator("#plan-ok")).to_contain_text("unchanged (version 1)")
    # following the suggestion: version 2, and the risk is under 5 %
    pg.fill(f"{row} input[data-k=value]", lower.group(2))
    _run(pg, 3)
    expect(pg.locator("#plan-ok")).to_contain_text("(version 2)")
    after = _verdict(pg)
    assert after.startswith("Within limits for the nominal patient; under 5 % chance"), after
    assert pg.evaluate("state.unc.unc.exceedance['rom:pip'].probability") < 0.05, after
    assert "PIP ROM" not in after, after

    # 3 · edited elsewhere meanwhile: a conflict naming the plan; the edit stays to reapply
    plan_id = pg.evaluate("Number(document.getElementById('plan-select').value)")
    url = f"{server.url}/api/v1/plans/{plan_id}"
    other = httpx.patch(url, json={"version": 2, "repetitions": 2}, headers=_bob(server.url))
    assert other.status_code == 200 and other.json()["version"] == 3
    pg.fill(f"{row} input[data-k=value]", "50")
    pg.click("#run-btn")
    expect(pg.locator("#run-error")).to_contain_text("“PIP flexion” was changed by someone else")
    expect(pg.locator("#run-error")).to_contain_text("apply it over version 3")
    expect(pg.locator(f"{row} input[data-k=value]")).to_have_value("50")
    _run(pg, 4)
    expect(pg.locator("#plan-ok")).to_contain_text("(version 4)")

    # 4 · renaming the plan relabels none of the old runs
    renamed = httpx.patch(url, json={"version": 4, "name": "renamed"}, headers=_bob(server.url))
    assert renamed.json()["version"] == 5
    pg.evaluate(f"loadPlans({plan_id}).then(loadSims)")
    expect(pg.locator("#plan-select option:checked")).to_contain_text("renamed")
    labels = pg.locator("#cmp-a option").all_inner_texts()
    assert re.match(r"#1 · PIP flexion · v1 · \d+(\.\d+)? s · ", labels[-1]), labels
    assert labels[0].startswith("#4 · PIP flexion · v4"), labels
    assert not any("renamed" in x for x in labels) and not any("0000" in x for x in labels)

    # 5 · compare run 1 (PIP 72°) with run 3 (the lowered target)
    pg.select_option("#cmp-a", "1")
    pg.select_option("#cmp-b", "3")
    pg.click("#cmp-btn")
    table = pg.locator("#cmp-data")
    expect(table).to_be_visible()

    def cells(name: str) -> list[str]:
        return table.locator(f"tr[data-row='{name}'] td").all_inner_texts()

    a, b = cells("parameters")
    assert "PIP to 72°" in a and f"PIP to {lower.group(2)}°" in b, (a, b)
    assert "free motion" in a and "N·m" not in a
    assert cells("patient version") == ["v1", "v1"]
    for joint in ("MCP", "PIP", "DIP"):
        a, b = cells(f"{joint} range")
        assert re.match(r"-?\d+–\d+° \(ROM", a), a
    assert cells("PIP range")[0].endswith("(ROM 0–75°)")
    assert all("limit 10 N" in c for c in cells("peak fingertip force"))
    assert len(cells("warnings")) == 2 and len(cells("plan (version run)")) == 2
    assert "differs" in (table.locator("tr[data-row='parameters']").get_attribute("class") or "")
    _shot(pg, "11-compare.png", "#compare-card")
    traces = pg.evaluate("document.getElementById('plot-cmp-joints').data.map(t => t.name)")
    assert {"A PIP", "B PIP", "A MCP", "B DIP"} <= set(traces), traces
    results = Axe().run(pg)
    serious = [
        v["id"] for v in results.response["violations"] if v["impact"] in ("serious", "critical")
    ]
    assert serious == [], serious

    # 6 · archive instead of delete, then restore
    pg.click("#plan-archive")
    expect(pg.locator("#plan-ok")).to_contain_text("Archived plan “renamed”")
    assert pg.locator(f"#plan-select option[value='{plan_id}']").count() == 0
    expect(pg.locator("#plan-archived-count")).to_have_text("1")
    pg.click("#plan-archived summary")
    pg.click("#archived-list button")
    expect(pg.locator("#plan-ok")).to_contain_text("Restored plan “renamed”")
    expect(pg.locator("#plan-select option:checked")).to_contain_text("renamed")
    assert httpx.get(url, headers=_bob(server.url)).json()["archived_at"] is None
    assert [e for e in errors if "status of 409" not in e] == [], errors
    pg.context.close()


def test_first_run_page_creates_the_admin(browser, tmp_path):
    with LiveServer(make_settings(tmp_path / "fresh")) as live:  # no users at all
        pg = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
        pg.set_default_timeout(60_000)
        pg.goto(live.url)
        expect(pg.locator("#setup-section")).to_be_visible()
        expect(pg.locator("#login-section")).to_be_hidden()
        expect(pg.locator("#setup-username")).to_be_focused()
        expect(pg.locator("#setup-command")).to_contain_text(
            f"EXOTWIN_DATA_DIR='{tmp_path / 'fresh'}' exotwin users add"
        )
        results = Axe().run(pg)
        serious = [
            v["id"]
            for v in results.response["violations"]
            if v["impact"] in ("serious", "critical")
        ]
        assert serious == [], serious
        pg.fill("#setup-username", "head")
        pg.fill("#setup-password", "plum sextant harbour 42")
        pg.fill("#setup-password2", "plum sextant harbour 41")
        pg.click("#setup-btn")
        expect(pg.locator("#setup-error")).to_have_text("The two passwords differ.")
        pg.fill("#setup-password2", "plum sextant harbour 42")
        pg.click("#setup-btn")
        expect(pg.locator("#app-section")).to_be_visible()
        expect(pg.locator("#user-name")).to_have_text("head")
        # a second visitor gets the sign-in form, not the first-run form
        other = browser.new_context().new_page()
        other.goto(live.url)
        expect(other.locator("#login-section")).to_be_visible()
        expect(other.locator("#setup-section")).to_be_hidden()
        other.context.close()
        pg.context.close()
