"""Plan by goal in the browser: sign-in → checked goal plan, and "Plan and simulate" → plots.

Starts the service in-process under uvicorn (SQLite in a temporary folder, 3D view off),
creates a user and a patient, then drives Debian's chromium (Playwright,
``executable_path``) as a therapist: sign in, choose the patient, state "PIP to 60° in 2 s,
hold 3 s", press **Plan and simulate**, wait until the verdict and the three result plots
are drawn. The first session is cold (patient fitted and tabulated), later ones warm.
Then, on one page, repeated "Plan and simulate" clicks with alternating targets (each one
derives, saves and simulates a plan; the reconciled-verdict check of the previous run may
still be running on the background pool). Finally a few runs each timed until their
reconciled verdict (the 500-sample uncertainty check) is shown. Prints Markdown tables.
Usage::

    .venv/bin/python bench/bench_goal_page.py [--sessions 4] [--runs 20] [--verdicts 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import uvicorn
from playwright.sync_api import sync_playwright
from sqlmodel import Session

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.core.accounts import create_user  # noqa: E402
from app.core.config import Settings  # noqa: E402
from app.main import create_app  # noqa: E402
from app.models import UserCreate  # noqa: E402

PASSWORD = "bench goal page password"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
DRAWN = """() => ['plot-force-angle', 'plot-forces', 'plot-joints'].every(id => {
  const g = document.getElementById(id); return g.data && g.data.length > 0; })
  && document.querySelectorAll('#warnings li').length > 0"""


#: (server compute of the simulation [ms], page's POST round trip [ms]) per timed run.
SPLIT: list[tuple[float, float]] = []


def _has_verdict() -> bool:
    """Whether this page runs the reconciled verdict (``#unc-progress``)."""
    return 'id="unc-progress"' in (REPO / "static" / "index.html").read_text()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[k]


def _session(browser, url: str, patient_id: str) -> float:
    context = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    pg = context.new_page()
    t0 = time.perf_counter()
    pg.goto(url)
    pg.fill("#username", "bench")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    pg.wait_for_selector(f"#patient-select option[value='{patient_id}']", state="attached")
    pg.select_option("#patient-select", patient_id)
    pg.wait_for_function("document.getElementById('patient-info').textContent.length > 0")
    row = "#goals tbody tr:first-child"
    pg.select_option(f"{row} select[data-k=target]", "pip")
    pg.fill(f"{row} input[data-k=value]", "60")
    pg.fill(f"{row} input[data-k=ramp_s]", "2")
    pg.fill(f"{row} input[data-k=hold_s]", "3")
    pg.click("#run-btn")
    pg.wait_for_function(
        "document.getElementById('run-status').textContent.startsWith('Simulation #')",
        timeout=120_000,
    )
    pg.wait_for_function(DRAWN)
    elapsed = time.perf_counter() - t0
    context.close()
    return elapsed


def _runs(browser, url: str, patient_id: str, n: int) -> list[float]:
    context = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    pg = context.new_page()
    pg.goto(url)
    pg.fill("#username", "bench")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    pg.wait_for_selector(f"#patient-select option[value='{patient_id}']", state="attached")
    pg.select_option("#patient-select", patient_id)
    pg.wait_for_function("document.getElementById('patient-info').textContent.length > 0")
    times = []
    for i in range(n):
        target = "55" if i % 2 else "60"
        pg.fill("#goals tbody tr:first-child input[data-k=value]", target)
        before = pg.evaluate("document.getElementById('run-status').textContent")
        t0 = time.perf_counter()
        pg.click("#run-btn")
        pg.wait_for_function(
            """(b) => { const s = document.getElementById('run-status').textContent;
                        return s !== b && s.startsWith('Simulation #'); }""",
            arg=before,
            timeout=120_000,
        )
        pg.wait_for_function(
            f"""() => document.getElementById('plot-joints').data
                   .some(t => t.name === 'PIP target {target}°')"""
        )
        times.append(time.perf_counter() - t0)
        status = pg.evaluate("document.getElementById('run-status').textContent")
        found = re.search(r"simulated in (\d+) ms \(round trip (\d+) ms\)", status)
        if found:
            SPLIT.append((float(found.group(1)), float(found.group(2))))
    context.close()
    return times


def _verdicts(browser, url: str, patient_id: str, n: int) -> list[tuple[float, float]]:
    """(Run → plots, Run → reconciled verdict) [s] for ``n`` runs, each waiting for its
    verdict (500-sample uncertainty check, progress shown) before the next click."""
    context = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    pg = context.new_page()
    pg.goto(url)
    pg.fill("#username", "bench")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    pg.wait_for_selector(f"#patient-select option[value='{patient_id}']", state="attached")
    pg.select_option("#patient-select", patient_id)
    pg.wait_for_function("document.getElementById('patient-info').textContent.length > 0")
    out = []
    for i in range(n):
        target = str(50 + i)
        pg.fill("#goals tbody tr:first-child input[data-k=value]", target)
        t0 = time.perf_counter()
        pg.click("#run-btn")
        pg.wait_for_function(
            f"""() => (document.getElementById('plot-joints').data || [])
                   .some(t => t.name === 'PIP target {target}°')""",
            timeout=120_000,
        )
        plots = time.perf_counter() - t0
        pg.wait_for_function(
            "document.getElementById('unc-progress-text').textContent.startsWith('Checked over')",
            timeout=300_000,
        )
        out.append((plots, time.perf_counter() - t0))
        pg.wait_for_function(  # the lower-target search (if any) finishes before the next run
            "document.getElementById('unc-progress').hidden", timeout=300_000
        )
    context.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=4, help="browser sessions (1st cold)")
    parser.add_argument("--runs", type=int, default=20, help="'Plan and simulate' clicks")
    parser.add_argument(
        "--verdicts", type=int, default=3, help="runs timed until their reconciled verdict"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(data_dir=Path(tmp), viewer_enabled=False))
        port = _free_port()
        server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
        )
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        while not server.started:
            time.sleep(0.05)
        url = f"http://127.0.0.1:{port}"
        with Session(app.state.engine) as session:
            create_user(session, UserCreate(username="bench", password=PASSWORD))
        token = httpx.post(
            f"{url}/api/v1/login", json={"username": "bench", "password": PASSWORD}
        ).json()["access_token"]
        patient = httpx.post(
            f"{url}/api/v1/patients/",
            json={"code": "B001", "side": "right", "finger": "index", "hand_length_mm": 185},
            headers={"Authorization": f"Bearer {token}"},
        ).json()
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                sessions = [_session(browser, url, patient["id"]) for _ in range(args.sessions)]
                runs = _runs(browser, url, patient["id"], args.runs)
                verdicts = (
                    _verdicts(browser, url, patient["id"], args.verdicts)
                    if args.verdicts and _has_verdict()
                    else []
                )
                browser.close()
        finally:
            server.should_exit = True
            thread.join(timeout=30)
    load = os.getloadavg()[0]
    print(
        f"# plan by goal in the page — {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, load average {load:.1f} at the end\n"
    )
    print("| scripted session: sign-in → goal plan checked, plots drawn | wall time |")
    print("|---|---:|")
    print(f"| cold (patient fitted + tabulated) | {sessions[0]:.2f} s |")
    warm = sessions[1:]
    if warm:
        print(f"| warm, median of {len(warm)} | {statistics.median(warm):.2f} s |")
    print("\n| 'Plan and simulate' → plots (derive + save + simulate + draw) | ms |")
    print("|---|---:|")
    print(f"| p50 of {len(runs)} | {1e3 * _pct(runs, 50):.0f} |")
    print(f"| p95 of {len(runs)} | {1e3 * _pct(runs, 95):.0f} |")
    print(f"| max | {1e3 * max(runs):.0f} |")
    if SPLIT:
        rtt = [r for _, r in SPLIT]
        sim = [c for c, _ in SPLIT]
        print(
            f"| of which the POST round trip (derive + save + simulate + store), p50 / p95 | "
            f"{_pct(rtt, 50):.0f} / {_pct(rtt, 95):.0f} |"
        )
        print(f"| of which the simulation itself, p50 | {_pct(sim, 50):.0f} |")
    if verdicts:
        print("\n| run, waiting for its verdict (500-sample uncertainty) | → plots | → verdict |")
        print("|---|---:|---:|")
        for k, (plots, verdict) in enumerate(verdicts, 1):
            print(f"| {k} | {1e3 * plots:.0f} ms | {verdict:.2f} s |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
