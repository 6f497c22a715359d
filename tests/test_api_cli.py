"""``exotwin users add`` and ``exotwin serve`` on a fresh data folder (real subprocesses)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
from _service_support import free_port

from app.cli import main

REPO = Path(__file__).resolve().parents[1]


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "EXOTWIN_DATA_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}


def test_users_add_reads_password_from_stdin_and_validates(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("EXOTWIN_DATA_DIR", str(tmp_path))
    monkeypatch.setattr(sys, "stdin", _Lines("a long enough password\n"))
    assert main(["users", "add", "carol", "--superuser", "--password-stdin"]) == 0
    assert "created admin 'carol'" in capsys.readouterr().out
    assert (tmp_path / "exotwin.db").exists()
    monkeypatch.setattr(sys, "stdin", _Lines("short\n"))
    assert main(["users", "add", "dave", "--password-stdin"]) == 2
    assert "password" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", _Lines("a long enough password\n"))
    assert main(["users", "add", "carol", "--password-stdin"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["users", "list"]) == 0
    assert "carol" in capsys.readouterr().out


class _Lines:
    def __init__(self, text: str) -> None:
        self._lines = text.splitlines(keepends=True)

    def readline(self) -> str:
        return self._lines.pop(0) if self._lines else ""


def test_serve_creates_database_prints_url_and_first_user_hint(tmp_path):
    port = free_port()
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--no-viewer"]
    proc = subprocess.Popen(
        cmd,
        env=_env(tmp_path),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "planning page on" in line:
                break
        out = "".join(lines)
        assert "migrations applied" in out, out
        assert "exotwin users add" in out, out
        assert f"http://127.0.0.1:{port}/" in out, out
        assert (tmp_path / "exotwin.db").exists()
        for _ in range(200):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/v1/utils/health-check").json() is True:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        page = httpx.get(f"http://127.0.0.1:{port}/")
        assert page.status_code == 200 and "exotwin" in page.text
    finally:
        proc.terminate()
        proc.wait(timeout=30)
