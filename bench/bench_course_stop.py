"""Benchmark of what a live Stop (and a recorded replay) costs on the request path (issue 15).

A live session's Stop calls ``app.api.routes.mirror._record_live`` on the request's thread.
Before, that derived the measures and the identification there (0.8–2.8 s); now it stores
the record (``pending``) and the background job (``RecordJobs``) derives them. This script
makes real live recordings with the service's recorder (``LiveRecorder``, a 1 kHz crank
ramp of ``--seconds``), then calls ``_record_live`` on each as a Stop does, in a service
started in-process (``TestClient``: migrations, planner, jobs), and reports per call the
**wall time** and the **CPU time of the calling thread** (``time.thread_time``: the
background job's CPU is not counted — it is what the stop no longer waits for), and the
time until the measures are ready (the job, wall). A second table times what ``record=true`` adds to a
replay's request path (``_keep_bag`` + ``_record_replay`` on the same files as bags).

It runs unchanged on a tree without the background job (``PYTHONPATH=/work/main``), so
the two can be measured side by side, alternating, in the same minutes::

    PYTHONPATH=$PWD .venv/bin/python bench/bench_course_stop.py --seconds 10 --repeats 3
    PYTHONPATH=/work/main .venv/bin/python bench/bench_course_stop.py --seconds 10 --repeats 3

The table is Markdown; the load average is printed with it (the cores are shared).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

__all__ = ["main"]

PATIENT = {"code": "BENCH-STOP", "side": "right", "finger": "index", "hand_length_mm": 185}


def _recording(path: Path, seconds: float, rate: float = 1000.0):
    from app.live.recorder import LiveRecorder

    # one batch per message, as the bridge submits them; a queue that holds the whole
    # session (nothing dropped: the twin needs uniformly sampled data)
    n = round(seconds * rate)
    recorder = LiveRecorder(path, "/device/joint_states", 50_000_000, queue_batches=n + 1)
    now = time.time()
    for k in range(n):
        stamp = now + k / rate
        sec = int(stamp)
        header = SimpleNamespace(
            stamp=SimpleNamespace(sec=sec, nanosec=round((stamp - sec) * 1e9)), frame_id=""
        )
        recorder.submit(
            [
                SimpleNamespace(
                    header=header,
                    name=["crank"],
                    position=[0.1 + 0.5 * k / n],
                    velocity=[0.5 / seconds],
                    effort=[0.02],
                )
            ]
        )
    return recorder.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="recording length [s]")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    from fastapi.testclient import TestClient
    from sqlmodel import Session

    from app.api.routes.mirror import _record_live
    from app.core.config import Settings
    from app.main import create_app
    from app.session_records import SessionRecord, new_recording_path

    root = Path(tempfile.mkdtemp(prefix="bench-stop-"))
    app = create_app(Settings(data_dir=root, viewer_enabled=False))
    background = True
    rows = []
    replay_rows: list[tuple[float, float]] = []
    with TestClient(app) as client:
        from app.core.accounts import create_user
        from app.models import UserCreate

        with Session(app.state.engine) as db:
            create_user(
                db, UserCreate(username="bench", password="bench horse battery", is_superuser=True)
            )
        token = client.post(
            "/api/v1/login", json={"username": "bench", "password": "bench horse battery"}
        ).json()["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        patient = client.post("/api/v1/patients/", json=PATIENT, headers=headers).json()
        state = app.state
        background = hasattr(state, "record_jobs")
        user = SimpleNamespace(id=1, username="bench")
        for k in range(args.repeats + 1):  # the first call fits and tabulates (not counted)
            path = new_recording_path(root, patient["id"], f"live-{k}.mcap")
            summary = _recording(path, args.seconds)
            session = SimpleNamespace(
                id=k + 1,
                source=SimpleNamespace(recording=summary, device_topic="/device/joint_states"),
                patient_id=patient["id"],
                patient_version=patient["version"],
                started_at=time.time(),
            )
            w0, c0 = time.perf_counter(), time.thread_time()
            outcome = _record_live(state, user, None, session)
            wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
            assert outcome and outcome["recorded"], outcome
            sid = outcome["session_record_id"]
            if background:
                state.record_jobs.wait(sid, timeout=300)
            ready = time.perf_counter() - w0
            with Session(state.engine) as db:
                row = db.get(SessionRecord, sid)
                ok = getattr(row, "measures_state", "ready") == "ready" and "rom" in row.measures
            if k:
                rows.append((wall, cpu, ready, ok))
            if background and k:  # the same file as a recorded replay's bag (record=true)
                from datetime import UTC, datetime, timedelta

                from app.api.routes.mirror import _keep_bag, _record_replay
                from app.session_records import store_get

                who = store_get(state.engine, patient["id"])
                begun = datetime.now(UTC)
                w0, c0 = time.perf_counter(), time.thread_time()
                kept = _keep_bag(state, who, summary.path, f"bag-{k}.mcap")
                out = _record_replay(
                    state, user, who, kept, None, begun,
                    begun + timedelta(seconds=args.seconds), args.seconds, "bench",
                )  # fmt: skip
                replay_rows.append((time.perf_counter() - w0, time.thread_time() - c0))
                state.record_jobs.wait(out["session_record_id"], timeout=300)
    load = os.getloadavg()
    tree = "background job" if background else "synchronous (no background job)"
    print(f"\n### Live Stop, {args.seconds:g} s recording at 1 kHz — {tree}\n")
    print(f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; {len(rows)} stops\n")
    print("| | median | min | max |")
    print("|---|---|---|---|")
    for label, idx in (
        ("stop's record path, wall [ms]", 0),
        ("stop's record path, thread CPU [ms]", 1),
        ("until the measures are ready, wall [ms]", 2),
    ):
        values = [r[idx] * 1e3 for r in rows]
        print(
            f"| {label} | {statistics.median(values):.1f} | {min(values):.1f} | {max(values):.1f} |"
        )
    print(f"\nmeasures ready in every record: {all(r[3] for r in rows)}")
    if replay_rows:
        print(
            f"\n### `record=true` on a replay: added to the request path ({args.seconds:g} s bag)\n"
        )
        print("| | median | min | max |")
        print("|---|---|---|---|")
        for label, idx in (("wall [ms]", 0), ("thread CPU [ms]", 1)):
            values = [r[idx] * 1e3 for r in replay_rows]
            print(
                f"| keep the bag + store the pending record, {label} | "
                f"{statistics.median(values):.1f} | {min(values):.1f} | {max(values):.1f} |"
            )


if __name__ == "__main__":
    main()
