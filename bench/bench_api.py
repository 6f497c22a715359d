"""Latency of ``POST /api/v1/simulations`` for a 10 s plan, warm tabulation cache.

Starts the service under uvicorn in a subprocess (SQLite in a temporary folder, 3D view
off), signs in, creates a patient and a 10 s plan, warms the cache, then times
sequential requests and a burst of concurrent ones. Prints p50/p95 (ms) as a Markdown
table. Usage::

    .venv/bin/python bench/bench_api.py [--requests 50] [--concurrent 20] [--dt 0.001]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]
PASSWORD = "bench-password-123"
PLAN = {
    "name": "bench 10 s",
    "segments": [
        {"peak_torque_nm": 0.05, "ramp_up_s": 2.0, "hold_s": 3.0, "ramp_down_s": 2.0, "rest_s": 3.0}
    ],
    "repetitions": 1,
    "contact": {"kind": "elastic", "size_mm": 40, "stiffness_n_per_mm": 0.5},
}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns 0 when every request succeeded."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=50, help="sequential requests")
    parser.add_argument("--concurrent", type=int, default=20, help="requests in the burst")
    parser.add_argument("--dt", type=float, default=1e-3, help="integrator step, s")
    args = parser.parse_args(argv)

    tmp = tempfile.mkdtemp(prefix="exotwin-bench-")
    env = {
        **os.environ,
        "EXOTWIN_DATA_DIR": tmp,
        "EXOTWIN_VIEWER_ENABLED": "false",
        "PYTHONPATH": str(REPO),
    }
    py = sys.executable
    subprocess.run(
        [
            py,
            "-c",
            "import sys; from app.cli_serve import register; import argparse;"
            "p = argparse.ArgumentParser(); s = p.add_subparsers(); register(s);"
            "a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))",
            "users",
            "add",
            "bench",
            "--password-stdin",
        ],
        input=PASSWORD + "\n",
        text=True,
        env=env,
        check=True,
        cwd=REPO,
        capture_output=True,
    )
    port = _free_port()
    server = subprocess.Popen(
        [
            py,
            "-m",
            "uvicorn",
            "app.main:create_app",
            "--factory",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        env=env,
        cwd=REPO,
    )
    base = f"http://127.0.0.1:{port}/api/v1"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/utils/health-check", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit("server did not start")
            time.sleep(0.2)
        token = httpx.post(f"{base}/login", json={"username": "bench", "password": PASSWORD})
        headers = {"Authorization": f"Bearer {token.json()['access_token']}"}
        with httpx.Client(base_url=base, headers=headers, timeout=120) as client:
            patient = client.post(
                "/patients/",
                json={"code": "BENCH", "side": "right", "hand_length_mm": 185},
            ).json()
            plan = client.post("/plans/", json=PLAN).json()
            body = {"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": args.dt}
            t0 = time.perf_counter()
            cold = client.post("/simulations/", json=body)
            cold_ms = (time.perf_counter() - t0) * 1000
            cold.raise_for_status()
            for _ in range(3):
                client.post("/simulations/", json=body).raise_for_status()
            latencies, computes = [], []
            for _ in range(args.requests):
                t0 = time.perf_counter()
                r = client.post("/simulations/", json=body)
                latencies.append((time.perf_counter() - t0) * 1000)
                r.raise_for_status()
                computes.append(r.json()["compute_ms"])
            steps = r.json()["summary"]["steps"]

        def one(_: int) -> tuple[int, float]:
            with httpx.Client(base_url=base, headers=headers, timeout=120) as c:
                t0 = time.perf_counter()
                resp = c.post("/simulations/", json=body)
                return resp.status_code, (time.perf_counter() - t0) * 1000

        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.concurrent) as pool:
            burst = list(pool.map(one, range(args.concurrent)))
        burst_wall = (time.perf_counter() - t0) * 1000
    finally:
        server.terminate()
        server.wait(timeout=30)

    ok = sum(1 for status, _ in burst if status == 201)
    burst_ms = [ms for _, ms in burst]
    print(
        f"# bench_api: 10 s plan, elastic contact, dt = {args.dt:g} s ({steps} steps), "
        f"tabulated mode, SQLite, uvicorn 1 process, {os.cpu_count()} CPUs"
    )
    print()
    print("| measurement | n | p50 (ms) | p95 (ms) |")
    print("|---|---|---|---|")
    print(f"| cold (fit + tabulate + simulate) | 1 | {cold_ms:.0f} | {cold_ms:.0f} |")
    print(
        f"| warm, sequential, round trip | {len(latencies)} | "
        f"{statistics.median(latencies):.0f} | {_percentile(latencies, 0.95):.0f} |"
    )
    print(
        f"| warm, sequential, server compute | {len(computes)} | "
        f"{statistics.median(computes):.0f} | {_percentile(computes, 0.95):.0f} |"
    )
    print(
        f"| warm, {args.concurrent} concurrent, round trip | {len(burst_ms)} | "
        f"{statistics.median(burst_ms):.0f} | {_percentile(burst_ms, 0.95):.0f} |"
    )
    print()
    print(f"concurrent burst: {ok}/{len(burst)} succeeded (201), wall {burst_wall:.0f} ms")
    return 0 if ok == len(burst) else 1


if __name__ == "__main__":
    sys.exit(main())
