"""A live (ROS) session leaves its own record (issue 15 follow-up): real rclpy, a device
emulator at 1 kHz, the service's bridge recording the accepted messages, the record on stop
(stored at once, its measures derived in the background).
"""

from __future__ import annotations

import os
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import _service_support as support
import pytest
from fastapi.testclient import TestClient
from test_api_mirror import API, patient_plan_sim

from app.live.replay import JointStateRecord, read_joint_states
from app.main import create_app

pytestmark = pytest.mark.ros

client, auth, settings = support.client, support.auth, support.settings


def play_device(
    topic: str, seconds: float, rate: float = 1000.0, wait_s: float = 4.0
) -> tuple[list[JointStateRecord], dict[str, Any]]:
    """A device emulator publishing a crank ramp with a commanded torque (blocking).

    Returns:
        The messages sent, and the ``recording`` of the bridge's last ``mirror_status``
        (the ROS topic) that saw the recorder done with them (``{}``: none did).
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from app.live.ros_bridge import DevicePlayer, MirrorListener, Spinner

    context = Context()
    rclpy.init(context=context)
    node = Node(f"liverec_device_{os.getpid()}", context=context)
    listener = MirrorListener(node)
    spinner = Spinner(node)
    status: dict[str, Any] = {}
    try:
        player = DevicePlayer(node, topic)
        assert player.wait_for_subscribers(1, timeout=15.0)
        n = round(seconds * rate)
        now = time.time()
        records = [
            JointStateRecord.crank(now + k / rate, 0.1 + 0.5 * k / n, 0.5 / seconds, 0.02)
            for k in range(n)
        ]
        player.play(records)
        deadline = time.monotonic() + wait_s  # mirror_status is published at 1 Hz
        while time.monotonic() < deadline and not status:
            for entry in reversed(listener.statuses):
                rec = entry.get("recording") or {}
                if rec.get("capped") or rec.get("messages", 0) + rec.get("dropped", 0) >= n - 50:
                    status = rec
                    break
            time.sleep(0.05)
        time.sleep(0.2)  # the last messages reach the bridge
    finally:
        spinner.stop()
        node.destroy_node()
        rclpy.shutdown(context=context)
    return records, status


def start(client: TestClient, auth: dict, patient: dict, sim: dict | None, topic: str) -> None:
    body: dict[str, Any] = {"patient_id": patient["id"], "device_topic": topic}
    if sim is not None:
        body["simulation_id"] = sim["id"]
    r = client.post(f"{API}/mirror/live/ros", json=body, headers=auth)
    assert r.status_code == 201, r.text


def test_a_live_session_records_itself_like_an_upload(client, auth, settings):
    patient, sim = patient_plan_sim(client, auth)
    topic = f"/liverec_{os.getpid()}/joint_states"
    start(client, auth, patient, sim, topic)
    played, status = play_device(topic, 2.5)
    assert status["capped"] is False and status["dropped"] == 0, status  # mirror_status
    live = client.get(f"{API}/mirror/live", headers=auth).json()["session"]
    accepted = live["counters"]["accepted"]
    assert accepted >= 0.95 * len(played), accepted
    recording = live["source"]["recording"]  # what mirror_status carries
    assert recording["capped"] is False and recording["dropped"] == 0
    r = client.post(f"{API}/mirror/live/stop", headers=auth)
    assert r.status_code == 200 and r.json()["stopped"] is True
    outcome = r.json()["session"]["record"]
    assert outcome["recorded"] is True, outcome
    assert outcome["recording"]["messages"] == accepted
    # the stop answers at once; the measures follow in the background
    sid = outcome["session_record_id"]
    assert outcome["measures_state"] == "pending"
    assert outcome["message"] == f"record #{sid}: measures pending"
    assert client.app.state.record_jobs.wait(sid, timeout=120) == "ready"
    row = client.get(f"{API}/sessions/{sid}", headers=auth).json()
    assert row["kind"] == "live" and row["username"] == support.ADMIN
    assert row["patient_version"] == patient["version"] and row["plan_id"] == sim["plan_id"]
    assert row["measures"]["recording"]["messages"] == accepted
    assert row["measures"]["samples"] == accepted
    assert row["measures"]["planned_error"] is not None  # the plan of the overlay
    span = (
        datetime.fromisoformat(row["ended_at"]) - datetime.fromisoformat(row["started_at"])
    ).total_seconds()
    assert abs(span - (played[-1].stamp - played[0].stamp)) < 0.1
    assert row["recording_name"].endswith(".mcap")
    assert (settings.data_dir / "recordings" / patient["id"]).is_dir()

    # its file replays: the accepted messages, raw, with the commanded torque
    raw = client.get(f"{API}/sessions/{sid}/recording", headers=auth).content
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "s.mcap").write_bytes(raw)
        found, records = read_joint_states(Path(tmp) / "s.mcap")
    assert found == topic and len(records) == accepted
    by_stamp = {(p.stamp_sec, p.stamp_nanosec): p for p in played}
    for rec in records[:: max(1, len(records) // 20)]:
        sent = by_stamp[(rec.stamp_sec, rec.stamp_nanosec)]
        assert rec.positions == sent.positions and rec.efforts == sent.efforts

    # the upload path on the same file gives the same measures and identification
    up = client.post(
        f"{API}/patients/{patient['id']}/sessions",
        files={"file": ("same.mcap", raw, "application/octet-stream")},
        data={"plan_id": str(sim["plan_id"]), "patient_version": str(patient["version"])},
        headers=auth,
    )
    assert up.status_code == 201, up.text
    uploaded = up.json()
    assert uploaded["recording_sha256"] == row["recording_sha256"]
    live_measures = {k: v for k, v in row["measures"].items() if k != "recording"}
    assert uploaded["measures"] == live_measures
    assert uploaded["identification"] == row["identification"]
    assert uploaded["identification_error"] == row["identification_error"]

    # and the course view lists it
    view = client.get(f"{API}/patients/{patient['id']}/course", headers=auth).json()
    assert [s["id"] for s in view["sessions"]] == [sid, uploaded["id"]]


def test_the_size_cap_stops_the_recording_and_live_recording_can_be_off(tmp_path):
    topic = f"/liverec_cap_{os.getpid()}/joint_states"
    # ≈ 2–3 s of this device at 1 kHz (zstd chunks, ≈ 30 bytes per message with its index):
    # capped within the 4.5 s played, yet ≥ 2 s — a recording the twin can use
    cap = 75_000
    app = create_app(support.make_settings(tmp_path, recording_max_bytes=cap))
    with TestClient(app) as c:
        support.add_users(app)
        headers = support.login_headers(c)
        patient, _ = patient_plan_sim(c, headers)
        start(c, headers, patient, None, topic)
        _, status = play_device(topic, 4.5)
        assert status["capped"] is True and status["max_bytes"] == cap, status  # mirror_status
        recording = c.get(f"{API}/mirror/live", headers=headers).json()["session"]["source"][
            "recording"
        ]
        assert recording["capped"] is True and recording["not_recorded"] > 0
        outcome = c.post(f"{API}/mirror/live/stop", headers=headers).json()["session"]["record"]
        assert outcome["recorded"] is True, outcome
        assert app.state.record_jobs.wait(outcome["session_record_id"], timeout=120) == "ready"
        row = c.get(f"{API}/sessions/{outcome['session_record_id']}", headers=headers).json()
        assert row["plan_id"] is None and row["recording_bytes"] <= cap
        assert row["measures"]["recording"]["capped"] is True
        assert "EXOTWIN_RECORDING_MAX_BYTES" in row["notes"]
    app = create_app(support.make_settings(tmp_path / "off", live_recording=False))
    with TestClient(app) as c:
        support.add_users(app)
        headers = support.login_headers(c)
        patient, _ = patient_plan_sim(c, headers)
        start(c, headers, patient, None, topic)
        _, status = play_device(topic, 0.5, wait_s=1.5)
        assert status == {}  # no recording in mirror_status
        live = c.get(f"{API}/mirror/live", headers=headers).json()["session"]
        assert live["counters"]["accepted"] > 0 and "recording" not in live["source"]
        stopped = c.post(f"{API}/mirror/live/stop", headers=headers).json()["session"]
        assert stopped["record"] is None
        assert c.get(f"{API}/patients/{patient['id']}/sessions", headers=headers).json() == []
        assert not (tmp_path / "off" / "recordings").exists()
