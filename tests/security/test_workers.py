"""Two real worker processes on PostgreSQL (``exotwin serve --workers 2``): a SIGKILL of
one worker in the middle of a burst of writes loses no acknowledged write — every 2xx
answer's patient, version and plan is in the database with its audit entry — and the
service goes on answering (uvicorn starts a new worker)."""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import psycopg
from _service_support import PASSWORD, PATIENT, PLAN, ServedWorkers, pg_database

API = "/api/v1"


def _dsn(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://")


def test_sigkill_of_one_worker_loses_no_acknowledged_write(tmp_path):
    with pg_database("exotwin_kill") as url, ServedWorkers(url, tmp_path, workers=2) as served:
        token = httpx.post(
            f"{served.url}{API}/login", json={"username": "alice", "password": PASSWORD}
        ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        victim = served.worker_pids()[0]
        acked_patients: list[tuple[str, int]] = []
        acked_plans: list[int] = []
        failures: list[str] = []
        lock = threading.Lock()
        killed = threading.Event()

        def writer(i: int) -> None:
            with httpx.Client(base_url=served.url, headers=h, timeout=60) as c:
                for j in range(6):
                    try:
                        if j % 2 == 0:
                            r = c.post(f"{API}/patients/", json={**PATIENT, "code": f"K{i}-{j}"})
                            if r.status_code == 201:
                                body = r.json()
                                with lock:
                                    acked_patients.append((body["id"], 1))
                                r = c.patch(
                                    f"{API}/patients/{body['id']}",
                                    json={"version": 1, "changes": {"hand_length_mm": 190}},
                                )
                                if r.status_code == 200:
                                    with lock:
                                        acked_patients.append((body["id"], 2))
                        else:
                            r = c.post(f"{API}/plans/", json={**PLAN, "name": f"k{i}-{j}"})
                            if r.status_code == 201:
                                with lock:
                                    acked_plans.append(r.json()["id"])
                        if r.status_code >= 500:
                            with lock:
                                failures.append(f"{r.status_code} {r.text[:200]}")
                    except httpx.TransportError:
                        pass  # in flight on the killed worker: never acknowledged

        def killer() -> None:
            while len(acked_patients) + len(acked_plans) < 25:
                time.sleep(0.01)
            os.kill(victim, signal.SIGKILL)
            killed.set()

        k = threading.Thread(target=killer)
        k.start()
        with ThreadPoolExecutor(16) as pool:
            list(pool.map(writer, range(16)))
        k.join(timeout=60)
        assert killed.is_set(), "the burst ended before the kill"
        assert not failures, failures[:5]
        assert len(acked_patients) + len(acked_plans) > 40

        with psycopg.connect(_dsn(url)) as conn:
            versions = set(conn.execute("SELECT patient_id, version FROM patient_version"))
            plans = {r[0] for r in conn.execute("SELECT id FROM plan")}
            audited = {
                (r[0], r[1]) for r in conn.execute("SELECT action, patient_id FROM audit_log")
            }
            plan_details = {
                r[0]
                for r in conn.execute("SELECT detail FROM audit_log WHERE action = 'plan.create'")
            }
        lost = [pv for pv in acked_patients if pv not in versions]
        assert not lost, f"{len(lost)} acknowledged patient writes lost: {lost[:5]}"
        assert not set(acked_plans) - plans
        for pid, version in acked_patients:
            action = "patient.create" if version == 1 else "patient.update"
            assert (action, pid) in audited, (action, pid)
        assert {f"plan {p} v1" for p in acked_plans} <= plan_details

        # the service still answers (a new worker replaced the killed one)
        deadline = time.monotonic() + 120
        while len(served.worker_pids()) < 2 or victim in served.worker_pids():
            assert time.monotonic() < deadline, "no worker replaced the killed one"
            time.sleep(0.3)
        for _ in range(10):
            r = httpx.get(f"{served.url}{API}/patients/", headers=h, timeout=60)
            assert r.status_code == 200


def _ramp_bag(tmp_path, seconds: float) -> bytes:
    """A rosbag2 MCAP of a device crank ramp 0.1 → 0.7 rad at 200 Hz."""
    import math

    from app.live.replay import JointStateRecord, write_joint_states

    start, rate = 1_700_000_000 * 10**9, 200.0
    n = round(seconds * rate)
    records = []
    for k in range(n):
        t = start + k * round(1e9 / rate)
        records.append(
            JointStateRecord(
                stamp_sec=t // 10**9,
                stamp_nanosec=t % 10**9,
                names=("crank",),
                positions=(0.1 + 0.6 * k / n,),
                velocities=(0.6 / seconds,),
                efforts=(0.02 + 0.005 * math.sin(k / 16.0),),
                log_time=t,
            )
        )
    bag = write_joint_states(tmp_path / "bag", records)
    return next(bag.glob("*.mcap")).read_bytes()


class _Feed(threading.Thread):
    """One SSE connection (its own TCP connection): which worker serves it, its events."""

    def __init__(self, url: str, headers: dict[str, str]) -> None:
        super().__init__(daemon=True)
        self.client = httpx.Client(base_url=url, headers=headers, timeout=60)
        self.stream = self.client.stream("GET", f"{API}/mirror/live/stream?rate_hz=20&max_s=120")
        self.response = self.stream.__enter__()
        assert self.response.status_code == 200
        self.worker = int(self.response.headers["x-exotwin-worker"])
        self.events: list[tuple[str, dict]] = []
        self.done = threading.Event()

    def run(self) -> None:
        import json

        name = None
        try:
            for line in self.response.iter_lines():
                if self.done.is_set():
                    break
                if line.startswith("event:"):
                    name = line[6:].strip()
                elif line.startswith("data:"):
                    self.events.append((name, json.loads(line[5:])))
        except httpx.HTTPError:
            pass

    def close(self) -> None:
        self.done.set()
        self.client.close()

    def states(self, session_id: int) -> list[dict]:
        return [d for n, d in list(self.events) if n == "state" and d["session"] == session_id]


def test_live_feed_reaches_streams_on_both_workers(tmp_path):
    """A replay started on one of two workers is fed to a browser stream on either worker
    (PostgreSQL LISTEN/NOTIFY); the live slot is owned in the database: a second start is
    409 whichever worker answers, a stop on either worker stops it, and then a new session
    may start."""
    with pg_database("exotwin_live") as url, ServedWorkers(url, tmp_path, workers=2) as served:
        token = httpx.post(
            f"{served.url}{API}/login", json={"username": "alice", "password": PASSWORD}
        ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        patient = httpx.post(f"{served.url}{API}/patients/", json=PATIENT, headers=h).json()
        feeds: dict[int, _Feed] = {}
        spare: list[_Feed] = []
        for _ in range(60):  # new connections until both workers serve one
            feed = _Feed(served.url, h)
            if feed.worker in feeds:
                spare.append(feed)
            else:
                feeds[feed.worker] = feed
            if len(feeds) == 2:
                break
        for feed in spare:
            feed.close()
        assert len(feeds) == 2, "the kernel never gave a connection to the second worker"
        assert set(feeds) <= set(served.worker_pids())
        for feed in feeds.values():
            feed.start()
        bag = _ramp_bag(tmp_path, 30.0)

        def post(path: str, **kw):
            with httpx.Client(base_url=served.url, headers=h, timeout=120) as c:
                return c.post(f"{API}{path}", **kw)

        r = post(
            "/mirror/live/replay",
            data={"patient_id": patient["id"]},
            files={"file": ("s.mcap", bag, "application/octet-stream")},
        )
        assert r.status_code == 201, r.text
        session_id = r.json()["id"]
        deadline = time.monotonic() + 90
        while any(len(f.states(session_id)) < 15 for f in feeds.values()):
            assert time.monotonic() < deadline, {
                w: len(f.states(session_id)) for w, f in feeds.items()
            }
            time.sleep(0.2)
        for feed in feeds.values():
            angles = [s["crank_angle_deg"] for s in feed.states(session_id)]
            assert angles == sorted(angles) and angles[-1] > angles[0]  # the ramp, in order
            sessions = [d for n, d in feed.events if n == "session" and d.get("session")]
            assert sessions and sessions[-1]["session"]["id"] == session_id
        # one slot for the whole server: a second start is refused on every worker
        for _ in range(6):
            again = post(
                "/mirror/live/replay",
                data={"patient_id": patient["id"]},
                files={"file": ("s.mcap", bag, "application/octet-stream")},
            )
            assert again.status_code == 409, again.text
        stopped = post("/mirror/live/stop")
        assert stopped.status_code == 200 and stopped.json()["stopped"], stopped.text
        with psycopg.connect(_dsn(url)) as conn:
            owner = conn.execute("SELECT owner FROM live_owner WHERE slot = 1").fetchone()[0]
        assert owner is None
        r = post(
            "/mirror/live/replay",
            data={"patient_id": patient["id"]},
            files={"file": ("s.mcap", bag, "application/octet-stream")},
        )
        assert r.status_code == 201, r.text
        assert r.json()["id"] > session_id
        assert post("/mirror/live/stop").json()["stopped"]
        for feed in feeds.values():
            feed.close()
