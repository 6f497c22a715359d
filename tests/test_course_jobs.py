"""The patient's course, the remaining gaps of issue 15: a replayed session leaves a session
record (opt-in ``record``), its measures and those of a live stop are derived off the request
path (``pending`` → ``ready``), a record pending when the server stopped is finished at the
next start (SQLite and PostgreSQL), a session shorter than the twin can measure is stored with
the measures refused in words, and the identified crank friction can be accepted into the
profile, where every simulation of that version uses it.

Real parts: the service with its lifespan, SQLite files and the local PostgreSQL, the real
MCAP writer of the live recorder, the twin. No timing assertions.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import time
from datetime import UTC, datetime, timedelta
from types import SimpleNamespace

import _service_support as support
import pytest
from _service_support import PATIENT, login_headers
from fastapi.testclient import TestClient
from sqlmodel import Session
from test_api_mirror import API, START_NS, mcap_bytes, patient_plan_sim, ramp
from test_course import SEGMENTS, recording, simulate_course

from app.api.routes.mirror import _record_live
from app.core.accounts import create_user
from app.live.recorder import LiveRecorder
from app.live.replay import JointStateRecord
from app.main import create_app
from app.models import UserCreate
from app.planning import fit_patient
from app.session_records import (
    SessionRecord,
    new_recording_path,
    record_pending,
    store_get,
    store_recording,
)
from patients.model import PatientPublic
from twin import CrankFriction

client, auth, settings = support.client, support.auth, support.settings


def _wait_ready(app, record_id: int) -> str:
    """The job's end state (it runs on the app's RecordJobs thread)."""
    return app.state.record_jobs.wait(record_id, timeout=120)


def _post_compare(c: TestClient, headers: dict, patient_id: str, raw: bytes, **form) -> dict:
    r = c.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient_id, **{k: str(v) for k, v in form.items()}},
        files={"file": ("week-1.mcap", raw, "application/octet-stream")},
        headers=headers,
    )
    assert r.status_code == 200, r.text
    return r.json()


def hold(seconds: float, angle: float = 0.4, rate: float = 1000.0) -> list[JointStateRecord]:
    """A device holding the crank at ``angle`` [rad] without torque: cheap for the
    comparison's full-twin prediction (a ramp of the same length costs ≈ 30× the CPU)."""
    n = round(seconds * rate)
    return [JointStateRecord.crank(START_NS * 1e-9 + k / rate, angle, 0.0, 0.0) for k in range(n)]


# ---------------------------------------------------------------------------- 1. replays
def test_a_replayed_session_leaves_a_record_whose_measures_follow(client, auth, tmp_path):
    """(Without ``record`` nothing is stored: see the replay-as-live test; one comparison
    here, as it runs the full twin over the bag.)"""
    app = client.app
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    plan = client.post(f"{API}/plans/", json=support.PLAN, headers=auth).json()
    sim = {"plan_id": plan["id"]}
    raw = mcap_bytes(tmp_path, hold(2.05))
    out = _post_compare(client, auth, patient["id"], raw, record="true", plan_id=sim["plan_id"])
    rec = out["record"]
    sid = rec["session_record_id"]
    # the answer names the job: stored now, measures to follow
    assert rec["recorded"] is True and rec["measures_state"] == "pending", rec
    assert rec["message"] == f"record #{sid}: measures pending"
    assert _wait_ready(app, sid) == "ready"
    row = client.get(f"{API}/sessions/{sid}", headers=auth).json()
    assert row["kind"] == "replay" and row["measures_state"] == "ready"
    assert row["status"] == f"record #{sid}: measures ready"
    assert row["patient_version"] == patient["version"] and row["plan_id"] == sim["plan_id"]
    assert row["username"] == support.ADMIN and row["recording_name"] == "week-1.mcap"
    assert row["recording_sha256"] == hashlib.sha256(raw).hexdigest()
    span = datetime.fromisoformat(row["ended_at"]) - datetime.fromisoformat(row["started_at"])
    assert abs(span.total_seconds() - 2.049) < 0.01  # the bag's span (2050 samples at 1 kHz)
    assert client.get(f"{API}/sessions/{sid}/recording", headers=auth).content == raw
    # the same measures as the upload path on the same file (one derivation, two routes)
    up = client.post(
        f"{API}/patients/{patient['id']}/sessions",
        files={"file": ("same.mcap", raw, "application/octet-stream")},
        data={"plan_id": str(sim["plan_id"]), "patient_version": str(patient["version"])},
        headers=auth,
    ).json()
    assert up["measures_state"] == "ready"
    assert row["measures"] == up["measures"] and row["measures"]["samples"] == 2050
    assert row["identification_error"] == up["identification_error"]
    view = client.get(f"{API}/patients/{patient['id']}/course", headers=auth).json()
    assert sorted(s["id"] for s in view["sessions"]) == sorted([sid, up["id"]])
    # a bad plan is named before any work; a read-only account may compare but not record
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient["id"], "record": "true", "plan_id": "999"},
        files={"file": ("w.mcap", raw)},
        headers=auth,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "plan_id"]
    with Session(app.state.engine) as db:
        create_user(db, UserCreate(username="rita", password=support.PASSWORD, role="readonly"))
    ro = login_headers(client, "rita")
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient["id"], "record": "true"},
        files={"file": ("w.mcap", raw)},
        headers=ro,
    )
    assert r.status_code == 403 and "record=false" in r.json()["detail"]


def test_a_replay_as_live_records_its_bag_on_stop_and_a_short_one_is_refused_in_words(
    client, auth, tmp_path
):
    app = client.app
    patient, sim = patient_plan_sim(client, auth)
    bags: dict[str, bytes] = {}
    first: dict[str, int] = {}
    for seconds, name in ((3.0, "plain"), (3.0, "long"), (3.0, "again"), (1.2, "short")):
        if name not in ("again",):
            bags[name] = mcap_bytes(tmp_path, ramp(seconds), name)
        raw = bags[name] if name in bags else bags["long"]
        r = client.post(
            f"{API}/mirror/live/replay",
            data={
                "patient_id": patient["id"],
                "speed": "10",
                "record": "false" if name == "plain" else "true",
                "simulation_id": str(sim["id"]),
            },
            files={"file": (f"{name}.mcap", raw)},
            headers=auth,
        )
        assert r.status_code == 201, r.text
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            live = client.get(f"{API}/mirror/live", headers=auth).json()["session"]
            if live is None or live["source"].get("finished"):
                break
            time.sleep(0.05)
        stopped = client.post(f"{API}/mirror/live/stop", headers=auth).json()
        rec = stopped["session"]["record"]
        if name == "plain":  # opt-in: without `record` a replay is only watched
            assert rec is None
            assert client.get(f"{API}/patients/{patient['id']}/sessions", headers=auth).json() == []
            continue
        if name == "again":  # the same bag: not a second record of the same session
            assert rec["recorded"] is False and rec["session_record_id"] == first["id"], rec
            assert "already recorded" in rec["reason"]
            continue
        assert rec["recorded"] is True, rec
        sid = rec["session_record_id"]
        if name == "long":
            first["id"] = sid
            assert rec["measures_state"] == "pending"
            assert _wait_ready(app, sid) == "ready"
            row = client.get(f"{API}/sessions/{sid}", headers=auth).json()
            assert row["measures"]["samples"] == 3000 and row["plan_id"] == sim["plan_id"]
            assert "replayed as live" in row["notes"] and "×10" in row["notes"]
        else:  # < 2 s: stored, with its file and times, the measures refused in words
            assert rec["measures_state"] == "refused"
            assert rec["message"] == (
                f"record #{sid}: measures refused: 1.2 s recorded: the twin needs at least "
                "2 s to measure a range"
            )
            row = client.get(f"{API}/sessions/{sid}", headers=auth).json()
            assert row["measures_state"] == "refused" and row["recording_kept"] is True
            assert client.get(f"{API}/sessions/{sid}/recording", headers=auth).content == raw
            view = client.get(f"{API}/patients/{patient['id']}/course", headers=auth).json()
            line = next(s for s in view["sessions"] if s["id"] == sid)
            assert line["narrative"].startswith("measures refused: 1.2 s recorded")
            # nothing of it goes into the exports; accepting it is refused in words
            csv_text = client.get(f"{API}/patients/{patient['id']}/course.csv", headers=auth).text
            assert f"\n{sid}," not in csv_text
            r = client.post(
                f"{API}/sessions/{sid}/accept", json={"expected_version": 1}, headers=auth
            )
            assert r.status_code == 422 and "measures refused" in r.json()["detail"][0]["msg"]


def _live_recording(path, seconds: float, rate: float = 1000.0):
    """A finished live recording of a crank ramp, written by the service's recorder."""
    recorder = LiveRecorder(path, "/device/joint_states", 10_000_000)
    n = round(seconds * rate)
    now = time.time()
    for k in range(n):
        stamp = now + k / rate
        sec = int(stamp)
        recorder.submit(
            [
                SimpleNamespace(
                    header=SimpleNamespace(
                        stamp=SimpleNamespace(sec=sec, nanosec=round((stamp - sec) * 1e9)),
                        frame_id="",
                    ),
                    name=["crank"],
                    position=[0.1 + 0.5 * k / n],
                    velocity=[0.5 / seconds],
                    effort=[0.02],
                )
            ]
        )
    return recorder.close()


def test_a_live_stop_answers_with_a_pending_record_and_a_short_session_is_kept(client, auth):
    """The stop's record path with the service's real recorder (the ROS bridge itself is
    tested in tests/test_live_recording.py)."""
    app = client.app
    state = app.state
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    user = SimpleNamespace(id=1, username=support.ADMIN)
    outcomes = {}
    for seconds in (2.5, 1.2):
        path = new_recording_path(state.settings.data_dir, patient["id"], f"live-{seconds}.mcap")
        summary = _live_recording(path, seconds)
        session = SimpleNamespace(
            id=7,
            source=SimpleNamespace(recording=summary, device_topic="/device/joint_states"),
            patient_id=patient["id"],
            patient_version=patient["version"],
            started_at=time.time(),
        )
        outcomes[seconds] = _record_live(state, user, None, session)
    long, short = outcomes[2.5], outcomes[1.2]
    assert long["recorded"] is True and long["measures_state"] == "pending", long
    assert _wait_ready(app, long["session_record_id"]) == "ready"
    row = client.get(f"{API}/sessions/{long['session_record_id']}", headers=auth).json()
    assert row["kind"] == "live" and row["measures"]["samples"] == 2500
    assert row["measures"]["recording"]["messages"] == 2500  # kept through the job
    assert short["recorded"] is True and short["measures_state"] == "refused", short
    row = client.get(f"{API}/sessions/{short['session_record_id']}", headers=auth).json()
    assert row["measures_error"] == "1.2 s recorded: the twin needs at least 2 s to measure a range"
    span = datetime.fromisoformat(row["ended_at"]) - datetime.fromisoformat(row["started_at"])
    assert abs(span.total_seconds() - 1.199) < 0.01 and row["recording_kept"] is True


# ---------------------------------------------------------------------------- 2. restart
def _pending_rows(app, data_dir, patient_id: str) -> tuple[int, int]:
    """Two records left pending by a server process that is gone: one with its file, one
    whose file went missing."""
    engine = app.state.engine
    patient = store_get(engine, patient_id)
    gone = f"{socket.gethostname()}:{_dead_pid()}:gone"
    raw = mcap_bytes(data_dir / "bags", ramp(2.5))
    ids = []
    for name in ("kept.mcap", "lost.mcap"):
        relative, digest = store_recording(data_dir, patient_id, name, raw, 10_000_000)
        start = datetime(2026, 12, 1, 9, 0, tzinfo=UTC)
        row = record_pending(
            engine,
            SimpleNamespace(id=1, username="alice"),
            patient,
            "live",
            relative,
            digest,
            len(raw),
            name,
            start,
            start + timedelta(seconds=2.499),
            owner=gone,
        )
        ids.append(int(row.id or 0))
        if name == "lost.mcap":
            (data_dir / relative).unlink()
    return ids[0], ids[1]


def _dead_pid() -> int:
    pid = 4_000_000
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid += 1


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_record_pending_when_the_server_stopped_is_finished_at_the_next_start(tmp_path, backend):
    with support.pg_database("exotwin_jobs") if backend == "postgresql" else _NoDb() as url:
        cfg = support.make_settings(tmp_path, **({"database_url": url} if url else {}))
        app = create_app(cfg)
        with TestClient(app) as c:
            support.add_users(app)
            headers = login_headers(c)
            patient = c.post(f"{API}/patients/", json=PATIENT, headers=headers).json()
            app.state.record_jobs.close()  # the server stops before any job ran
            kept, lost = _pending_rows(app, tmp_path, patient["id"])
            assert c.get(f"{API}/sessions/{kept}", headers=headers).json()["measures_state"] == (
                "pending"
            )
        app = create_app(cfg)  # the next start
        with TestClient(app) as c:
            headers = login_headers(c)
            assert _wait_ready(app, kept) == "ready"
            assert _wait_ready(app, lost) == "failed"
            row = c.get(f"{API}/sessions/{kept}", headers=headers).json()
            assert row["measures_state"] == "ready" and row["measures"]["samples"] == 2500
            assert row["measures_ready_at"] is not None
            row = c.get(f"{API}/sessions/{lost}", headers=headers).json()
            assert row["measures_state"] == "failed"
            assert "the recording file lost.mcap is missing" in row["measures_error"]
            assert row["status"].startswith(f"record #{lost}: measures failed: ")
        with Session(app.state.engine) as db:  # nobody holds them any more
            assert db.get(SessionRecord, kept).measures_state == "ready"


class _NoDb:
    def __enter__(self) -> str:
        return ""

    def __exit__(self, *exc: object) -> None:
        return None


# ---------------------------------------------------------------------------- 4. friction
def test_measured_crank_friction_in_the_profile_is_validated_and_used(client, auth):
    measured = {
        "viscous_nms_per_rad": 0.004,
        "coulomb_nm": 0.006,
        "source": "bench test 2026-12-01",
    }
    r = client.post(
        f"{API}/patients/",
        json={**PATIENT, "code": "F1", "crank_friction": {**measured, "coulomb_nm": 0.9}},
        headers=auth,
    )
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "crank_friction", "coulomb_nm"]
    assert "0.9 N·m is outside the allowed range 0 to 0.5 N·m" in err["msg"]
    with_friction = client.post(
        f"{API}/patients/",
        json={**PATIENT, "code": "F2", "crank_friction": measured},
        headers=auth,
    ).json()
    nominal = client.post(f"{API}/patients/", json={**PATIENT, "code": "F3"}, headers=auth).json()
    assert with_friction["crank_friction"] == {**measured, "session_record_id": None}
    assert nominal["crank_friction"] is None
    fitted = fit_patient(PatientPublic.model_validate(with_friction))
    assert fitted.friction == CrankFriction(0.004, 0.006)
    assert fit_patient(PatientPublic.model_validate(nominal)).friction is None
    plan = client.post(
        f"{API}/plans/",
        json={"name": "f", "segments": SEGMENTS[:1], "repetitions": 1, "contact": {"kind": "free"}},
        headers=auth,
    ).json()
    peaks = {}
    for p in (with_friction, nominal):
        sim = client.post(
            f"{API}/simulations/",
            json={"patient_id": p["id"], "plan_id": plan["id"], "dt_s": 0.002},
            headers=auth,
        )
        assert sim.status_code == 201, sim.text
        angles = sim.json()["result"]["series"]["crank_angle_deg"]
        peaks[p["code"]] = max(angles) - min(angles)
    # the same 0.08 N·m push moves the crank less against the measured friction (same finger)
    assert peaks["F2"] < peaks["F3"] - 0.5, peaks
    # clearing it goes back to the nominal
    r = client.patch(
        f"{API}/patients/{with_friction['id']}",
        json={"version": 1, "changes": {"crank_friction": None}},
        headers=auth,
    )
    assert r.status_code == 200, r.text
    assert r.json()["crank_friction"] is None and r.json()["version"] == 2
    r = client.patch(
        f"{API}/patients/{with_friction['id']}",
        json={"version": 2, "changes": {"crank_friction": {**measured, "source": ""}}},
        headers=auth,
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "changes", "crank_friction", "source"]


@pytest.fixture(scope="module")
def identified_run(tmp_path_factory):
    return simulate_course(tmp_path_factory.mktemp("friction"), sessions=1)["runs"][0]


def _upload(client, auth, patient_id: str, run, seed: int) -> dict:
    data = recording(run, seed)
    lines = ["time_s,crank_angle_rad,motor_torque_Nm"] + [
        f"{t:.6f},{a:.8f},{m:.8f}"
        for t, a, m in zip(data.time, data.crank_angle, data.motor_torque, strict=True)
    ]
    r = client.post(
        f"{API}/patients/{patient_id}/sessions",
        files={"file": (f"s{seed}.csv", "\n".join(lines).encode(), "text/csv")},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    assert r.json()["identification"] is not None, r.json()["identification_error"]
    return r.json()


def test_the_identified_crank_friction_can_be_accepted_with_or_without_the_stiffness(
    client, auth, identified_run
):
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    first = _upload(client, auth, patient["id"], identified_run, 1)
    second = _upload(client, auth, patient["id"], identified_run, 2)
    # the friction alone
    r = client.post(
        f"{API}/sessions/{first['id']}/accept",
        json={"expected_version": 1, "parts": ["crank_friction"]},
        headers=auth,
    )
    assert r.status_code == 200, r.text
    v2 = r.json()["patient"]
    fric = first["identification"]["friction"]
    assert v2["version"] == 2 and v2["passive"] == patient["passive"]  # stiffness unchanged
    assert math.isclose(v2["crank_friction"]["viscous_nms_per_rad"], fric["viscous_nms_per_rad"])
    assert math.isclose(v2["crank_friction"]["coulomb_nm"], fric["coulomb_nm"])
    assert v2["crank_friction"]["session_record_id"] == first["id"]
    assert f"from session {first['id']} (s1.csv)" in v2["crank_friction"]["source"]
    assert "replaces the device's nominal" in r.json()["change_note"]
    assert "stiffness" not in r.json()["change_note"].split("): ")[1].split(";")[0]
    planner = client.app.state.planner
    fitted = planner.fitted(PatientPublic.model_validate(v2))
    assert fitted.friction.viscous == v2["crank_friction"]["viscous_nms_per_rad"]
    # once per part; the stiffness of a session against v1 is stale now (409), the other
    # session's friction (absolute) may still be accepted
    r = client.post(
        f"{API}/sessions/{first['id']}/accept",
        json={"expected_version": 2, "parts": ["crank_friction"]},
        headers=auth,
    )
    assert r.status_code == 409 and "accepted already" in r.json()["detail"]
    r = client.post(
        f"{API}/sessions/{second['id']}/accept",
        json={"expected_version": 2, "parts": ["stiffness"]},
        headers=auth,
    )
    assert r.status_code == 409 and "crank friction, absolute" in r.json()["detail"]["message"]
    r = client.post(
        f"{API}/sessions/{second['id']}/accept",
        json={"expected_version": 2, "parts": ["friction"]},
        headers=auth,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", "parts"]
    # both at once, on a session of the current version
    third = _upload(client, auth, patient["id"], identified_run, 3)
    assert third["patient_version"] == 2
    r = client.post(
        f"{API}/sessions/{third['id']}/accept",
        json={"expected_version": 2, "parts": ["stiffness", "crank_friction"]},
        headers=auth,
    )
    assert r.status_code == 200, r.text
    v3 = r.json()["patient"]
    assert v3["crank_friction"]["session_record_id"] == third["id"]
    assert v3["passive"] != v2["passive"]
    row = client.get(f"{API}/sessions/{third['id']}", headers=auth).json()
    assert row["accepted_parts"] == ["crank_friction", "stiffness"] and row["accepted_version"] == 3
    view = client.get(f"{API}/patients/{patient['id']}/course", headers=auth).json()
    line = next(s for s in view["sessions"] if s["id"] == third["id"])
    assert (
        line["crank_friction"]["viscous_nms_per_rad"]["low"]
        <= (v3["crank_friction"]["viscous_nms_per_rad"])
    )
