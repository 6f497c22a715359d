"""``exotwin patients …``: the real command line in subprocesses, SQLite and PostgreSQL."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest

from app.core.db import run_migrations

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "app.cli", "patients"]  # the real `exotwin` entry point
PG_ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"


def _run(url: str, *args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "EXOTWIN_DATABASE_URL": url}
    return subprocess.run(
        [*CLI, *args],
        cwd=REPO,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _ok(url: str, *args: str, stdin: str | None = None) -> str:
    result = _run(url, *args, stdin=stdin)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    return result.stdout


def _bad(url: str, *args: str, stdin: str | None = None) -> str:
    result = _run(url, *args, stdin=stdin)
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    return result.stderr


def _rows(path: Path) -> tuple[int, int]:
    with sqlite3.connect(path) as conn:
        return (
            conn.execute("SELECT count(*) FROM patient").fetchone()[0],
            conn.execute("SELECT count(*) FROM patient_version").fetchone()[0],
        )


@pytest.fixture
def sqlite_db(tmp_path: Path) -> tuple[str, Path]:
    path = tmp_path / "cli.db"
    run_migrations(f"sqlite:///{path}")  # in-process; the CLI migrates again (a no-op)
    return f"sqlite:///{path}", path


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    name = f"exotwin_patients_cli_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_add_list_show_export_import_round_trip(
    sqlite_db: tuple[str, Path], tmp_path: Path
) -> None:
    url, path = sqlite_db
    out = _ok(
        url,
        "add",
        "--code",
        "ST-07",
        "--side",
        "right",
        "--finger",
        "middle",
        "--hand-length-mm",
        "190",
        "--proximal-mm",
        "52",
        "--ashworth",
        "1+",
        "--by",
        "dr.bianchi",
    )
    assert "added patient ST-07" in out and "version 1" in out
    listing = _ok(url, "list")
    assert "ST-07" in listing and "middle" in listing and "190" in listing
    rows = json.loads(_ok(url, "list", "--json"))
    assert [r["code"] for r in rows] == ["ST-07"] and rows[0]["version"] == 1
    shown = _ok(url, "show", "ST-07")
    assert "right middle finger, hand length 190 mm" in shown
    assert "52.0 / 32.3 / 20.5 mm (measured, predicted, predicted)" in shown
    assert "saved" in shown and "dr.bianchi" in shown
    profile = json.loads(_ok(url, "show", rows[0]["id"], "--json"))
    assert profile["phalanx_lengths"]["proximal_mm"] == 52.0 and profile["ashworth"] == "1+"
    fit = _ok(url, "show", "ST-07", "--fit")
    assert "the device moves MCP" in fit and "°" in fit
    export_file = tmp_path / "st07.json"
    _ok(url, "export", "ST-07", "-o", str(export_file))
    document = json.loads(export_file.read_text())
    assert document["format"] == "exotwin.patient" and len(document["versions"]) == 1
    assert json.loads(_ok(url, "export", "ST-07"))["patient_id"] == document["patient_id"]
    other_url = f"sqlite:///{tmp_path / 'other.db'}"
    imported = _ok(other_url, "import", str(export_file), "--by", "dr.verdi")
    assert "imported patient ST-07" in imported and "version 2" in imported
    history = _ok(other_url, "show", "ST-07", "--history")
    assert "version   1" in history and "dr.bianchi" in history and "dr.verdi" in history
    assert _rows(tmp_path / "other.db") == (1, 2)
    assert _rows(path) == (1, 1)


def test_add_from_json_file_and_stdin(sqlite_db: tuple[str, Path], tmp_path: Path) -> None:
    url, path = sqlite_db
    profile = {"code": "J-1", "side": "left", "hand_length_mm": 175.0, "notes": "from file"}
    file = tmp_path / "p.json"
    file.write_text(json.dumps(profile))
    _ok(url, "add", "--json", str(file))
    _ok(url, "add", "--json", "-", stdin=json.dumps({**profile, "code": "J-2"}))
    assert [r["code"] for r in json.loads(_ok(url, "list", "--json"))] == ["J-1", "J-2"]
    assert _rows(path) == (2, 2)


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--hand-length-mm", "-185"], "hand_length_mm: -185 mm is outside the allowed range 120"),
        (["--hand-length-mm", "18500"], "120 to 260 mm"),
        (["--hand-length-mm", "nan"], "hand_length_mm: Input should be a finite number"),
        (["--hand-length-mm", "inf"], "finite number"),
        (["--hand-length-mm", "190", "--distal-mm", "0"], "phalanx_lengths.distal_mm"),
        (["--hand-length-mm", "abc"], "invalid float value"),
        (["--hand-length-mm", "190", "--ashworth", "5"], "invalid choice"),
    ],
)
def test_bad_flags_exit_2_with_field_and_range_and_store_nothing(
    sqlite_db: tuple[str, Path], args: list[str], expected: str
) -> None:
    url, path = sqlite_db
    err = _bad(url, "add", "--code", "B-1", "--side", "left", *args)
    assert expected in err
    assert _rows(path) == (0, 0)


@pytest.mark.parametrize(
    ("document", "expected"),
    [
        ('{"code": "B-1", "side": "left", "hand_length_mm": false}', "hand_length_mm"),
        ('{"code": "B-1", "side": "left", "hand_length_mm": NaN}', "finite"),
        ('{"code": "B-1", "side": "left", "hand_length_mm": 180, "name": "Jo"}', "name: Extra"),
        ('{"code": "B-1", "side": "left"', "Invalid JSON"),
        ('{"code": "Jo Rossi", "side": "left", "hand_length_mm": 180}', "clinic code"),
    ],
)
def test_bad_json_profile_exit_2_and_store_nothing(
    sqlite_db: tuple[str, Path], document: str, expected: str
) -> None:
    url, path = sqlite_db
    assert expected in _bad(url, "add", "--json", "-", stdin=document)
    assert _rows(path) == (0, 0)


def test_conflicts_and_missing_things_exit_2(sqlite_db: tuple[str, Path], tmp_path: Path) -> None:
    url, path = sqlite_db
    add = ["add", "--code", "D-1", "--side", "left", "--hand-length-mm", "180"]
    _ok(url, *add)
    assert "already has the clinic code 'D-1'" in _bad(url, *add)
    assert "missing --side, --hand-length-mm" in _bad(url, "add", "--code", "D-2")
    assert "does not exist" in _bad(url, "show", "NOPE")
    assert "version 9" in _bad(url, "show", "D-1", "--version", "9")
    assert "cannot read" in _bad(url, "import", str(tmp_path / "missing.json"))
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "exotwin.patient", "format_version": 1, "versions": [')
    assert "nothing was imported" in _bad(url, "import", str(broken))
    exported = _ok(url, "export", "D-1")
    assert "already stored" in _bad(url, "import", "-", stdin=exported)
    assert _rows(path) == (1, 1)


def test_unreachable_rom_is_reported_not_raised(sqlite_db: tuple[str, Path]) -> None:
    url, _ = sqlite_db
    profile = {
        "code": "R-1",
        "side": "left",
        "hand_length_mm": 185.0,
        "rom": {"mcp": {"min_deg": 88, "max_deg": 120}},
    }
    _ok(url, "add", "--json", "-", stdin=json.dumps(profile))
    err = _bad(url, "show", "R-1", "--fit")
    assert "cannot move it within the patient's passive range of motion" in err


def test_postgresql_via_environment_variable(pg_url: str) -> None:
    code = f"PG-{uuid.uuid4().hex[:6]}"
    _ok(pg_url, "add", "--code", code, "--side", "left", "--hand-length-mm", "200")
    assert code in _ok(pg_url, "list")
    assert "hand length 200 mm" in _ok(pg_url, "show", code)
    with psycopg.connect(
        PG_ADMIN_DSN.replace("dbname=test", f"dbname={pg_url.rsplit('/', 1)[1]}")
    ) as conn:
        count = conn.execute(
            "SELECT count(*) FROM patient_version v JOIN patient p ON p.id = v.patient_id "
            "WHERE p.code = %s",
            (code,),
        ).fetchone()[0]
    assert count == 1
