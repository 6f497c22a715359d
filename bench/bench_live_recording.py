"""Benchmark of a live session's own recording (app/live/recorder.py): added CPU per message.

Runs the service in-process (``TestClient``) with the ROS live source on a stand-in device
publishing a crank ramp at ``--rate`` (default 1 kHz) for ``--seconds``, alternately with
``EXOTWIN_LIVE_RECORDING`` on and off (``--rounds`` pairs, side by side in one run), and
reads the per-thread CPU clocks (Linux ``pthread_getcpuclockid``) of

- the bridge's device thread (``exotwin-device``: the mirror's per-message path, where the
  recorder's hook — one list append per accepted message, one ``submit`` per batch — runs);
- the recorder's writer thread (``exotwin-recorder``: packing and writing MCAP chunks);

per device message taken. The added CPU per message is (device thread, recording on − off)
+ writer thread; the mirror's budget is 0.1 ms per message at 1 kHz. A second table times
the hook and the writer alone on synthetic raw messages (no ROS, one thread each).

Usage::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST PYTHONPATH=$PWD .venv/bin/python \\
        bench/bench_live_recording.py [--seconds 3] [--rate 1000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]

PATIENT = {"code": "BENCH-REC", "side": "right", "finger": "index", "hand_length_mm": 185}


def _thread_cpu(name: str) -> float | None:
    for thread in threading.enumerate():
        if thread.name == name and thread.ident is not None:
            return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
    return None


def _session(root: Path, recording: bool, seconds: float, rate: float) -> dict[str, Any]:
    import rclpy
    from fastapi.testclient import TestClient
    from rclpy.context import Context
    from rclpy.node import Node
    from sqlmodel import Session

    from app.core.accounts import create_user
    from app.core.config import Settings
    from app.live.replay import JointStateRecord
    from app.live.ros_bridge import DevicePlayer
    from app.main import create_app
    from app.models import UserCreate

    data = Path(tempfile.mkdtemp(dir=root))
    app = create_app(Settings(data_dir=data, viewer_enabled=False, live_recording=recording))
    topic = f"/benchrec_{os.getpid()}_{data.name}/joint_states"
    with TestClient(app) as client:
        with Session(app.state.engine) as db:
            create_user(
                db, UserCreate(username="bench", password="bench-pass-123", is_superuser=True)
            )
        token = client.post(
            "/api/v1/login", json={"username": "bench", "password": "bench-pass-123"}
        ).json()["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        patient = client.post("/api/v1/patients/", json=PATIENT, headers=headers)
        assert patient.status_code == 201, patient.text
        r = client.post(
            "/api/v1/mirror/live/ros",
            json={"patient_id": patient.json()["id"], "device_topic": topic},
            headers=headers,
        )
        assert r.status_code == 201, r.text
        context = Context()
        rclpy.init(context=context)
        node = Node("bench_rec_device", context=context)
        try:
            player = DevicePlayer(node, topic)
            assert player.wait_for_subscribers(1, timeout=15.0)
            n = round(seconds * rate)
            now = time.time() + 0.05
            records = [
                JointStateRecord.crank(now + k / rate, 0.1 + 0.5 * k / n, 0.5 / seconds, 0.02)
                for k in range(n)
            ]
            device0 = _thread_cpu("exotwin-device")
            writer0 = _thread_cpu("exotwin-recorder")
            player.play(records)
            time.sleep(0.3)
            device1 = _thread_cpu("exotwin-device")
            writer1 = _thread_cpu("exotwin-recorder")
        finally:
            node.destroy_node()
            rclpy.shutdown(context=context)
        live = client.get("/api/v1/mirror/live", headers=headers).json()["session"]
        messages = live["source"]["bridge"]["messages"]
        t0 = time.perf_counter()
        stopped = client.post("/api/v1/mirror/live/stop", headers=headers).json()["session"]
        stop_s = time.perf_counter() - t0
    rec = (stopped.get("record") or {}).get("recording") or {}
    return {
        "recording": recording,
        "messages": messages,
        "accepted": live["counters"]["accepted"],
        "device_us": (device1 - device0) / messages * 1e6,
        "writer_us": (writer1 - writer0) / messages * 1e6 if writer0 is not None else 0.0,
        "dropped": rec.get("dropped", 0),
        "written": rec.get("messages", 0),
        "stop_s": stop_s,
    }


def _synthetic(n: int = 100_000, batch: int = 1) -> dict[str, float]:
    from app.live.recorder import LiveRecorder
    from app.live.replay import _TYPESTORE, JOINT_STATE_TYPE, JointStateRecord

    js = _TYPESTORE.types[JOINT_STATE_TYPE]
    header = _TYPESTORE.types["std_msgs/msg/Header"]
    stamp = _TYPESTORE.types["builtin_interfaces/msg/Time"]
    import numpy as np

    raws = []
    for k in range(n):
        rec = JointStateRecord.crank(1.7e9 + k * 1e-3, 0.1 + 1e-6 * k, 0.3, 0.02)
        raws.append(
            bytes(
                _TYPESTORE.serialize_cdr(
                    js(
                        header=header(
                            stamp=stamp(sec=rec.stamp_sec, nanosec=rec.stamp_nanosec),
                            frame_id="",
                        ),
                        name=["crank"],
                        position=np.array(rec.positions),
                        velocity=np.array(rec.velocities),
                        effort=np.array(rec.efforts),
                    ),
                    JOINT_STATE_TYPE,
                )
            )
        )
    with tempfile.TemporaryDirectory() as tmp:
        recorder = LiveRecorder(Path(tmp) / "s.mcap", "/d", 10**9, queue_batches=n, start=False)
        t0 = time.thread_time()
        pending: list[bytes] = []
        for k, raw in enumerate(raws):  # the hook: append per message, submit per batch
            pending.append(raw)
            if (k + 1) % batch == 0:
                recorder.submit(pending)
                pending = []
        if pending:
            recorder.submit(pending)
        hook = time.thread_time() - t0
        recorder.start()
        while recorder.status()["queued_batches"]:
            time.sleep(0.01)
        writer = time.clock_gettime(time.pthread_getcpuclockid(recorder._thread.ident))
        summary = recorder.close()
        assert summary.messages == n and summary.dropped == 0
        return {
            "batch": batch,
            "hook_us": hook / n * 1e6,
            "writer_us": writer / n * 1e6,
            "bytes_per_msg": summary.bytes / n,
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"load average at start: {os.getloadavg()}")
    print("\nhook + writer alone (synthetic raw JointState, 100 000 messages):")
    print("| batch | hook µs/msg | writer µs/msg | bytes/msg |")
    print("|---:|---:|---:|---:|")
    for batch in (1, 10):
        row = _synthetic(batch=batch)
        print(
            f"| {row['batch']} | {row['hook_us']:.3f} | {row['writer_us']:.3f} | "
            f"{row['bytes_per_msg']:.1f} |"
        )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for recording in (False, True):
                rows.append(_session(Path(tmp), recording, args.seconds, args.rate))
    print(f"\nlive sessions, {args.rate:g} Hz × {args.seconds:g} s, alternating:")
    print(
        "| recording | messages | device thread µs/msg | writer µs/msg | written | dropped |"
        " stop s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(
            f"| {'on' if row['recording'] else 'off'} | {row['messages']} | "
            f"{row['device_us']:.1f} | {row['writer_us']:.2f} | {row['written']} | "
            f"{row['dropped']} | {row['stop_s']:.2f} |"
        )
    on = [r for r in rows if r["recording"]]
    off = [r for r in rows if not r["recording"]]
    d_on = statistics.median(r["device_us"] for r in on)
    d_off = statistics.median(r["device_us"] for r in off)
    w = statistics.median(r["writer_us"] for r in on)
    print(
        f"\nmedian device thread: on {d_on:.1f} µs/msg, off {d_off:.1f} µs/msg "
        f"(ratio {d_on / d_off:.3f}); writer {w:.2f} µs/msg; "
        f"added ≈ {d_on - d_off + w:.1f} µs/msg (budget of the whole path 100 µs)"
    )
    print(f"load average at end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
