"""Load benchmark of the planning service (issue 11): ``exotwin serve --workers N`` on a
throw-away PostgreSQL database (127.0.0.1:5432, trust auth), loopback only, bounded.

For each worker count it measures
* 200 concurrent ``GET /patients/{id}``: 5xx count, p50/p95 latency, throughput;
* 100 concurrent simulations while a cheap ``GET /users/me`` is sampled every 20 ms:
  5xx count and the cheap GET's p95 during the load;
* the sign-in limit across workers: 6 wrong passwords in a row → which attempt is 429.

Usage::

    PYTHONPATH=$PWD .venv/bin/python bench/bench_load.py            # workers 1, 2, 4
    PYTHONPATH=$PWD .venv/bin/python bench/bench_load.py --workers 2
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import psycopg

REPO = Path(__file__).resolve().parents[1]
ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"
API = "/api/v1"
PASSWORD = "bench load passphrase 7"
PATIENT = {"code": "LOAD-1", "side": "right", "finger": "index", "hand_length_mm": 185}
PLAN = {
    "name": "load",
    "segments": [
        {"peak_torque_nm": 0.05, "ramp_up_s": 1.0, "hold_s": 1.0, "ramp_down_s": 1.0, "rest_s": 1.0}
    ],
    "repetitions": 1,
    "contact": {"kind": "free"},
}


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))] if ordered else 0.0


class _OneGet(asyncio.Protocol):
    """One ``GET`` on a fresh connection, HTTP/1.1, answered with ``Content-Length`` (every
    route this benchmark reads): the cheapest client asyncio offers, so that the burst
    measures the server and not the client (httpx costs ~5 ms of CPU per request, twice the
    server's, on the same two cores)."""

    def __init__(self, request: bytes, done: asyncio.Future[int]) -> None:
        self.request = request
        self.done = done
        self.buf = bytearray()
        self.need = -1

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport
        transport.write(self.request)  # type: ignore[attr-defined]

    def data_received(self, data: bytes) -> None:
        self.buf += data
        if self.need < 0:
            end = self.buf.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(self.buf[:end]).lower()
            at = head.find(b"\r\ncontent-length:")
            length = int(head[at + 17 : head.find(b"\r\n", at + 2)]) if at >= 0 else 0
            self.need = end + 4 + length
        if len(self.buf) >= self.need and not self.done.done():
            self.done.set_result(int(self.buf[9:12]))
            self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.done.done():
            self.done.set_exception(exc or ConnectionError("closed before the whole answer"))


async def raw_get_burst(
    url: str, path: str, headers: dict[str, str], n: int
) -> tuple[list[int], list[float], float]:
    """``n`` concurrent ``GET path``, each on its own new connection (as ``n`` browsers would
    open them): ``(status codes, latencies s from connect to the last byte, wall s)``."""
    host, port = url.removeprefix("http://").split(":")
    lines = [
        f"GET {path} HTTP/1.1",
        f"Host: {host}:{port}",
        *(f"{k}: {v}" for k, v in headers.items()),
    ]
    request = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")
    loop = asyncio.get_running_loop()

    async def one() -> tuple[int, float]:
        t0 = time.perf_counter()
        done: asyncio.Future[int] = loop.create_future()
        await loop.create_connection(lambda: _OneGet(request, done), host, int(port))
        code = await asyncio.wait_for(done, 120)
        return code, time.perf_counter() - t0

    start = time.perf_counter()
    results = await asyncio.gather(*(one() for _ in range(n)))
    wall = time.perf_counter() - start
    return [c for c, _ in results], [t for _, t in results], wall


async def _reads(
    url: str, headers: dict[str, str], pid: str, n: int
) -> tuple[int, list[float], float]:
    codes, times, wall = await raw_get_burst(url, f"{API}/patients/{pid}", headers, n)
    bad = [c for c in codes if c != 200]
    if any(c < 500 for c in bad):
        raise RuntimeError(f"unexpected answers to the reads: {sorted(set(bad))}")
    return sum(c >= 500 for c in codes), times, wall


async def _sims(url: str, headers: dict[str, str], pid: str, plan_id: int, n: int):
    async with httpx.AsyncClient(
        base_url=url, timeout=300, limits=httpx.Limits(max_connections=n + 4)
    ) as c:
        body = {"patient_id": pid, "plan_id": plan_id, "dt_s": 0.001, "output_points": 200}
        cheap: list[float] = []
        done = False

        async def sampler() -> None:
            while not done:
                t0 = time.perf_counter()
                await c.get(f"{API}/users/me", headers=headers)
                cheap.append(time.perf_counter() - t0)
                await asyncio.sleep(0.02)

        task = asyncio.create_task(sampler())
        codes = await asyncio.gather(
            *(c.post(f"{API}/simulations/", json=body, headers=headers) for _ in range(n))
        )
        done = True
        await task
    return sum(r.status_code >= 500 for r in codes), cheap


def run(workers: int, repo: Path = REPO, bursts: int = 3, sims: bool = True) -> dict[str, float]:
    """Serve checkout ``repo`` with ``workers`` processes and measure (see the module doc);
    the read figures are the median over ``bursts`` bursts of 200 (each burst's p50/p95)."""
    name = f"exotwin_load_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    db_url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    data = tempfile.mkdtemp(prefix="exotwin-load-")
    # keep workers × (threads + 10) connections under PostgreSQL's max_connections (100)
    threads = min(32, 90 // workers - 10)
    env = {
        **os.environ,
        # this checkout first; the caller's PYTHONPATH after it (e.g. a folder with uvloop)
        "PYTHONPATH": os.pathsep.join(p for p in (str(repo), os.environ.get("PYTHONPATH")) if p),
        "EXOTWIN_DATA_DIR": data,
        "EXOTWIN_LOGIN_MAX_ATTEMPTS": "5",
        "EXOTWIN_REQUEST_THREADS": str(threads),
    }
    exe = [sys.executable, "-m", "app.cli"]
    port = _port()
    url = f"http://127.0.0.1:{port}"
    proc = None
    try:
        subprocess.run(
            [
                *exe,
                "users",
                "add",
                "loaduser",
                "--superuser",
                "--password-stdin",
                "--database-url",
                db_url,
            ],
            input=PASSWORD + "\n",
            text=True,
            env=env,
            check=True,
            capture_output=True,
        )
        proc = subprocess.Popen(
            [
                *exe,
                "serve",
                "--port",
                str(port),
                "--workers",
                str(workers),
                "--no-viewer",
                "--database-url",
                db_url,
                "--log-level",
                "warning",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}{API}/utils/health-check", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("server did not start")
            time.sleep(0.3)
        time.sleep(2.0 if workers > 1 else 0.2)  # let every worker finish its start-up
        token = httpx.post(
            f"{url}{API}/login", json={"username": "loaduser", "password": PASSWORD}
        ).json()
        h = {"Authorization": f"Bearer {token['access_token']}"}
        pid = httpx.post(f"{url}{API}/patients/", json=PATIENT, headers=h).json()["id"]
        plan_id = httpx.post(f"{url}{API}/plans/", json=PLAN, headers=h).json()["id"]
        httpx.post(
            f"{url}{API}/simulations/",
            json={"patient_id": pid, "plan_id": plan_id},
            headers=h,
            timeout=300,
        )  # warm the fit/tabulation of one worker
        asyncio.run(_reads(url, h, pid, 20))  # every worker's connections and caches warm
        p50s, p95s, rates, read_5xx = [], [], [], 0
        for _ in range(bursts):
            bad, read_t, wall = asyncio.run(_reads(url, h, pid, 200))
            read_5xx += bad
            p50s.append(statistics.median(read_t))
            p95s.append(_pct(read_t, 0.95))
            rates.append(200 / wall)
        sim_5xx, cheap = asyncio.run(_sims(url, h, pid, plan_id, 100)) if sims else (0, [])
        refused_at = 0
        for attempt in range(1, 7):
            r = httpx.post(f"{url}{API}/login", json={"username": "loaduser", "password": "wrong"})
            if r.status_code == 429:
                refused_at = attempt
                break
        return {
            "workers": workers,
            "threads": threads,
            "read_5xx": read_5xx,
            "read_p50_ms": 1000 * statistics.median(p50s),
            "read_p95_ms": 1000 * statistics.median(p95s),
            "reads_per_s": statistics.median(rates),
            "sim_5xx": sim_5xx,
            "cheap_p95_ms": 1000 * _pct(cheap, 0.95),
            "cheap_samples": len(cheap),
            "refused_at": refused_at,
        }
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        with psycopg.connect(ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2, 4])
    parser.add_argument("--repo", type=Path, default=REPO, help="checkout to serve (default: this)")
    parser.add_argument("--bursts", type=int, default=3, help="bursts of 200 reads (median)")
    parser.add_argument("--no-sims", action="store_true", help="reads and sign-in limit only")
    args = parser.parse_args()
    rows = [run(w, args.repo.resolve(), args.bursts, not args.no_sims) for w in args.workers]
    import importlib.util

    fast = [m for m in ("uvloop", "httptools") if importlib.util.find_spec(m) is not None]
    print(
        f"server: {args.repo.resolve()} under uvicorn, loop {'uvloop' if 'uvloop' in fast else 'asyncio'}, HTTP "
        f"{'httptools' if 'httptools' in fast else 'h11'}; reads: a raw asyncio HTTP/1.1 "
        f"client, one new connection per read; load average {os.getloadavg()[0]:.1f}\n"
    )
    print(
        "| workers | 200 reads: 5xx | p50 ms | p95 ms | reads/s | 100 sims: 5xx | cheap GET p95 ms (n) | 429 at attempt |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['workers']} ({r['threads']}) | {r['read_5xx']} | {r['read_p50_ms']:.0f} | {r['read_p95_ms']:.0f} | "
            f"{r['reads_per_s']:.0f} | {r['sim_5xx']} | {r['cheap_p95_ms']:.0f} ({r['cheap_samples']}) | "
            f"{r['refused_at'] or 'never'} |"
        )


if __name__ == "__main__":
    main()
