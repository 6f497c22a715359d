"""patients.store on real SQLite and the real PostgreSQL server (127.0.0.1:5432, db ``test``).

Every test that takes ``engine``/``db_url`` runs on both back ends. PostgreSQL being
unreachable is a failure (the session fixture errors), never a skip. Each test session
creates its own PostgreSQL database (dropped at the end) and each test its own schema.
"""

from __future__ import annotations

import json
import os
import random
import selectors
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import psycopg
import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import Engine, event
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlmodel import SQLModel

from app.core.db import make_engine, run_migrations
from patients.errors import DuplicatePatientCode, InvalidDocument, PatientNotFound, VersionConflict
from patients.model import PatientCreate, PatientUpdate
from patients.store import (
    count_patients,
    create_patient,
    export_patient,
    export_patient_json,
    get_patient,
    import_patient,
    list_patients,
    patient_history,
    resolve_patient_id,
    update_patient,
)

REPO = Path(__file__).resolve().parents[1]
PG_ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=test connect_timeout=5"


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def pg_database() -> Iterator[str]:
    """A fresh PostgreSQL database for this test session; dropped afterwards."""
    name = f"exotwin_patients_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield name
    finally:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _fresh_url(kind: str, request: pytest.FixtureRequest, tmp_path: Path, label: str) -> str:
    if kind == "sqlite":
        return f"sqlite:///{tmp_path / f'{label}.db'}"
    database = request.getfixturevalue("pg_database")
    schema = f"t_{uuid.uuid4().hex[:12]}"
    dsn = PG_ADMIN_DSN.replace("dbname=test", f"dbname={database}")
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
    return (
        f"postgresql+psycopg://postgres@127.0.0.1:5432/{database}?options=-csearch_path%3D{schema}"
    )


@pytest.fixture(params=["sqlite", "postgresql"])
def db_kind(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def db_url(db_kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    url = _fresh_url(db_kind, request, tmp_path, "exotwin")
    run_migrations(url)
    return url


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def other_url(db_kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    url = _fresh_url(db_kind, request, tmp_path, "other")
    run_migrations(url)
    return url


def _profile(code: str = "P-001", **changes: object) -> PatientCreate:
    return PatientCreate.model_validate(
        {"code": code, "side": "right", "hand_length_mm": 185.0, **changes}
    )


def _counts(engine: Engine) -> tuple[int, int]:
    with engine.connect() as conn:
        patients = conn.execute(sa.text("SELECT count(*) FROM patient")).scalar_one()
        versions = conn.execute(sa.text("SELECT count(*) FROM patient_version")).scalar_one()
    return patients, versions


def _snapshot(engine: Engine) -> list[tuple]:
    with engine.connect() as conn:
        heads = conn.execute(
            sa.text("SELECT id, code, current_version FROM patient ORDER BY id")
        ).all()
        versions = conn.execute(
            sa.text(
                "SELECT patient_id, version, changed_by FROM patient_version "
                "ORDER BY patient_id, version"
            )
        ).all()
    return [tuple(r) for r in heads] + [tuple(r) for r in versions]


# ---------------------------------------------------------------------------- basics
def test_migrations_are_idempotent_and_include_0001(db_url: str, engine: Engine) -> None:
    run_migrations(db_url)  # second time: nothing to do, no error
    with engine.connect() as conn:
        tables = set(sa.inspect(conn).get_table_names())
        head = conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalar_one()
    assert {"patient", "patient_version", "alembic_version"} <= tables
    assert head >= "0001"


def test_two_processes_migrating_a_fresh_database_at_once(
    db_kind: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    url = _fresh_url(db_kind, request, tmp_path, "race")
    code = "import sys; from app.core.db import run_migrations; run_migrations(sys.argv[1])"
    children = [_spawn(code, url) for _ in range(2)]
    for child in children:
        _, err = child.communicate(timeout=120)
        assert child.returncode == 0, err
    eng = make_engine(url)
    try:
        assert _counts(eng) == (0, 0)
    finally:
        eng.dispose()


def test_processes_opening_a_fresh_sqlite_file_at_the_same_instant(tmp_path: Path) -> None:
    # every connection switches the file to WAL; racing on a fresh file used to fail one of
    # them with "database is locked" (SQLite skips the busy handler there)
    code = (
        "import sys, time; from app.core.db import make_engine; e = make_engine(sys.argv[1]); "
        "time.sleep(max(0.0, float(sys.argv[2]) - time.time())); "
        "c = e.connect(); c.exec_driver_sql('SELECT 1'); c.close()"
    )
    for trial in range(5):
        url = f"sqlite:///{tmp_path / f'open{trial}.db'}"
        at = str(time.time() + 2.5)  # after every child has imported
        children = [_spawn(code, url, at) for _ in range(8)]
        for child in children:
            _, err = child.communicate(timeout=60)
            assert child.returncode == 0, err


def test_migration_0001_matches_the_table_definitions(engine: Engine) -> None:
    with engine.connect() as conn:
        diffs = compare_metadata(
            MigrationContext.configure(conn, opts={"compare_type": True}), SQLModel.metadata
        )
    ours = {"patient", "patient_version"}
    assert [d for d in diffs if _diff_table(d) in ours] == []


def _diff_table(diff: object) -> str | None:
    """Table name an Alembic autogenerate diff entry refers to."""
    if isinstance(diff, list):  # modify_* entries come grouped per column
        return _diff_table(diff[0])
    assert isinstance(diff, tuple)
    for part in diff[1:]:
        if isinstance(part, sa.Table):
            return part.name
        for attribute in ("table", "parent"):
            table = getattr(part, attribute, None)
            if isinstance(table, sa.Table):
                return table.name
    return diff[2] if len(diff) > 2 and isinstance(diff[2], str) else None


def test_create_and_get_round_trip(engine: Engine) -> None:
    created = create_patient(engine, _profile(notes="prefers mornings"), changed_by="dr.rossi")
    assert created.version == 1 and created.changed_by == "dr.rossi"
    again = get_patient(engine, created.id)
    assert again == created
    assert again.hand_length_mm == 185.0 and again.notes == "prefers mornings"
    assert again.phalanx_lengths_used_mm == pytest.approx((0.265 * 185, 0.143 * 185, 0.097 * 185))
    assert again.created_at.tzinfo is not None
    assert resolve_patient_id(engine, "P-001") == created.id
    assert resolve_patient_id(engine, created.id) == created.id
    assert [s.code for s in list_patients(engine)] == ["P-001"]
    create_patient(engine, _profile("A-000"), changed_by="dr.rossi")
    assert [s.code for s in list_patients(engine)] == ["A-000", "P-001"]
    assert [s.code for s in list_patients(engine, offset=1, limit=5)] == ["P-001"]
    assert count_patients(engine) == 2


def test_every_change_is_a_new_version_and_history_is_kept(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    for i, hl in enumerate((186.0, 187.0, 188.0), start=1):
        p = update_patient(
            engine,
            p.id,
            PatientUpdate(hand_length_mm=hl),
            expected_version=i,
            changed_by=f"user{i}",
            change_note=f"re-measured #{i}",
        )
        assert p.version == i + 1
    history = patient_history(engine, p.id)
    assert [v.version for v in history] == [1, 2, 3, 4]
    assert [v.hand_length_mm for v in history] == [185.0, 186.0, 187.0, 188.0]
    assert [v.changed_by for v in history] == ["a", "user1", "user2", "user3"]
    assert history[2].change_note == "re-measured #2"
    assert get_patient(engine, p.id, version=1).hand_length_mm == 185.0
    assert get_patient(engine, p.id).version == 4
    assert list_patients(engine)[0].version == 4
    assert _counts(engine) == (1, 4)


def test_stale_update_conflicts_and_writes_nothing(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    update_patient(engine, p.id, PatientUpdate(notes="x"), expected_version=1, changed_by="b")
    before = _snapshot(engine)
    with pytest.raises(VersionConflict) as info:
        update_patient(engine, p.id, PatientUpdate(notes="y"), expected_version=1, changed_by="c")
    assert info.value.current_version == 2 and "version 1" in str(info.value)
    with pytest.raises(VersionConflict):
        update_patient(engine, p.id, PatientUpdate(notes="y"), expected_version=7, changed_by="c")
    assert _snapshot(engine) == before
    with pytest.raises(PatientNotFound):
        update_patient(
            engine, str(uuid.uuid4()), PatientUpdate(), expected_version=1, changed_by="c"
        )


def test_not_found(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    with pytest.raises(PatientNotFound):
        get_patient(engine, str(uuid.uuid4()))
    with pytest.raises(PatientNotFound) as info:
        get_patient(engine, p.id, version=2)
    assert "version 2" in str(info.value)
    with pytest.raises(PatientNotFound):
        resolve_patient_id(engine, "NOPE")
    with pytest.raises(PatientNotFound):
        patient_history(engine, "nope")


def test_duplicate_code_refused_and_nothing_changes(engine: Engine) -> None:
    a = create_patient(engine, _profile("A"), changed_by="x")
    b = create_patient(engine, _profile("B"), changed_by="x")
    before = _snapshot(engine)
    with pytest.raises(DuplicatePatientCode):
        create_patient(engine, _profile("A"), changed_by="x")
    with pytest.raises(DuplicatePatientCode):
        update_patient(engine, b.id, PatientUpdate(code="A"), expected_version=1, changed_by="x")
    assert _snapshot(engine) == before
    renamed = update_patient(
        engine, a.id, PatientUpdate(code="A2"), expected_version=1, changed_by="x"
    )
    assert resolve_patient_id(engine, "A2") == a.id and renamed.code == "A2"


def test_bad_author_refused_and_nothing_changes(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    before = _snapshot(engine)
    for who in ("", "   ", "x" * 201):
        with pytest.raises(ValueError, match="changed_by"):
            update_patient(engine, p.id, PatientUpdate(), expected_version=1, changed_by=who)
        with pytest.raises(ValueError, match="changed_by"):
            create_patient(engine, _profile("Q"), changed_by=who)
    with pytest.raises(ValueError, match="expected_version"):
        update_patient(engine, p.id, PatientUpdate(), expected_version=True, changed_by="a")
    assert _snapshot(engine) == before


def test_session_bind_works_and_commits(engine: Engine) -> None:
    with Session(engine) as session:
        p = create_patient(session, _profile(), changed_by="svc")
        assert get_patient(session, p.id).version == 1  # read inside the same session
        p2 = update_patient(
            session, p.id, PatientUpdate(notes="n"), expected_version=1, changed_by="svc"
        )
        assert p2.version == 2
    assert get_patient(engine, p.id).notes == "n"  # committed, visible elsewhere


def test_database_enforces_version_uniqueness_and_foreign_keys(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    row = {"pid": p.id, "v": 1, "t": "2026-01-01T00:00:00+00:00", "d": "{}"}
    insert = sa.text(
        "INSERT INTO patient_version (patient_id, version, created_at, changed_by, "
        "schema_version, data) VALUES (:pid, :v, :t, 'x', 1, :d)"
    )
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(insert, row)  # (patient_id, version) already exists
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(insert, {**row, "pid": str(uuid.uuid4())})  # no such patient
    assert _counts(engine) == (1, 1)


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'x.db'}"
    run_migrations(url)
    eng = make_engine(url)
    with eng.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar_one() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar_one() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar_one() >= 1000
    eng.dispose()


# ---------------------------------------------------------------------------- concurrency
def test_two_threads_exactly_one_wins_each_round(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    rounds = 15
    outcomes: list[list[str]] = []
    for r in range(rounds):
        barrier = threading.Barrier(2)
        results: list[str] = []
        lock = threading.Lock()

        def writer(
            name: str,
            r: int = r,
            barrier: threading.Barrier = barrier,
            results: list[str] = results,
            lock: threading.Lock = lock,
        ) -> None:
            barrier.wait()
            try:
                update_patient(
                    engine,
                    p.id,
                    PatientUpdate(notes=f"{name} round {r}"),
                    expected_version=r + 1,
                    changed_by=name,
                )
                outcome = "won"
            except VersionConflict:
                outcome = "conflict"
            with lock:
                results.append(outcome)

        threads = [threading.Thread(target=writer, args=(n,)) for n in ("alice", "bob")]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        outcomes.append(sorted(results))
    assert outcomes == [["conflict", "won"]] * rounds
    history = patient_history(engine, p.id)
    assert [v.version for v in history] == list(range(1, rounds + 2))
    assert all(v.notes == f"{v.changed_by} round {v.version - 2}" for v in history[1:])
    assert _counts(engine) == (1, rounds + 1)


def test_overlapping_writer_waits_then_gets_conflict(engine: Engine) -> None:
    """Writer A is paused *inside* its transaction; B starts meanwhile and must lose."""
    p = create_patient(engine, _profile(), changed_by="a")
    inside, release = threading.Event(), threading.Event()
    a_thread: list[int] = []

    def pause(conn, cursor, statement, parameters, context, executemany) -> None:
        if a_thread and threading.get_ident() == a_thread[0] and statement.startswith("UPDATE"):
            inside.set()
            release.wait(10)

    b_entered = threading.Event()
    b_thread: list[int] = []
    order: list[str] = []  # A's commit and B's statements that must wait for it, in order

    def b_issues(conn, cursor, statement, parameters, context, executemany) -> None:
        if b_thread and threading.get_ident() == b_thread[0]:
            b_entered.set()

    def b_returns(conn, cursor, statement, parameters, context, executemany) -> None:
        mine = b_thread and threading.get_ident() == b_thread[0]
        if mine and statement.startswith(("BEGIN IMMEDIATE", "UPDATE")):
            order.append("B " + statement.split()[0])

    def a_commits(conn) -> None:
        if a_thread and threading.get_ident() == a_thread[0]:
            order.append("A COMMIT")

    event.listen(engine, "after_cursor_execute", pause)
    event.listen(engine, "before_cursor_execute", b_issues)
    event.listen(engine, "after_cursor_execute", b_returns)
    event.listen(engine, "commit", a_commits)
    results: dict[str, object] = {}

    def run(name: str) -> None:
        if name == "A":
            a_thread.append(threading.get_ident())
        else:
            b_thread.append(threading.get_ident())
        try:
            results[name] = update_patient(
                engine, p.id, PatientUpdate(notes=name), expected_version=1, changed_by=name
            ).version
        except VersionConflict as error:
            results[name] = error

    a = threading.Thread(target=run, args=("A",))
    a.start()
    assert inside.wait(10)
    b = threading.Thread(target=run, args=("B",))
    b.start()
    assert b_entered.wait(10)  # B is inside its write transaction while A holds the lock
    assert "B" not in results
    release.set()
    a.join(20)
    b.join(20)
    event.remove(engine, "after_cursor_execute", pause)
    event.remove(engine, "before_cursor_execute", b_issues)
    event.remove(engine, "after_cursor_execute", b_returns)
    event.remove(engine, "commit", a_commits)
    # B's lock-taking statement (SQLite BEGIN IMMEDIATE, PostgreSQL UPDATE) returned only
    # after A committed: B waited for A's lock
    assert order[0] == "A COMMIT" and len(order) >= 2, order
    assert results["A"] == 2
    assert isinstance(results["B"], VersionConflict)
    conflict = results["B"]  # lost at the conditional UPDATE: it names what it saw
    assert (conflict.patient_id, conflict.expected_version) == (p.id, 1)
    assert conflict.current_version == 2
    assert [v.changed_by for v in patient_history(engine, p.id)] == ["a", "A"]


_WRITER = r"""
import sys, time
from app.core.db import make_engine
from patients.errors import VersionConflict
from patients.model import PatientUpdate
from patients.store import update_patient
url, pid, who = sys.argv[1:4]
engine = make_engine(url)
with engine.connect():
    pass
print("ready", flush=True)
for line in sys.stdin:
    cmd = line.split()
    if cmd[0] == "quit":
        break
    expected, start = int(cmd[1]), float(cmd[2])
    while time.time() < start:
        pass
    try:
        p = update_patient(engine, pid, PatientUpdate(notes=who + " " + cmd[1]),
                           expected_version=expected, changed_by=who)
        print("won", p.version, flush=True)
    except VersionConflict as error:
        print("conflict", error.current_version, flush=True)
"""

_BURST = r"""
import sys
from app.core.db import make_engine
from patients.model import PatientUpdate
from patients.store import update_patient
url, pid, version = sys.argv[1], sys.argv[2], int(sys.argv[3])
engine = make_engine(url)
while True:
    p = update_patient(engine, pid, PatientUpdate(hand_length_mm=150.0 + (version % 50)),
                       expected_version=version, changed_by="burst")
    version = p.version
    print("committed", version, flush=True)
"""


def _spawn(code: str, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )


def _readline(proc: subprocess.Popen[str], timeout: float = 30.0) -> str:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout):
            raise AssertionError(f"child produced no output in {timeout} s")
    finally:
        sel.close()
    line = proc.stdout.readline()
    if not line:
        err = proc.stderr.read() if proc.stderr else ""
        raise AssertionError(f"child ended early:\n{err}")
    return line.strip()


def test_two_processes_exactly_one_wins_each_round(engine: Engine, db_url: str) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    children = [_spawn(_WRITER, db_url, p.id, who) for who in ("proc-a", "proc-b")]
    rounds = 8
    try:
        for child in children:
            assert _readline(child) == "ready"
        wins = 0
        for r in range(rounds):
            start = time.time() + 0.05
            for child in children:
                assert child.stdin is not None
                child.stdin.write(f"go {r + 1} {start}\n")
                child.stdin.flush()
            answers = sorted(_readline(child).split()[0] for child in children)
            assert answers == ["conflict", "won"], (r, answers)
            wins += 1
        for child in children:
            assert child.stdin is not None
            child.stdin.write("quit\n")
            child.stdin.flush()
            assert child.wait(30) == 0
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
            child.wait()
    history = patient_history(engine, p.id)
    assert [v.version for v in history] == list(range(1, rounds + 2))
    assert _counts(engine) == (1, 1 + wins)


def _sigkill_burst(engine: Engine, db_url: str, patient_id: str, version: int) -> list[int]:
    child = _spawn(_BURST, db_url, patient_id, str(version))
    reported: list[int] = []
    try:
        target = random.randint(15, 40)
        while len(reported) < target:
            reported.append(int(_readline(child, 60).split()[1]))
        time.sleep(random.uniform(0.0, 0.01))  # land somewhere inside a later transaction
        os.kill(child.pid, signal.SIGKILL)
        child.wait(30)
        assert child.returncode == -signal.SIGKILL
        assert child.stdout is not None
        reported += [int(line.split()[1]) for line in child.stdout.read().splitlines() if line]
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
    return reported


def test_sigkill_mid_burst_keeps_every_committed_version(
    engine: Engine, db_url: str, db_kind: str
) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    version = 1
    for _ in range(2):  # kill twice: the second burst starts from a recovered database
        reported = _sigkill_burst(engine, db_url, p.id, version)
        assert reported == list(range(version + 1, version + 1 + len(reported)))
        engine.dispose()
        if db_kind == "sqlite":
            path = sa.engine.make_url(db_url).database
            with sqlite3.connect(path) as raw:
                assert raw.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
                assert raw.execute("PRAGMA foreign_key_check").fetchall() == []
        history = patient_history(engine, p.id)
        numbers = [v.version for v in history]
        assert numbers == list(range(1, len(numbers) + 1))  # no gaps, nothing torn
        assert set(reported) <= set(numbers)  # every reported commit is there
        assert numbers[-1] - reported[-1] in (0, 1)  # at most one unreported commit
        head = get_patient(engine, p.id)
        assert head.version == numbers[-1]
        version = head.version


# ---------------------------------------------------------------------------- export/import
def test_export_import_round_trip(engine: Engine, other_url: str) -> None:
    p = create_patient(engine, _profile(ashworth="1+"), changed_by="a")
    update_patient(
        engine,
        p.id,
        PatientUpdate(rom={"pip": {"min_deg": 10, "max_deg": 80}}),
        expected_version=1,
        changed_by="b",
        change_note="measured ROM",
    )
    text = export_patient_json(engine, p.id)
    document = json.loads(text)
    assert document["format"] == "exotwin.patient" and document["format_version"] == 1
    assert [v["version"] for v in document["versions"]] == [1, 2]
    target = make_engine(other_url)
    try:
        imported = import_patient(target, text, changed_by="importer")
        assert imported.id == p.id and imported.version == 3
        assert imported.changed_by == "importer" and "imported" in (imported.change_note or "")
        old = patient_history(engine, p.id)
        new = patient_history(target, p.id)
        assert new[:2] == old
        assert new[2].rom == old[1].rom and new[2].ashworth == "1+"
        with pytest.raises(InvalidDocument, match="already stored"):
            import_patient(target, text, changed_by="importer")
        assert _counts(target) == (1, 3)
    finally:
        target.dispose()


def test_import_keeps_the_instant_of_offset_timestamps(engine: Engine) -> None:
    document = {
        "format": "exotwin.patient",
        "format_version": 1,
        "exported_at": "2026-12-12T22:00:00+02:00",
        "patient_id": str(uuid.uuid4()),
        "versions": [
            {
                "version": 1,
                "created_at": "2026-03-01T09:30:00+02:00",
                "changed_by": "dr.k",
                "change_note": None,
                "data": _profile("TZ-1").model_dump(mode="json"),
            }
        ],
    }
    imported = import_patient(engine, json.dumps(document), changed_by="x")
    first = get_patient(engine, imported.id, version=1)
    assert first.created_at.isoformat() == "2026-03-01T07:30:00+00:00"


def _broken_documents(good: dict) -> dict[str, str]:
    def variant(**changes: object) -> str:
        return json.dumps({**good, **changes})

    v1 = good["versions"][0]
    data = v1["data"]
    return {
        "not json": "this is not json",
        "truncated": json.dumps(good)[:-40],
        "empty": "",
        "wrong format": variant(format="something.else"),
        "future format version": variant(format_version=2),
        "no versions": variant(versions=[]),
        "version gap": variant(versions=[v1, {**v1, "version": 3}]),
        "bad id": variant(patient_id="robert'); DROP TABLE patient;--"),
        "false as a number": variant(versions=[{**v1, "data": {**data, "hand_length_mm": False}}]),
        "absurd length": variant(versions=[{**v1, "data": {**data, "hand_length_mm": -4}}]),
        "NaN": json.dumps(good).replace('"hand_length_mm": 185.0', '"hand_length_mm": NaN'),
        "unknown field": variant(versions=[{**v1, "data": {**data, "patient_name": "Jane"}}]),
        "unknown top field": variant(signature="x"),
        "naive timestamp": variant(exported_at="2026-12-12T10:00:00"),
    }


def test_broken_import_refused_and_nothing_changes(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a")
    good = export_patient(engine, p.id)
    good = {**good, "patient_id": str(uuid.uuid4())}
    good["versions"][0]["data"]["code"] = "P-NEW"
    before = _snapshot(engine)
    for label, text in _broken_documents(good).items():
        with pytest.raises(InvalidDocument) as info:
            import_patient(engine, text, changed_by="x")
        assert "nothing was imported" in str(info.value), label
        assert _snapshot(engine) == before, label
    # valid document but the clinic code is taken: refused, all or nothing
    taken = {**good}
    taken["versions"] = [
        {**good["versions"][0], "data": {**good["versions"][0]["data"], "code": "P-001"}}
    ]
    with pytest.raises(DuplicatePatientCode):
        import_patient(engine, json.dumps(taken), changed_by="x")
    assert _snapshot(engine) == before
    # and the good one goes in
    assert import_patient(engine, json.dumps(good), changed_by="x").code == "P-NEW"
    assert _counts(engine) == (2, 3)


# ---------------------------------------------------------------------------- exact answers
def test_change_notes_are_stored_and_bounded(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a", change_note="first visit")
    assert get_patient(engine, p.id).change_note == "first visit"
    longest = "n" * 500  # at most 500 characters: 500 is allowed
    p2 = update_patient(
        engine, p.id, PatientUpdate(), expected_version=1, changed_by="a", change_note=longest
    )
    assert get_patient(engine, p.id, version=2).change_note == longest and p2.version == 2
    before = _snapshot(engine)
    message = "change_note must be text of at most 500 characters"
    for bad in ("n" * 501, 42):
        with pytest.raises(ValueError) as info:
            update_patient(
                engine, p.id, PatientUpdate(), expected_version=2, changed_by="a", change_note=bad
            )
        assert str(info.value) == message
    with pytest.raises(ValueError) as info:
        update_patient(engine, p.id, PatientUpdate(), expected_version="2", changed_by="a")
    assert str(info.value) == "expected_version must be an integer version number"
    assert _snapshot(engine) == before


def test_errors_name_what_was_asked_for(engine: Engine) -> None:
    p = create_patient(engine, _profile("C-1"), changed_by="a")
    create_patient(engine, _profile("C-2"), changed_by="a")
    missing = str(uuid.uuid4())
    for call, key, version in (
        (lambda: resolve_patient_id(engine, "NOPE"), "NOPE", None),
        (lambda: get_patient(engine, missing), missing, None),
        (lambda: get_patient(engine, p.id, version=5), p.id, 5),
        (lambda: patient_history(engine, missing), missing, None),
        (
            lambda: update_patient(
                engine, missing, PatientUpdate(), expected_version=1, changed_by="a"
            ),
            missing,
            None,
        ),
    ):
        with pytest.raises(PatientNotFound) as info:
            call()
        assert (info.value.key, info.value.version) == (key, version)
    update_patient(engine, p.id, PatientUpdate(notes="x"), expected_version=1, changed_by="b")
    with pytest.raises(VersionConflict) as conflict:
        update_patient(engine, p.id, PatientUpdate(notes="y"), expected_version=1, changed_by="c")
    assert (conflict.value.patient_id, conflict.value.expected_version) == (p.id, 1)
    assert conflict.value.current_version == 2
    with pytest.raises(VersionConflict) as conflict:  # a version that was never stored
        update_patient(engine, p.id, PatientUpdate(notes="y"), expected_version=7, changed_by="c")
    assert (conflict.value.patient_id, conflict.value.expected_version) == (p.id, 7)
    assert conflict.value.current_version == 2
    with pytest.raises(DuplicatePatientCode) as duplicate:
        update_patient(engine, p.id, PatientUpdate(code="C-2"), expected_version=2, changed_by="c")
    assert duplicate.value.code == "C-2"
    with pytest.raises(DuplicatePatientCode) as duplicate:
        create_patient(engine, _profile("C-2"), changed_by="c")
    assert duplicate.value.code == "C-2"


def test_the_list_shows_each_patient_once_at_its_latest_version(engine: Engine) -> None:
    p = create_patient(engine, _profile("L-1"), changed_by="a")
    create_patient(engine, _profile("L-2"), changed_by="a")
    create_patient(engine, _profile("L-3"), changed_by="a")
    v2 = update_patient(
        engine, p.id, PatientUpdate(hand_length_mm=190.0), expected_version=1, changed_by="b"
    )
    listed = list_patients(engine)
    assert [(s.code, s.version) for s in listed] == [("L-1", 2), ("L-2", 1), ("L-3", 1)]
    first = listed[0]
    assert first.hand_length_mm == 190.0 and first.changed_by == "b"  # from version 2
    assert first.updated_at == v2.created_at  # the update moved the patient's updated_at
    assert [s.code for s in list_patients(engine, limit=1)] == ["L-1"]
    assert [s.code for s in list_patients(engine, offset=1, limit=1)] == ["L-2"]
    assert [s.code for s in list_patients(engine, offset=2)] == ["L-3"]


def test_export_text_is_indented_utf8_json(engine: Engine) -> None:
    p = create_patient(engine, _profile(notes="Überprüfung, 20° ROM"), changed_by="dr.müller")
    text = export_patient_json(engine, p.id)
    assert text.endswith("}\n") and not text.endswith("\n\n")
    assert '"changed_by": "dr.müller"' in text and "Überprüfung, 20° ROM" in text  # not \u00fc
    lines = text.splitlines()
    assert lines[0] == "{" and lines[1].startswith('  "format": ')  # two-space indent
    assert any(line.startswith('      "version": 1') for line in lines)  # three levels deep
    assert json.loads(text)["versions"][0]["data"]["notes"] == "Überprüfung, 20° ROM"


def test_import_from_a_parsed_document_and_its_refusals_in_words(
    engine: Engine, other_url: str
) -> None:
    p = create_patient(engine, _profile("I-1"), changed_by="a")
    document = export_patient(engine, p.id)
    target = make_engine(other_url)
    try:
        imported = import_patient(target, document, changed_by="importer")  # a Mapping
        assert imported.id == p.id and imported.version == 2 and imported.code == "I-1"
        with pytest.raises(InvalidDocument) as info:
            import_patient(target, document, changed_by="importer")
        assert str(info.value) == (
            f"patient {p.id} is already stored; nothing was imported "
            "(export it from here, or import into another database)"
        )
        with pytest.raises(InvalidDocument) as info:
            import_patient(target, {**document, "format": "other"}, changed_by="importer")
        assert str(info.value).startswith(
            "the file is not a valid exotwin patient document; nothing was imported:\n"
        )
        clash = {**document, "patient_id": str(uuid.uuid4())}
        with pytest.raises(DuplicatePatientCode) as duplicate:
            import_patient(target, clash, changed_by="importer")
        assert duplicate.value.code == "I-1"
    finally:
        target.dispose()


def test_authors_up_to_200_characters_and_the_refusal_text(engine: Engine) -> None:
    p = create_patient(engine, _profile(), changed_by="a" * 200)
    assert p.changed_by == "a" * 200
    with pytest.raises(ValueError) as info:
        create_patient(engine, _profile("Q"), changed_by="a" * 201)
    assert str(info.value) == "changed_by must name who makes the change (1 to 200 characters)"


def test_stored_versions_carry_their_plausibility_warnings(engine: Engine) -> None:
    p = create_patient(engine, _profile(hand_length_mm=250.0), changed_by="a")
    stored = get_patient(engine, p.id)
    assert stored.warnings == p.warnings
    assert len(stored.warnings) == 1 and "hand length 250 mm" in stored.warnings[0]


def test_times_come_back_in_utc_whatever_the_local_zone(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    # SQLite hands back naive UTC, PostgreSQL an aware time: both are the same instant, in
    # UTC, even when the server's local zone is not UTC
    monkeypatch.setenv("TZ", "America/New_York")
    time.tzset()
    try:
        p = create_patient(engine, _profile(), changed_by="a")
        stored = get_patient(engine, p.id)
        assert stored.created_at == p.created_at
        assert stored.created_at.utcoffset() == timedelta(0)
        assert list_patients(engine)[0].updated_at.utcoffset() == timedelta(0)
    finally:
        monkeypatch.undo()
        time.tzset()
