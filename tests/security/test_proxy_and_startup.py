"""High finding: the sign-in limit was bypassed with a rotating ``X-Forwarded-For`` (uvicorn
trusted proxy headers from 127.0.0.1), and the audit log recorded the forged address. Low
findings: a read-only data dir gave a 110-line traceback, an unreachable database likewise,
and ``health-check`` said true. Real ``exotwin serve`` subprocesses."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
from _service_support import PASSWORD, free_port

from app.cli_serve import uvicorn_options
from app.core.config import Settings

REPO = Path(__file__).resolve().parents[2]
API = "/api/v1"


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    return {**os.environ, "EXOTWIN_DATA_DIR": str(tmp_path), "PYTHONPATH": str(REPO), **extra}


def _cli(tmp_path: Path, *args: str, stdin: str = "", **extra: str):
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        env=_env(tmp_path, **extra),
        cwd=REPO,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _serve(tmp_path: Path, port: int, **extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--no-viewer"]
    return subprocess.Popen(
        cmd,
        env=_env(tmp_path, **extra),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait(url: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(proc.stdout.read() if proc.stdout else "exited")
        try:
            httpx.get(f"{url}{API}/utils/limits", timeout=1)
            return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise AssertionError("server did not start")


def test_forwarded_for_is_not_trusted_by_default(tmp_path):
    assert (
        _cli(
            tmp_path,
            "users",
            "add",
            "alice",
            "--superuser",
            "--password-stdin",
            stdin=PASSWORD + "\n",
        ).returncode
        == 0
    )
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(tmp_path, port, EXOTWIN_LOGIN_MAX_ATTEMPTS="3")
    try:
        _wait(url, proc)
        codes = []
        for i in range(6):
            r = httpx.post(
                f"{url}{API}/login",
                json={"username": "alice", "password": "wrong password"},
                headers={"X-Forwarded-For": f"203.0.113.{i + 1}"},
            )
            codes.append(r.status_code)
        assert codes == [401, 401, 401, 429, 429, 429], codes
        token = httpx.post(
            f"{url}{API}/login",
            json={"username": "alice", "password": PASSWORD},
            headers={"X-Forwarded-For": "198.51.100.7"},
        )
        assert token.status_code == 429  # same peer, same user: still limited
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_proxy_addresses_are_explicit_options():
    assert uvicorn_options(Settings()) == {
        "proxy_headers": False,
        "forwarded_allow_ips": [],
        "server_header": False,
    }
    trusted = uvicorn_options(Settings(forwarded_allow_ips="10.0.0.5, 10.0.0.6"))
    assert trusted["proxy_headers"] and trusted["forwarded_allow_ips"] == ["10.0.0.5", "10.0.0.6"]


def test_missing_and_unwritable_data_dir_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _cli(blocker / "data", "users", "list")  # parent is a file: cannot be created
    assert r.returncode != 0 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and str(blocker / "data") in line and "EXOTWIN_DATA_DIR" in line


def test_unreachable_database_is_one_line(tmp_path):
    url = f"postgresql+psycopg://postgres:secret@127.0.0.1:{free_port()}/nowhere"
    r = _cli(tmp_path, "users", "list", "--database-url", url)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and "cannot use the database" in line
    assert "127.0.0.1" in line and "secret" not in line and "EXOTWIN_DATABASE_URL" in line


def test_health_check_reports_an_unwritable_database(tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    # the engine makes the parent folder of the SQLite path; for a ``file:`` URI that is a
    # relative folder named ``file:…``, so it is made under tmp_path, not in the checkout
    monkeypatch.chdir(tmp_path)

    from app.main import create_app

    app = create_app(Settings(data_dir=tmp_path, viewer_enabled=False))
    with TestClient(app) as c:
        assert c.get(f"{API}/utils/health-check").json() is True
        db = tmp_path / "exotwin.db"
        app.state.engine.dispose()
        app.state.engine = __import__("app.core.db", fromlist=["make_engine"]).make_engine(
            f"sqlite:///file:{db}?mode=ro&uri=true"
        )
        r = c.get(f"{API}/utils/health-check")
        assert r.status_code == 503 and "not writable" in r.json()["detail"]
