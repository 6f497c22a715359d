"""First run (issue 12): a fresh server offers to create its first admin from the page (on
its own machine only, once), its hint names the server's own data folder, and ``exotwin
demo`` fills it with a demo patient, plans, runs and the shipped recorded session (made by
the twin), which replays against the demo patient with measured ≈ predicted.

Real app, real SQLite, real twin, real rosbag2 MCAP; no mocks.
"""

from __future__ import annotations

from pathlib import Path

import _service_support as support
from fastapi.testclient import TestClient
from sqlmodel import Session, func, select

from app.cli import main
from app.demo import DEMO_CODE, DEMO_RECORDING, create_demo
from app.live.replay import read_joint_states
from app.main import create_app
from app.models import AuditLog

API = "/api/v1"
STRONG = "plum sextant harbour 42"


def test_first_run_creates_the_admin_once_from_this_machine(tmp_path: Path):
    settings = support.make_settings(tmp_path / "srv")
    app = create_app(settings)
    with TestClient(app) as client:
        status = client.get(f"{API}/setup/status").json()
        assert status["needs_admin"] is True and status["here"] is True
        # the hint names the server's own data folder (not the working directory's ./var)
        assert f"EXOTWIN_DATA_DIR='{settings.data_dir}'" in status["command"]
        weak = client.post(f"{API}/setup/admin", json={"username": "root", "password": "password"})
        assert weak.status_code == 422 and weak.json()["detail"][0]["loc"] == ["body", "password"]
        ok = client.post(
            f"{API}/setup/admin",
            json={"username": "head", "full_name": "Head T.", "password": STRONG},
        )
        assert ok.status_code == 201, ok.text
        assert ok.json()["role"] == "admin" and ok.json()["username"] == "head"
        again = client.post(f"{API}/setup/admin", json={"username": "evil", "password": STRONG})
        assert again.status_code == 409 and "already has users" in again.json()["detail"]
        assert client.get(f"{API}/setup/status").json() == {"needs_admin": False}
        login = client.post(f"{API}/login", json={"username": "head", "password": STRONG})
        assert login.status_code == 200
        with Session(app.state.engine) as session:
            n = session.exec(
                select(func.count()).select_from(AuditLog).where(AuditLog.action == "user.create")
            ).one()
        assert n == 1
    # from another machine a fresh server refuses and names the command instead
    app2 = create_app(support.make_settings(tmp_path / "srv2"))
    with TestClient(app2, client=("10.1.2.3", 50000)) as remote:
        status = remote.get(f"{API}/setup/status").json()
        assert status["needs_admin"] is True and status["here"] is False
        r = remote.post(f"{API}/setup/admin", json={"username": "head", "password": STRONG})
        assert r.status_code == 403 and "exotwin users add" in r.json()["detail"]


def test_demo_fills_a_server_and_its_recording_replays(tmp_path: Path, capsys, monkeypatch):
    settings = support.make_settings(tmp_path)
    app = create_app(settings)
    with TestClient(app) as client:
        support.add_users(app)
        first = create_demo(settings)
        assert len(first.plan_ids) == 3 and len(first.simulation_ids) == 3
        again = create_demo(settings)  # idempotent: nothing added twice
        assert again.existed and again.plan_ids == first.plan_ids and again.simulation_ids == []
        auth = support.login_headers(client)
        patients = client.get(f"{API}/patients/", headers=auth).json()["data"]
        demo = next(p for p in patients if p["code"] == DEMO_CODE)
        sims = client.get(
            f"{API}/simulations/", params={"patient_id": demo["id"]}, headers=auth
        ).json()
        labels = sorted(s["summary"]["plan"]["label"] for s in sims["data"])
        assert labels[0].startswith("Demo · PIP to 50° · v1") and len(labels) == 3
        goal_run = next(s for s in sims["data"] if "60°" in s["summary"]["plan"]["name"])
        full = client.get(f"{API}/simulations/{goal_run['id']}", headers=auth).json()
        assert abs(max(full["result"]["series"]["joint_angles_deg"]["pip"]) - 60) <= 2
        # the shipped recording: small, a rosbag2 MCAP of the device, copied for the clinic
        assert DEMO_RECORDING.stat().st_size < 300_000
        assert first.recording == settings.data_dir / "demo" / "demo-session.mcap"
        topic, records = read_joint_states(first.recording)
        assert topic == "/device/joint_states" and len(records) > 500
        with first.recording.open("rb") as fh:
            r = client.post(
                f"{API}/mirror/replay",
                data={"patient_id": demo["id"]},
                files={"file": ("demo-session.mcap", fh, "application/octet-stream")},
                headers=auth,
            )
        assert r.status_code == 200, r.text
        report = r.json()["report"]
        assert report["crank_rmse_deg"] < 1.0, report  # the twin made it: measured ≈ predicted
    # the command line works on the server's data folder and says where things are
    monkeypatch.setenv("EXOTWIN_DATA_DIR", str(tmp_path))
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    assert f"patient {DEMO_CODE} reused" in out and "demo-session.mcap" in out


def test_the_server_warns_when_the_twin_is_not_compiled(monkeypatch, caplog):
    """A missing compiled stage is named at start-up with the command that fixes it (the
    simulations stay exact on the Python path, only slower)."""
    import logging

    from app.main import warn_if_twin_uncompiled
    from twin import native

    assert not warn_if_twin_uncompiled()  # the test command builds it
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_reason", "disabled by EXOTWIN_NATIVE=0")
    monkeypatch.setattr(native, "load", lambda build_if_missing=False: None)
    with caplog.at_level(logging.WARNING, logger="exotwin.app"):
        assert warn_if_twin_uncompiled()
    assert "EXOTWIN_NATIVE=0" in caplog.text
    assert "exotwin native build" in caplog.text
