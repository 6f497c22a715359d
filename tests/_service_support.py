"""Shared fixtures of the planning-service tests (imported by tests/test_api_*.py and
tests/test_browser_*.py): a real app on a temporary SQLite database, users, sign-in, and a
live uvicorn server on a free loopback port.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient
from sqlmodel import Session

from app.core.accounts import create_user
from app.core.config import Settings
from app.main import create_app
from app.models import UserCreate

__all__ = [
    "ADMIN",
    "PASSWORD",
    "PATIENT",
    "PG_ADMIN_DSN",
    "PLAN",
    "USER",
    "LiveServer",
    "ServedWorkers",
    "add_users",
    "free_port",
    "http_login",
    "launch_chromium",
    "login_headers",
    "make_settings",
    "pg_database",
]

ADMIN = "alice"
USER = "bob"
PASSWORD = "correct horse battery"
#: A plausible patient (index finger, right hand, hand length 185 mm).
PATIENT: dict[str, Any] = {
    "code": "P001",
    "side": "right",
    "finger": "index",
    "hand_length_mm": 185,
}
#: A gentle 10 s plan: 0.05 N·m peak, free motion.
PLAN: dict[str, Any] = {
    "name": "gentle",
    "segments": [
        {"peak_torque_nm": 0.05, "ramp_up_s": 2.0, "hold_s": 3.0, "ramp_down_s": 2.0, "rest_s": 3.0}
    ],
    "repetitions": 1,
    "contact": {"kind": "free"},
}


def make_settings(tmp_path: Path, **overrides: Any) -> Settings:
    """Settings on a fresh SQLite file in ``tmp_path`` (3D view off unless asked)."""
    values: dict[str, Any] = {"data_dir": tmp_path, "viewer_enabled": False}
    values.update(overrides)
    return Settings(**values)


def add_users(app: Any) -> None:
    """Create ``alice`` (superuser) and ``bob`` (clinician)."""
    with Session(app.state.engine) as session:
        create_user(session, UserCreate(username=ADMIN, password=PASSWORD, is_superuser=True))
        create_user(session, UserCreate(username=USER, password=PASSWORD, full_name="Bob B."))


def login_headers(client: Any, username: str = ADMIN) -> dict[str, str]:
    """Sign in with the JSON endpoint; bearer header for later requests."""
    response = client.post("/api/v1/login", json={"username": username, "password": PASSWORD})
    assert response.status_code == 200, response.text
    client.cookies.clear()  # use the bearer token only (cookie auth is tested on its own)
    return {"Authorization": f"Bearer {response.json()['access_token']}"}


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class LiveServer:
    """The app under uvicorn on 127.0.0.1 in a background thread."""

    def __init__(self, settings: Settings) -> None:
        self.app = create_app(settings)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(
            self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.server.started:
                break
            if not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        else:
            raise RuntimeError("uvicorn did not start within 60 s")
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """Fresh settings per test (SQLite in tmp_path, 3 sign-in attempts, no 3D view)."""
    return make_settings(tmp_path, login_max_attempts=3)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """A TestClient with the lifespan run (migrations applied) and two users."""
    app = create_app(settings)
    with TestClient(app) as test_client:
        add_users(app)
        yield test_client


@pytest.fixture
def auth(client: TestClient) -> dict[str, str]:
    """Bearer header of ``alice``."""
    return login_headers(client)


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    """uvicorn on a free loopback port with users created."""
    with LiveServer(make_settings(tmp_path)) as server:
        add_users(server.app)
        yield server


def http_login(base_url: str, username: str = ADMIN) -> dict[str, str]:
    """Bearer header from a live server."""
    response = httpx.post(
        f"{base_url}/api/v1/login", json={"username": username, "password": PASSWORD}
    )
    response.raise_for_status()
    return {"Authorization": f"Bearer {response.json()['access_token']}"}


#: Debian's chromium (scripts/test.sh installs it); never a browser download.
CHROMIUM = "/usr/bin/chromium"
#: Flags for a sandbox with no network beyond loopback.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch_chromium(playwright: Any) -> Any:
    """Launch Debian's chromium through Playwright; fail (never skip) when it is missing."""
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium (scripts/test.sh does)")
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


#: The local PostgreSQL (trust auth) the service tests create throw-away databases on.
PG_ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"
_REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def pg_database(prefix: str = "exotwin_t") -> Iterator[str]:
    """A fresh PostgreSQL database, dropped afterwards; yields its SQLAlchemy URL."""
    import psycopg

    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class ServedWorkers:
    """``exotwin serve --workers N`` as a real process tree (uvicorn's supervisor and its
    worker processes) on a free loopback port, with ``alice`` (admin) and ``bob``.

    Args:
        database_url: the database (PostgreSQL for N > 1).
        data_dir: the data folder.
        workers: worker processes.
        env: extra environment variables (``EXOTWIN_*``).
        args: extra ``serve`` arguments.
    """

    def __init__(
        self,
        database_url: str,
        data_dir: Path,
        workers: int = 2,
        env: dict[str, str] | None = None,
        args: Sequence[str] = ("--no-viewer",),
    ) -> None:
        self.database_url = database_url
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "PYTHONPATH": str(_REPO),
            "EXOTWIN_DATA_DIR": str(data_dir),
            "EXOTWIN_REQUEST_THREADS": "8",
            **(env or {}),
        }
        self.workers = workers
        self.args = list(args)
        self.proc: subprocess.Popen[bytes] | None = None

    def _cli(self, *argv: str, stdin: str | None = None) -> None:
        subprocess.run(
            [sys.executable, "-m", "app.cli", *argv, "--database-url", self.database_url],
            input=stdin,
            text=True,
            env=self.env,
            check=True,
            capture_output=True,
            timeout=180,
        )

    def __enter__(self) -> ServedWorkers:
        self._cli("users", "add", ADMIN, "--superuser", "--password-stdin", stdin=PASSWORD + "\n")
        self._cli("users", "add", USER, "--password-stdin", stdin=PASSWORD + "\n")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "app.cli",
                "serve",
                "--port",
                str(self.port),
                "--workers",
                str(self.workers),
                "--database-url",
                self.database_url,
                "--log-level",
                "warning",
                *self.args,
            ],
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        deadline = time.monotonic() + 180
        while len(self.worker_pids()) < self.workers or not self._healthy():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"exotwin serve --workers {self.workers} did not start")
            time.sleep(0.3)
        return self

    def _healthy(self) -> bool:
        try:
            return httpx.get(f"{self.url}/api/v1/utils/health-check", timeout=5).status_code == 200
        except httpx.HTTPError:
            return False

    def worker_pids(self) -> list[int]:
        """The pids of the worker processes (children of uvicorn's supervisor)."""
        if self.proc is None:
            return []
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        try:
            pids = [int(p) for p in children.read_text().split()]
        except OSError:
            return []
        # multiprocessing's resource tracker is a child too; workers run the app
        return [
            p
            for p in pids
            if b"resource_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()
            and b"semaphore_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()
        ]

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, 15)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, 9)
            self.proc.wait(timeout=10)
        self.proc = None
