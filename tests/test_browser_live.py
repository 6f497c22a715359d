"""The live-session panel in Debian's chromium (Playwright, ``executable_path``, no downloads):
replay an MCAP written here with ``rosbags`` as live, read the live plots' data back from the
page while they advance, see the 3D view follow the live chain, compare a recorded session,
and open the offline ``/docs`` — without console errors or requests to other hosts."""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _service_support import (
    PASSWORD,
    PATIENT,
    PLAN,
    LiveServer,
    add_users,
    free_port,
    http_login,
    launch_chromium,
    make_settings,
)
from playwright.sync_api import Page, expect, sync_playwright

from app.live.replay import JointStateRecord, write_joint_states

pytestmark = pytest.mark.browser

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(10 + (os.getpid() + 53) % 90))


expect.set_options(timeout=30_000)
API = "/api/v1"


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    """A live server with the 3D view on its own free loopback port."""
    settings = make_settings(tmp_path, viewer_enabled=True, viewer_port=free_port())
    with LiveServer(settings) as live:
        add_users(live.app)
        yield live


@pytest.fixture
def page(server: LiveServer) -> Iterator[tuple[Page, list[str], list[str]]]:
    """A chromium page, its console/page errors and every URL it requested."""
    errors: list[str] = []
    requests: list[str] = []
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        context = browser.new_context(viewport={"width": 1400, "height": 2400})
        pg = context.new_page()
        pg.on(
            "console",
            lambda m: (
                errors.append(f"console {m.text} @ {m.location}") if m.type == "error" else None
            ),
        )
        pg.on("pageerror", lambda e: errors.append(f"pageerror {e}"))
        pg.on("request", lambda r: requests.append(r.url))
        pg.set_default_timeout(60_000)
        yield pg, errors, requests
        context.close()
        browser.close()


def device_bag(folder: Path, seconds: float = 6.0, rate: float = 500.0) -> Path:
    """A recorded device session (crank 0.1 → 0.8 rad) as a rosbag2 MCAP; the .mcap path."""
    n = round(seconds * rate)
    start = 1_700_000_000 * 10**9
    period = round(1e9 / rate)
    records = []
    for k in range(n):
        t = start + k * period
        records.append(
            JointStateRecord(
                stamp_sec=t // 10**9,
                stamp_nanosec=t % 10**9,
                names=("crank",),
                positions=(0.1 + 0.7 * k / n,),
                velocities=(0.7 / seconds,),
                efforts=(0.02 + 0.01 * math.sin(k / 50.0),),
                log_time=t,
            )
        )
    bag = write_joint_states(folder / "session", records)
    return next(bag.glob("*.mcap"))


def _trace_lengths(pg: Page) -> dict[str, int]:
    return pg.evaluate(
        """(() => {
        const c = document.getElementById('plot-live-crank').data;
        const j = document.getElementById('plot-live-joints').data;
        const f = document.getElementById('plot-live-forces').data;
        return {planned: c[0].x.length, measured: c[1].x.length,
                mcp: j.find(t => t.name === 'MCP').y.length, tip: f[0].y.length,
                last_t: c[1].x[c[1].x.length - 1] ?? -1};
        })()"""
    )


def test_replay_as_live_plots_advance_3d_follows_recorded_compare_docs(server, page, tmp_path):
    pg, errors, requests = page
    headers = http_login(server.url)
    base = f"{server.url}{API}"
    patient = httpx.post(f"{base}/patients/", json=PATIENT, headers=headers).json()
    plan = httpx.post(f"{base}/plans/", json=PLAN, headers=headers).json()
    sim = httpx.post(
        f"{base}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.002},
        headers=headers,
        timeout=60,
    ).json()
    mcap = device_bag(tmp_path)

    pg.goto(server.url)
    pg.fill("#username", "alice")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    expect(pg.locator("#app-section")).to_be_visible()
    pg.select_option("#patient-select", patient["id"])
    expect(pg.locator("#patient-info")).to_contain_text("Phalanges used")
    expect(pg.locator("#live-sim option")).to_have_count(2)  # none + the stored simulation
    expect(pg.locator("#live-status")).to_contain_text("feed connected")
    expect(pg.locator("#live-ros-btn")).to_be_enabled()  # the ros extra is installed here

    # replay the recording as live, the stored simulation drawn under it
    pg.select_option("#live-sim", str(sim["id"]))
    pg.set_input_files("#live-file", str(mcap))
    pg.click("#live-replay-btn")
    expect(pg.locator("#live-status")).to_contain_text("replaying session 1")
    expect(pg.locator("#live-badge")).to_contain_text("running")
    pg.wait_for_function(
        "document.getElementById('plot-live-crank').data[1].x.length > 5", timeout=30_000
    )
    first = _trace_lengths(pg)
    pg.wait_for_timeout(1500)
    second = _trace_lengths(pg)
    assert first["planned"] == len(sim["result"]["series"]["time_s"]) > 100
    assert second["measured"] > first["measured"], (first, second)  # the page keeps drawing
    assert second["last_t"] > first["last_t"] + 1.0  # device time advances in real time
    assert second["mcp"] == second["measured"] and second["tip"] == second["measured"]
    crank = pg.evaluate("document.getElementById('plot-live-crank').data[1].y")
    assert all(5.0 <= y <= 47.0 for y in crank)  # 0.1 → 0.8 rad in degrees
    expect(pg.locator("#live-counters")).to_contain_text("rejected 0")
    expect(pg.locator("#live-now")).to_contain_text("MCP")

    # the 3D view follows the live closed chain
    status: dict = {}
    for _ in range(60):
        status = httpx.get(f"{base}/utils/viewer", headers=headers).json()
        if status["live"] and status["clients"] >= 1 and status["live_frames"] >= 20:
            break
        pg.wait_for_timeout(250)
    assert status["live"] and status["live_frames"] >= 20, status
    frames0 = status["live_frames"]
    pg.wait_for_timeout(1000)
    status = httpx.get(f"{base}/utils/viewer", headers=headers).json()
    # it keeps following (40 Hz nominal; a rate is a benchmark figure, not asserted here:
    # on the shared 2-core machine it fell to 10 Hz under a load of 12)
    assert status["live_frames"] >= frames0 + 5, (frames0, status)
    pg.locator("#viewer-frame").scroll_into_view_if_needed()  # off-screen frames are throttled
    expect(pg.frame_locator("#viewer-frame").locator("body")).to_contain_text("(live)")

    pg.click("#live-stop-btn")
    expect(pg.locator("#live-status")).to_contain_text("session 1 stopped")
    expect(pg.locator("#live-badge")).to_contain_text("(idle)")
    assert httpx.get(f"{base}/utils/viewer", headers=headers).json()["live"] is False

    # recorded session: the exotwin replay comparison in the page
    pg.set_input_files("#rec-file", str(mcap))
    pg.click("#rec-btn")
    expect(pg.locator("#rec-table")).to_contain_text("crank angle RMSE")
    expect(pg.locator("#rec-table")).to_contain_text("best time shift")
    names = pg.evaluate("document.getElementById('plot-rec').data.map(t => t.name)")
    assert names == ["twin (predicted)", "measured"]

    # the offline API docs render under the self-only CSP
    pg.goto(f"{server.url}/docs")
    expect(pg.locator(".swagger-ui .opblock").first).to_be_visible()
    assert pg.locator(".swagger-ui .opblock").count() > 20
    expect(pg.locator(".swagger-ui")).to_contain_text("/api/v1/mirror/live/stream")

    viewer_url = status["url"]
    local = (server.url, viewer_url, viewer_url.replace("http", "ws"))
    foreign = [
        u for u in requests if not u.removeprefix("blob:").startswith(local) and u[:5] != "data:"
    ]
    assert foreign == [], foreign
    assert errors == [], errors


@pytest.mark.ros
def test_a_silent_device_shows_waiting_for_device_not_the_previous_values(server, page, tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from app.live.ros_bridge import DevicePlayer

    pg, errors, _ = page
    headers = http_login(server.url)
    patient = httpx.post(f"{server.url}{API}/patients/", json=PATIENT, headers=headers).json()
    pg.goto(server.url)
    pg.fill("#username", "alice")
    pg.fill("#password", PASSWORD)
    pg.click("#login-btn")
    expect(pg.locator("#app-section")).to_be_visible()
    pg.select_option("#patient-select", patient["id"])
    expect(pg.locator("#live-status")).to_contain_text("feed connected")
    now = pg.locator("#live-now")

    # a replay leaves its values on the page ...
    pg.set_input_files("#live-file", str(device_bag(tmp_path, seconds=2.0)))
    pg.click("#live-replay-btn")
    expect(now).to_contain_text("MCP")
    pg.click("#live-stop-btn")
    expect(pg.locator("#live-status")).to_contain_text("stopped")

    # ... and a live device that sends nothing does not show them
    topic = f"/browsertest_{os.getpid()}/joint_states"
    pg.fill("#live-topic", topic)
    pg.click("#live-ros-btn")
    expect(pg.locator("#live-status")).to_contain_text(f"mirroring {topic}")
    expect(now).to_contain_text("waiting for device")
    expect(now).to_contain_text("nothing received yet")
    expect(now).not_to_contain_text("MCP")

    context = Context()
    rclpy.init(context=context)
    node = Node("browsertest_device", context=context)
    try:
        player = DevicePlayer(node, topic)
        assert player.wait_for_subscribers(1, timeout=30.0)
        start = time.time()
        records = [
            JointStateRecord.crank(start + k * 2e-3, 0.2 + 0.3 * k / 1500, 0.05, 0.02)
            for k in range(1500)
        ]
        device = threading.Thread(target=player.play, args=(records,))
        device.start()
        expect(now).to_contain_text("MCP")  # the device's values, live
        expect(now).not_to_contain_text("waiting")
        device.join(30)
        # the device went silent: within about a second the stale values are replaced
        expect(now).to_contain_text("waiting for device", timeout=15_000)
        expect(now).to_contain_text("nothing received for")
        expect(now).not_to_contain_text("MCP")
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    pg.click("#live-stop-btn")
    expect(now).not_to_contain_text("waiting")  # no session: nothing to wait for
    assert errors == [], errors
