"""Live mirroring in the app (api/routes/mirror.py, app/live/sessions.py), real app + SQLite.

A recorded session is written here as a rosbag2 MCAP with ``rosbags``, uploaded, and replayed
*as live* through the mirror; the server-sent-events feed is read with the TestClient. The
ROS variant runs the real bridge (rclpy) against a stand-in device on this machine.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(10 + (os.getpid() + 37) % 90))

import _service_support as support
import numpy as np
import pytest
from _service_support import PATIENT, PLAN
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from app.api.routes.mirror import MAX_BAG_BYTES
from app.live.replay import JointStateRecord, session_from_trajectory, write_joint_states
from app.planning import fit_patient
from patients import store

client, auth, settings = support.client, support.auth, support.settings

API = "/api/v1"
START_NS = 1_700_000_000 * 10**9


def ramp(
    seconds: float = 2.5, rate: float = 1000.0, joint: str = "crank"
) -> list[JointStateRecord]:
    """A device crank ramp 0.1 → 0.7 rad at ``rate`` Hz with a small varying torque."""
    n = round(seconds * rate)
    period = round(1e9 / rate)
    out = []
    for k in range(n):
        t = START_NS + k * period
        out.append(
            JointStateRecord(
                stamp_sec=t // 10**9,
                stamp_nanosec=t % 10**9,
                names=(joint,),
                positions=(0.1 + 0.6 * k / n,),
                velocities=(0.6 / seconds,),
                efforts=(0.02 + 0.005 * math.sin(k / 80.0),),
                log_time=t,
            )
        )
    return out


def mcap_bytes(tmp: Path, records: list[JointStateRecord], name: str = "bag") -> bytes:
    bag = write_joint_states(tmp / name, records)
    return next(bag.glob("*.mcap")).read_bytes()


def patient_plan_sim(client, auth) -> tuple[dict, dict]:
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=PLAN, headers=auth).json()
    sim = client.post(
        f"{API}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.002},
        headers=auth,
    )
    assert sim.status_code == 201, sim.text
    return patient, sim.json()


def read_events(response, seconds: float, stop_after: int | None = None) -> list[tuple]:
    """``(event, data, arrival perf_counter)`` from an SSE response for ``seconds``."""
    events, name = [], None
    t_end = time.perf_counter() + seconds
    for line in response.iter_lines():
        if line.startswith("event:"):
            name = line[6:].strip()
        elif line.startswith("data:"):
            events.append((name, json.loads(line[5:]), time.perf_counter()))
            if stop_after is not None and sum(e[0] == "state" for e in events) >= stop_after:
                break
        if time.perf_counter() > t_end:
            break
    return events


def replay_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "exotwin-live-replay" and t.is_alive()]


def upload_dirs() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob("exotwin-bag-*")}


def q_from_joints(mech: Any, joints_deg: dict[str, float]) -> np.ndarray:
    """Pinocchio configuration from the feed's joint angles (revolute: q = angle)."""
    model = mech.model
    q = np.array(mech.close(0.3), dtype=float)
    for name, deg in joints_deg.items():
        joint = model.joints[model.getJointId(name)]
        rad = math.radians(deg)
        if joint.nq == 1:
            q[joint.idx_q] = rad
        else:
            q[joint.idx_q : joint.idx_q + 2] = (math.cos(rad), math.sin(rad))
    return q


def test_every_mirror_endpoint_needs_sign_in(client, tmp_path):
    data = mcap_bytes(tmp_path, ramp(0.1))
    files = {"file": ("s.mcap", data)}
    assert client.get(f"{API}/mirror/live").status_code == 401
    assert client.get(f"{API}/mirror/live/stream").status_code == 401
    assert client.post(f"{API}/mirror/live/stop").status_code == 401
    r = client.post(f"{API}/mirror/live/replay", data={"patient_id": "x"}, files=files)
    assert r.status_code == 401
    assert client.post(f"{API}/mirror/live/ros", json={"patient_id": "x"}).status_code == 401
    r = client.post(f"{API}/mirror/replay", data={"patient_id": "x"}, files=files)
    assert r.status_code == 401
    bad = {"Authorization": "Bearer not-a-token"}
    assert client.get(f"{API}/mirror/live/stream", headers=bad).status_code == 401
    assert replay_threads() == []


def test_replay_as_live_streams_closed_states_at_display_rate(client, auth, tmp_path):
    patient, sim = patient_plan_sim(client, auth)
    records = ramp(2.5)
    by_stamp = {r.stamp_sec * 10**9 + r.stamp_nanosec: r for r in records}
    r = client.post(
        f"{API}/mirror/live/replay",
        data={"patient_id": patient["id"], "simulation_id": str(sim["id"])},
        files={"file": ("session.mcap", mcap_bytes(tmp_path, records))},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    info = r.json()
    assert info["kind"] == "replay" and info["running"] and info["simulation_id"] == sim["id"]
    assert info["human_joints"] == ["mcp", "pip", "dip"]
    # one live source per server
    again = client.post(
        f"{API}/mirror/live/replay",
        data={"patient_id": patient["id"]},
        files={"file": ("session.mcap", mcap_bytes(tmp_path, records, "bag2"))},
        headers=auth,
    )
    assert again.status_code == 409 and "running" in again.json()["detail"]

    with client.stream("GET", f"{API}/mirror/live/stream", headers=auth) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        events = read_events(response, seconds=1.6)
    session_events = [d for e, d, _ in events if e == "session"]
    assert len(session_events) == 1  # the overlay is sent once
    overlay = session_events[0]["overlay"]
    series = sim["result"]["series"]
    assert overlay["simulation_id"] == sim["id"]
    assert overlay["time_s"] == series["time_s"]
    assert overlay["crank_angle_deg"] == series["crank_angle_deg"]
    assert overlay["joint_angles_deg"].keys() == {"mcp", "pip", "dip"}

    states = [(d, at) for e, d, at in events if e == "state"]
    span = states[-1][1] - states[0][1]
    assert span >= 1.0, span  # (the feed rate is a number: bench/bench_rates.py)
    # decimated, never queued: fewer states than the device sent, each one newer
    seqs = [d["seq"] for d, _ in states]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[-1] - seqs[0] > 2 * len(states)  # 1 kHz device, ~50 Hz feed
    times = [d["t_s"] for d, _ in states]
    assert all(b > a for a, b in itertools.pairwise(times))
    assert states[-1][0]["t_s"] - states[0][0]["t_s"] >= 0.9  # real time: ~1 s of device time

    mech = fit_patient(store.get_patient(client.app.state.engine, patient["id"])).mechanism
    for d, _ in states:
        rec = by_stamp[round(d["stamp_s"] * 1e9 / 1e3) * 1000]  # stamps are whole µs here
        assert d["crank_angle_deg"] == pytest.approx(math.degrees(rec.positions[0]), abs=1e-9)
        assert set(d["joints_deg"]) == set(info["joints"])
        q = q_from_joints(mech, d["joints_deg"])
        assert mech.closure_residual(q) <= 1e-9
        assert d["closure_residual_m"] <= 1e-9
        assert d["cuff_force_n"].keys() == {"proximal", "middle", "distal"}
        assert d["age_ms"] >= 0.0
    status = [d for e, d, _ in events if e == "status"][-1]["session"]
    assert status["counters"]["rejected_total"] == 0
    assert status["counters"]["accepted"] >= seqs[-1] - 100

    r = client.post(f"{API}/mirror/live/stop", headers=auth)
    assert r.status_code == 200 and r.json()["stopped"] is True
    assert r.json()["session"]["running"] is False
    assert client.get(f"{API}/mirror/live", headers=auth).json()["session"] is None
    assert replay_threads() == []
    assert client.post(f"{API}/mirror/live/stop", headers=auth).json()["stopped"] is False


def _post_replay(client, auth, data: dict, content: bytes):
    return client.post(
        f"{API}/mirror/live/replay",
        data=data,
        files={"file": ("session.mcap", content)},
        headers=auth,
    )


def _string_only_bag(tmp: Path) -> bytes:
    store_ = get_typestore(Stores.ROS2_JAZZY)
    String = store_.types["std_msgs/msg/String"]
    with Writer(tmp / "strings", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store_)
        writer.write(conn, START_NS, store_.serialize_cdr(String(data="hi"), conn.msgtype))
    return next((tmp / "strings").glob("*.mcap")).read_bytes()


def test_bad_uploads_are_refused_and_nothing_is_left_running(client, auth, tmp_path):
    patient, sim = patient_plan_sim(client, auth)
    other = client.post(f"{API}/patients/", json={**PATIENT, "code": "P999"}, headers=auth).json()
    good = mcap_bytes(tmp_path, ramp(0.2))
    before = upload_dirs()

    def refused(data: dict, content: bytes, field: str, status: int = 422) -> str:
        r = _post_replay(client, auth, data, content)
        assert r.status_code == status, r.text
        detail = r.json()["detail"]
        if status == 422:
            assert any(e["loc"][-1] == field for e in detail), detail
            return " ".join(e["msg"] for e in detail)
        return str(detail)

    pid = {"patient_id": patient["id"]}
    assert "MCAP" in refused(pid, b"time_s,crank\n0,0\n", "file")
    assert "larger than" in refused(pid, b"\x89MCAP0\r\n" + b"\0" * MAX_BAG_BYTES, "file")
    corrupt = refused(pid, b"\x89MCAP0\r\n" + b"garbage" * 10, "file")
    assert "cannot" in corrupt and "uploaded file" in corrupt and "/tmp" not in corrupt
    assert "0 JointState topics" in refused(pid, _string_only_bag(tmp_path), "file")
    # damaged and empty recordings: the same words as `exotwin replay`, 422 on `file`
    from test_replay import _DAMAGE_WORDS, damaged_bags

    for name, path in damaged_bags(ramp(0.4), tmp_path / "damaged").items():
        if name == "zero_bytes":
            continue  # not even the MCAP magic: refused as "not an MCAP file" above
        content = path.read_bytes() if path.is_file() else next(path.glob("*.mcap")).read_bytes()
        words = refused(pid, content, "file")
        assert all(w in words for w in _DAMAGE_WORDS[name][:2]), (name, words)
        assert "/tmp" not in words and "Traceback" not in words
    assert "/nope" in refused({**pid, "topic": "/nope"}, good, "topic")
    refused({**pid, "speed": "0"}, good, "speed")
    refused({**pid, "speed": "11"}, good, "speed")
    refused({"patient_id": ""}, good, "patient_id")
    assert "another patient" in refused(
        {"patient_id": other["id"], "simulation_id": str(sim["id"])}, good, "simulation_id"
    )
    refused({**pid, "simulation_id": "123456"}, good, "simulation_id", status=404)
    refused({"patient_id": "no-such-patient"}, good, "patient_id", status=404)
    # every sample rejected by the mirror (wrong joint name): it starts, counts, rejects
    r = _post_replay(client, auth, {**pid, "crank_joint": "motor"}, good)
    assert r.status_code == 201, r.text
    time.sleep(0.4)
    counters = client.get(f"{API}/mirror/live", headers=auth).json()["session"]["counters"]
    assert counters["accepted"] == 0 and counters["rejected"] == {"missing_joint": 200}
    assert client.post(f"{API}/mirror/live/stop", headers=auth).json()["stopped"] is True

    assert client.get(f"{API}/mirror/live", headers=auth).json()["session"] is None
    assert replay_threads() == []
    assert upload_dirs() <= before  # no uploaded bag left on disk
    # and the slot is free again
    r = _post_replay(client, auth, pid, good)
    assert r.status_code == 201, r.text
    assert client.post(f"{API}/mirror/live/stop", headers=auth).json()["stopped"] is True


def test_app_shutdown_stops_a_running_session(settings, tmp_path):
    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(settings)
    with TestClient(app) as c:
        support.add_users(app)
        headers = support.login_headers(c)
        patient = c.post(f"{API}/patients/", json=PATIENT, headers=headers).json()
        r = _post_replay(c, headers, {"patient_id": patient["id"]}, mcap_bytes(tmp_path, ramp()))
        assert r.status_code == 201, r.text
        assert len(replay_threads()) == 1
    assert replay_threads() == []  # joined in the lifespan's shutdown
    assert app.state.live.closed and app.state.live.current() is None


def test_recorded_session_comparison(client, auth, tmp_path):
    from twin import RampHoldRelease, ReducedDynamics, simulate

    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    fitted = fit_patient(store.get_patient(client.app.state.engine, patient["id"]))
    dyn = ReducedDynamics(fitted.mechanism, friction=fitted.friction, passive=fitted.passive)
    rest = simulate(dyn, lambda t: 0.0, 1.5, dt=2e-3, theta0=0.3)
    traj = simulate(
        dyn, RampHoldRelease(0.03, 0.3, 0.2, 0.3), 1.0, dt=1e-3, theta0=float(rest.crank_angle[-1])
    )
    assert traj.termination is None
    records = session_from_trajectory(traj, start_stamp=1_700_000_000.0)
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient["id"], "points": "200"},
        files={"file": ("s.mcap", mcap_bytes(tmp_path, records))},
        headers=auth,
    )
    assert r.status_code == 200, r.text
    out = r.json()
    report = out["report"]
    assert report["messages"] == report["accepted"] == len(records)
    assert report["rate"] == pytest.approx(1000.0, rel=1e-6)
    assert report["crank_rmse_deg"] < 0.05 and report["time_shift"] == 0.0
    assert report["max_closure_residual"] <= 1e-9
    assert 0 < len(out["measured"]["time"]) <= 200
    assert len(out["measured"]["crank_angle_deg"]) == len(out["measured"]["time"])
    assert out["cuff_labels"] == ["proximal", "middle", "distal"]
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient["id"]},
        files={"file": ("s.mcap", b"not a bag")},
        headers=auth,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "file"]


def test_offline_docs_reference_no_external_host(client):
    r = client.get("/docs")
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    directives = {d.split()[0]: d.split()[1:] for d in csp.split(";") if d.strip()}
    assert "http" not in csp and directives["script-src"] == ["'self'"]
    assert directives["default-src"] == ["'self'"]
    assert "http" not in r.text.lower() and "cdn" not in r.text.lower()
    assert "<script>" not in r.text  # no inline script (the CSP would block it)
    init = client.get("/docs/swagger-init.js")
    assert init.status_code == 200 and "http" not in init.text
    assert "/api/v1/openapi.json" in init.text
    for name in ("swagger-ui-bundle.js", "swagger-ui.css", "favicon-32x32.png"):
        asset = client.get(f"/vendor/swagger-ui/{name}")
        assert asset.status_code == 200 and len(asset.content) > 500, name
    assert client.get("/vendor/swagger-ui/../../main.py").status_code == 404
    assert client.get("/vendor/swagger-ui/index.html").status_code == 404
    assert client.get("/redoc").status_code == 404
    redirect = client.get("/docs/oauth2-redirect")
    assert redirect.status_code == 200 and "<script>" not in redirect.text
    assert "window.close" in client.get("/docs/oauth2-redirect.js").text


@pytest.mark.ros
def test_live_ros_device_through_the_bridge(client, auth):
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from app.live.ros_bridge import DevicePlayer

    patient, _ = patient_plan_sim(client, auth)
    topic = f"/apitest_{os.getpid()}/joint_states"
    r = client.post(
        f"{API}/mirror/live/ros",
        json={"patient_id": patient["id"], "device_topic": topic},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    assert r.json()["kind"] == "ros" and r.json()["source"]["device_topic"] == topic
    bad = client.post(
        f"{API}/mirror/live/ros", json={"patient_id": patient["id"], "device_topic": "no slash"},
        headers=auth,
    )  # fmt: skip
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "device_topic"]
    context = Context()
    rclpy.init(context=context)
    node = Node("apitest_device", context=context)
    try:
        player = DevicePlayer(node, topic)
        assert player.wait_for_subscribers(1, timeout=15.0)
        now = time.time()
        records = [
            JointStateRecord.crank(now + k * 1e-3, 0.1 + 0.5 * k / 1500, 0.33, 0.02)
            for k in range(1500)
        ]
        result: dict[str, list] = {}

        def listen() -> None:
            with client.stream("GET", f"{API}/mirror/live/stream", headers=auth) as response:
                result["events"] = read_events(response, seconds=2.5)

        reader = threading.Thread(target=listen)
        reader.start()
        player.play(records)
        reader.join(10)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    states = [d for e, d, _ in result["events"] if e == "state"]
    assert len(states) >= 30, len(states)
    mech = fit_patient(store.get_patient(client.app.state.engine, patient["id"])).mechanism
    for d in states[:: max(1, len(states) // 10)]:
        assert mech.closure_residual(q_from_joints(mech, d["joints_deg"])) <= 1e-9
    info = client.get(f"{API}/mirror/live", headers=auth).json()["session"]
    assert info["counters"]["accepted"] >= 1400 and info["counters"]["rejected_total"] == 0
    assert info["source"]["bridge"]["messages"] >= 1400
    assert info["counters"]["resyncs"] == 0 and info["counters"]["dropped"] == 0
    assert info["source"]["bridge"]["qos"]["incompatible"] == 0
    r = client.post(f"{API}/mirror/live/stop", headers=auth)
    assert r.json()["stopped"] is True
    assert [t for t in threading.enumerate() if t.name.startswith("exotwin-mirror")] == []

    # a reliable session against a best-effort device: nothing can arrive, and the status
    # (what the page's live panel shows) says why
    r = client.post(
        f"{API}/mirror/live/ros",
        json={"patient_id": patient["id"], "device_topic": topic, "reliability": "reliable"},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    context = Context()
    rclpy.init(context=context)
    node = Node("apitest_best_effort_device", context=context)
    try:
        DevicePlayer(node, topic, reliability="best_effort")
        deadline = time.monotonic() + 15
        qos: dict = {}
        while time.monotonic() < deadline:
            session = client.get(f"{API}/mirror/live", headers=auth).json()["session"]
            qos = session["source"].get("bridge", {}).get("qos", {})
            if qos.get("incompatible"):
                break
            time.sleep(0.2)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert qos.get("incompatible", 0) >= 1, qos
    assert "device_reliability:=best_effort" in qos["events"][-1]["text"]
    assert client.post(f"{API}/mirror/live/stop", headers=auth).json()["stopped"] is True
