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
