"""Rates and latencies that used to be asserted inside tests (issue 16: numbers go in bench/).

Measures, on this machine, in one process (the app in-process under ``TestClient`` and
under uvicorn on loopback, SQLite in a temporary folder, 3D view off):

* the event loop's health-check latency while 20 simulations run at once (was: test median
  < 500 ms in tests/test_api_load.py);
* the inverse planner's server compute time (was: ``compute_ms < 5000`` in
  tests/test_api_analysis.py);
* the live mirror's SSE feed rate while a 1 kHz recording replays (was: ≥ 30 Hz in
  tests/test_api_mirror.py).

The browser page's live redraw rate (was: ≥ 15 Hz in tests/test_browser_live.py) needs
chromium; it is not measured here. Prints a Markdown table. Usage::

    PYTHONPATH=. .venv/bin/python bench/bench_rates.py [--seconds 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import _service_support as support  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402

from app.live.replay import JointStateRecord, write_joint_states  # noqa: E402
from app.main import create_app  # noqa: E402

__all__ = ["main"]

API = "/api/v1"


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def _health_under_load(tmp: Path) -> list[float]:
    with support.LiveServer(support.make_settings(tmp / "load")) as live:
        support.add_users(live.app)
        base = f"{live.url}{API}"
        headers = support.http_login(live.url)
        with httpx.Client(base_url=base, headers=headers, timeout=300) as c:
            patient = c.post("/patients/", json=support.PATIENT).json()
            plan = c.post("/plans/", json=support.PLAN).json()
        body = {"patient_id": patient["id"], "plan_id": plan["id"]}
        done, health_ms = threading.Event(), []

        def probe() -> None:
            with httpx.Client(timeout=30) as c:
                while not done.is_set():
                    t0 = time.perf_counter()
                    c.get(f"{base}/utils/health-check").raise_for_status()
                    health_ms.append((time.perf_counter() - t0) * 1000)
                    time.sleep(0.05)

        def one(_: int) -> int:
            with httpx.Client(base_url=base, headers=headers, timeout=300) as c:
                return c.post("/simulations/", json=body).status_code

        prober = threading.Thread(target=probe, daemon=True)
        prober.start()
        with ThreadPoolExecutor(20) as pool:
            codes = list(pool.map(one, range(20)))
        done.set()
        prober.join(timeout=30)
        assert codes == [201] * 20, codes
        return health_ms


def _ramp(seconds: float, rate: float = 1000.0) -> list[JointStateRecord]:
    n, period, start = round(seconds * rate), round(1e9 / rate), 1_700_000_000 * 10**9
    return [
        JointStateRecord(
            stamp_sec=(start + k * period) // 10**9,
            stamp_nanosec=(start + k * period) % 10**9,
            names=("crank",),
            positions=(0.1 + 0.6 * k / n,),
            velocities=(0.6 / seconds,),
            efforts=(0.02 + 0.005 * math.sin(k / 80.0),),
            log_time=start + k * period,
        )
        for k in range(n)
    ]


def _inverse_and_feed(tmp: Path, seconds: float) -> tuple[list[float], float, int]:
    app = create_app(support.make_settings(tmp / "inproc"))
    with TestClient(app) as client:
        support.add_users(app)
        auth = support.login_headers(client)
        patient = client.post(f"{API}/patients/", json=support.PATIENT, headers=auth).json()
        computes = []
        for angle in (40.0, 50.0, 60.0):
            body = {
                "patient_id": patient["id"],
                "target": {"kind": "joint_angle", "joint": "mcp", "angle_deg": angle},
            }
            r = client.post(f"{API}/plans/inverse", json=body, headers=auth)
            r.raise_for_status()
            computes.append(float(r.json()["compute_ms"]))
        bag = write_joint_states(tmp / "bag", _ramp(seconds + 1.0))
        data = next(bag.glob("*.mcap")).read_bytes()
        r = client.post(
            f"{API}/mirror/live/replay",
            data={"patient_id": patient["id"]},
            files={"file": ("s.mcap", data)},
            headers=auth,
        )
        r.raise_for_status()
        arrivals = []
        with client.stream("GET", f"{API}/mirror/live/stream", headers=auth) as response:
            name, t_end = None, time.perf_counter() + seconds
            for line in response.iter_lines():
                if line.startswith("event:"):
                    name = line[6:].strip()
                elif line.startswith("data:") and name == "state":
                    json.loads(line[5:])
                    arrivals.append(time.perf_counter())
                if time.perf_counter() > t_end:
                    break
        client.post(f"{API}/mirror/live/stop", headers=auth)
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else float("nan")
    return computes, (len(arrivals) - 1) / span, len(arrivals)


def main(argv: list[str] | None = None) -> int:
    """Run the measurements and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="feed listening time [s]")
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="exotwin-bench-rates-"))
    health = _health_under_load(tmp)
    computes, feed_hz, states = _inverse_and_feed(tmp, args.seconds)
    print(f"# bench_rates: {os.cpu_count()} CPUs, SQLite, 3D view off")
    print()
    print("| measurement | n | value |")
    print("|---|---|---|")
    print(
        f"| health-check latency during 20 concurrent simulations | {len(health)} | "
        f"p50 {statistics.median(health):.0f} ms, p95 {_percentile(health, 0.95):.0f} ms |"
    )
    print(
        f"| inverse plan, server compute | {len(computes)} | "
        f"p50 {statistics.median(computes):.0f} ms, max {max(computes):.0f} ms |"
    )
    print(f"| live mirror SSE feed (1 kHz replay) | {states} states | {feed_hz:.1f} Hz |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
