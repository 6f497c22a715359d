"""Load: 20 concurrent simulate requests against a live uvicorn server all succeed, and
the event loop keeps answering while simulations run (they run on the thread pool)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import _service_support as support
import httpx
from _service_support import PATIENT, PLAN, http_login

live_server = support.live_server


def test_twenty_concurrent_simulations_succeed_and_loop_stays_responsive(live_server):
    base = f"{live_server.url}/api/v1"
    headers = http_login(live_server.url)
    with httpx.Client(base_url=base, headers=headers, timeout=300) as c:
        patient = c.post("/patients/", json=PATIENT).json()
        plan = c.post("/plans/", json=PLAN).json()
    body = {"patient_id": patient["id"], "plan_id": plan["id"]}

    done = threading.Event()
    health_ms: list[float] = []

    def probe() -> None:
        with httpx.Client(timeout=30) as c:
            while not done.is_set():
                t0 = time.perf_counter()
                assert c.get(f"{base}/utils/health-check").json() is True
                health_ms.append((time.perf_counter() - t0) * 1000)
                time.sleep(0.05)

    def one(_: int) -> httpx.Response:
        with httpx.Client(base_url=base, headers=headers, timeout=300) as c:
            return c.post("/simulations/", json=body)

    prober = threading.Thread(target=probe, daemon=True)
    prober.start()
    with ThreadPoolExecutor(20) as pool:
        responses = list(pool.map(one, range(20)))
    done.set()
    prober.join(timeout=30)

    assert [r.status_code for r in responses] == [201] * 20, [r.text[:200] for r in responses]
    ids = {r.json()["id"] for r in responses}
    assert len(ids) == 20
    hits = [r.json()["summary"]["tabulation_cache_hit"] for r in responses]
    assert hits.count(False) == 1  # tabulated once, even under concurrency
    first = responses[0].json()["result"]["series"]["crank_angle_deg"]
    assert all(r.json()["result"]["series"]["crank_angle_deg"] == first for r in responses)
    # the event loop answered while 20 simulations were queued / running
    assert len(health_ms) >= 3  # (its latency is a number: bench/bench_rates.py)
    with httpx.Client(base_url=base, headers=headers) as c:
        assert c.get("/simulations/").json()["count"] == 20
