"""Side-by-side server CPU per request (load-independent) of two checkouts of exotwin, e.g.
the previous ``main`` and this branch: both served at once (``--workers`` each, 1 by
default; a throw-away PostgreSQL database each), bursts of 200 concurrent
``GET /patients/{id}`` and 200 ``GET /users/me`` alternated A/B (the raw client of
bench_load); CPU = utime + stime of the server process tree; the p50/p95 of each read burst
too (same minute, same load).

Usage::

    PYTHONPATH=$PWD .venv/bin/python bench/bench_read_cpu.py --before /work/main --after .
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import psycopg

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_load as b

_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """CPU seconds of ``pid`` and its children (uvicorn's supervisor and worker)."""
    pids = [pid]
    with contextlib.suppress(OSError):
        pids += [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    total = 0
    for p in pids:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except OSError:
            pass
    return total / _TICK


async def _cheap(url: str, h: dict[str, str], n: int) -> None:
    async with httpx.AsyncClient(
        base_url=url, timeout=120, limits=httpx.Limits(max_connections=n)
    ) as c:
        await asyncio.gather(*(c.get(f"{b.API}/users/me", headers=h) for _ in range(n)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--before", required=True, help="checkout A (e.g. /work/main)")
    parser.add_argument("--after", default=".", help="checkout B (default: this one)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1, help="worker processes per server")
    parser.add_argument(
        "--after-path",
        default="",
        help="extra PYTHONPATH entries for the after server only (e.g. a --target folder "
        "with uvloop and httptools, to measure them before installing them)",
    )
    args = parser.parse_args()
    procs, dbs, servers = [], [], {}
    try:
        for name, repo in (("before", args.before), ("after", args.after)):
            repo = str(Path(repo).resolve())
            db = f"exotwin_cpu_{uuid.uuid4().hex[:8]}"
            dbs.append(db)
            with psycopg.connect(b.ADMIN_DSN, autocommit=True) as conn:
                conn.execute(f'CREATE DATABASE "{db}"')
            url_db = f"postgresql+psycopg://postgres@127.0.0.1:5432/{db}"
            path = repo + (f":{args.after_path}" if name == "after" and args.after_path else "")
            env = {**os.environ, "PYTHONPATH": path, "EXOTWIN_DATA_DIR": tempfile.mkdtemp()}
            exe = [sys.executable, "-m", "app.cli"]
            subprocess.run(
                [*exe, "users", "add", "loaduser", "--superuser", "--password-stdin",
                 "--database-url", url_db],
                input=b.PASSWORD + "\n", text=True, env=env, check=True, capture_output=True,
                cwd=repo,
            )  # fmt: skip
            port = b._port()
            proc = subprocess.Popen(
                [*exe, "serve", "--port", str(port), "--no-viewer", "--database-url", url_db,
                 "--log-level", "warning", "--workers", str(args.workers)],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=repo,
            )  # fmt: skip
            procs.append(proc)
            servers[name] = (f"http://127.0.0.1:{port}", proc.pid)
        ctx = {}
        for name, (url, spid) in servers.items():
            deadline = time.monotonic() + 180
            while True:
                try:
                    if httpx.get(f"{url}{b.API}/utils/health-check", timeout=2).is_success:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{name} server did not start")
                time.sleep(0.3)
            tok = httpx.post(
                f"{url}{b.API}/login",
                json={"username": "loaduser", "password": b.PASSWORD},
                timeout=60,
            ).json()
            h = {"Authorization": f"Bearer {tok['access_token']}"}
            pid = httpx.post(f"{url}{b.API}/patients/", json=b.PATIENT, headers=h, timeout=60)
            ctx[name] = (url, h, pid.json()["id"], spid)
            time.sleep(2.0 if args.workers > 1 else 0.0)  # every worker started
            asyncio.run(b._reads(url, h, ctx[name][2], 50))  # warm
        print(
            f"| round (load) | checkout ({args.workers} worker) | server CPU per read ms | "
            "per `GET /users/me` ms | 200 reads p50 ms | p95 ms |"
        )
        print("|---|---|---:|---:|---:|---:|")
        got: dict[str, list[tuple[float, ...]]] = {"before": [], "after": []}
        for r in range(args.rounds):
            for name in ("before", "after"):
                url, h, pid, spid = ctx[name]
                load = Path("/proc/loadavg").read_text().split()[0]
                c0 = _cpu_s(spid)
                _, times, _ = asyncio.run(b._reads(url, h, pid, 200))
                c1 = _cpu_s(spid)
                asyncio.run(_cheap(url, h, 200))
                c2 = _cpu_s(spid)
                row = (
                    (c1 - c0) * 5,
                    (c2 - c1) * 5,
                    1000 * statistics.median(times),
                    1000 * b._pct(times, 0.95),
                )
                got[name].append(row)
                print(f"| {r} ({load}) | {name} | {row[0]:.2f} | {row[1]:.2f} | "
                      f"{row[2]:.0f} | {row[3]:.0f} |")  # fmt: skip
        for name, values in got.items():
            med = [statistics.median(v[i] for v in values) for i in range(4)]
            print(
                f"| median | {name} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.0f} | {med[3]:.0f} |"
            )
    finally:
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        for db in dbs:
            with psycopg.connect(b.ADMIN_DSN, autocommit=True) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')


if __name__ == "__main__":
    main()
