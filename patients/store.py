"""Versioned storage of patient profiles (SQLite or PostgreSQL, through SQLAlchemy 2).

Every change writes a new row of ``patient_version``; nothing stored is overwritten or
deleted. An update names the version it is based on (``expected_version``); if another
writer saved first, :class:`patients.errors.VersionConflict` is raised and nothing is
written: the ``patient.current_version`` pointer is moved with a conditional
``UPDATE … WHERE current_version = expected`` inside the same transaction as the insert of
the new version, and ``(patient_id, version)`` is the primary key, so of two concurrent
writers exactly one wins on SQLite (writes take the write lock first: ``BEGIN IMMEDIATE``)
and on PostgreSQL (the second ``UPDATE`` waits for the first's row lock and then finds
the version moved).

Every function takes ``bind``: an :class:`sqlalchemy.Engine` (each call runs in its own
transaction) or an open :class:`sqlalchemy.orm.Session`. A writing call commits the
session it is given (one call = one transaction); the session must have no pending ORM
changes. Create the schema first with :func:`app.core.db.run_migrations`.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any, cast

import sqlalchemy as sa
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from patients.anthropometry import phalanx_lengths_mm
from patients.document import FORMAT, FORMAT_VERSION, PatientDocument
from patients.errors import (
    DuplicatePatientCode,
    InvalidDocument,
    PatientNotFound,
    VersionConflict,
)
from patients.model import (
    PatientData,
    PatientPublic,
    PatientSummary,
    PatientUpdate,
    describe_validation_error,
)
from patients.tables import SCHEMA_VERSION, PatientRow, PatientVersionRow

__all__ = [
    "Bind",
    "PatientArchiveState",
    "archive_patient",
    "archive_state",
    "count_patients",
    "create_patient",
    "export_patient",
    "export_patient_json",
    "get_patient",
    "import_patient",
    "list_patients",
    "patient_history",
    "resolve_patient_id",
    "update_patient",
]

Bind = Engine | Session

_P = PatientRow.__table__  # type: ignore[attr-defined]
_V = PatientVersionRow.__table__  # type: ignore[attr-defined]


def _now() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime) -> datetime:
    """UTC-aware datetime (SQLite hands back naive UTC; PostgreSQL the session's zone)."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _actor(changed_by: str) -> str:
    if not isinstance(changed_by, str) or not changed_by.strip() or len(changed_by) > 200:
        raise ValueError("changed_by must name who makes the change (1 to 200 characters)")
    return changed_by.strip()


def _note(change_note: str | None) -> str | None:
    if change_note is not None and (not isinstance(change_note, str) or len(change_note) > 500):
        raise ValueError("change_note must be text of at most 500 characters")
    return change_note


@contextmanager
def _reading(bind: Bind) -> Iterator[Session]:
    if isinstance(bind, Session):
        yield bind
        return
    with Session(bind) as session:
        yield session


@contextmanager
def _writing(bind: Bind) -> Iterator[Session]:
    """One write transaction (``BEGIN IMMEDIATE`` on SQLite), committed on success."""
    own = not isinstance(bind, Session)
    session = bind if isinstance(bind, Session) else Session(bind)
    try:
        if not own:
            if session.new or session.dirty or session.deleted:
                raise ValueError("the session has unsaved ORM changes; commit them first")
            if session.in_transaction():
                session.commit()  # end a read-only transaction (its snapshot may be stale)
        session.connection(execution_options={"sqlite_begin": "IMMEDIATE"})
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise
    finally:
        if own:
            session.close()


def _is_code_violation(exc: IntegrityError) -> bool:
    text = str(exc.orig)
    return "uq_patient_code" in text or "patient.code" in text


def _to_public(patient_id: str, row: Mapping[Any, Any]) -> PatientPublic:
    data = PatientData.model_validate(row["data"])
    return PatientPublic(
        **dict(data),
        id=patient_id,
        version=row["version"],
        created_at=_aware(row["created_at"]),
        changed_by=row["changed_by"],
        change_note=row["change_note"],
        phalanx_lengths_used_mm=phalanx_lengths_mm(data),
        warnings=data.plausibility_warnings(),
    )


def _version_values(
    patient_id: str,
    version: int,
    data: PatientData,
    changed_by: str,
    change_note: str | None,
    created_at: datetime,
) -> dict[str, Any]:
    return {
        "patient_id": patient_id,
        "version": version,
        "created_at": _aware(created_at),
        "changed_by": changed_by,
        "change_note": change_note,
        "schema_version": SCHEMA_VERSION,
        "data": data.model_dump(mode="json"),
    }


def _current_version(session: Session, patient_id: str) -> int | None:
    return session.execute(
        sa.select(_P.c.current_version).where(_P.c.id == patient_id)
    ).scalar_one_or_none()


def create_patient(
    bind: Bind,
    data: PatientData,
    *,
    changed_by: str,
    change_note: str | None = None,
) -> PatientPublic:
    """Store a new patient as version 1.

    Args:
        bind: Engine or Session.
        data: The validated profile (:class:`patients.model.PatientCreate`).
        changed_by: Who creates it (the clinician's user name).
        change_note: Optional reason.

    Returns:
        The stored version 1.

    Raises:
        DuplicatePatientCode: The clinic code is taken.
    """
    actor, note = _actor(changed_by), _note(change_note)
    data = PatientData.model_validate(data.model_dump(mode="python"))
    patient_id = str(uuid.uuid4())
    now = _now()
    values = _version_values(patient_id, 1, data, actor, note, now)
    try:
        with _writing(bind) as session:
            session.execute(
                sa.insert(_P).values(
                    id=patient_id,
                    code=data.code,
                    current_version=1,
                    created_at=now,
                    updated_at=now,
                )
            )
            session.execute(sa.insert(_V).values(**values))
    except IntegrityError as exc:
        if _is_code_violation(exc):
            raise DuplicatePatientCode(data.code) from None
        raise
    return _to_public(patient_id, values)


def resolve_patient_id(bind: Bind, key: str) -> str:
    """The patient id for ``key``, which is either a patient id or a clinic code.

    Raises:
        PatientNotFound: Neither matches.
    """
    with _reading(bind) as session:
        found = session.execute(
            sa.select(_P.c.id).where(sa.or_(_P.c.id == key, _P.c.code == key))
        ).scalar_one_or_none()
    if found is None:
        raise PatientNotFound(key)
    return found


def get_patient(bind: Bind, patient_id: str, version: int | None = None) -> PatientPublic:
    """One version of a patient (the latest when ``version`` is ``None``).

    Raises:
        PatientNotFound: No such patient or version.
    """
    with _reading(bind) as session:
        query = sa.select(_V).where(_V.c.patient_id == patient_id)
        if version is None:
            query = query.join(_P, _P.c.id == _V.c.patient_id).where(
                _V.c.version == _P.c.current_version
            )
        else:
            query = query.where(_V.c.version == version)
        row = session.execute(query).mappings().one_or_none()
    if row is None:
        raise PatientNotFound(patient_id, version)
    return _to_public(patient_id, row)


def patient_history(bind: Bind, patient_id: str) -> list[PatientPublic]:
    """Every stored version of a patient, oldest first.

    Raises:
        PatientNotFound: No such patient.
    """
    with _reading(bind) as session:
        rows = (
            session.execute(
                sa.select(_V).where(_V.c.patient_id == patient_id).order_by(_V.c.version)
            )
            .mappings()
            .all()
        )
    if not rows:
        raise PatientNotFound(patient_id)
    return [_to_public(patient_id, row) for row in rows]


def _archived_filter(archived: bool | None) -> Any:
    if archived is None:
        return sa.true()
    return _P.c.archived_at.is_not(None) if archived else _P.c.archived_at.is_(None)


def list_patients(
    bind: Bind, *, offset: int = 0, limit: int | None = None, archived: bool | None = False
) -> list[PatientSummary]:
    """The latest version of every patient, ordered by clinic code.

    Args:
        bind: Engine or Session.
        offset: Rows to skip.
        limit: At most this many rows (all when ``None``).
        archived: ``False`` (default) the active patients only, ``True`` the archived ones,
            ``None`` both.
    """
    first = _V.alias("first_version")
    query = (
        sa.select(
            _P.c.id,
            _P.c.code,
            _P.c.current_version,
            _P.c.updated_at,
            _P.c.archived_at,
            _V.c.changed_by,
            _V.c.data,
            first.c.changed_by.label("created_by"),
        )
        .join(_V, sa.and_(_V.c.patient_id == _P.c.id, _V.c.version == _P.c.current_version))
        .join(first, sa.and_(first.c.patient_id == _P.c.id, first.c.version == 1))
        .where(_archived_filter(archived))
        .order_by(_P.c.code)
        .offset(offset)
    )
    if limit is not None:
        query = query.limit(limit)
    with _reading(bind) as session:
        rows = session.execute(query).mappings().all()
    return [
        PatientSummary(
            id=row["id"],
            code=row["code"],
            side=row["data"]["side"],
            finger=row["data"]["finger"],
            hand_length_mm=row["data"]["hand_length_mm"],
            version=row["current_version"],
            updated_at=_aware(row["updated_at"]),
            changed_by=row["changed_by"],
            archived_at=None if row["archived_at"] is None else _aware(row["archived_at"]),
            created_by=row["created_by"],
        )
        for row in rows
    ]


def count_patients(bind: Bind, *, archived: bool | None = None) -> int:
    """Number of stored patients (``archived`` as in :func:`list_patients`; all by default)."""
    query = sa.select(sa.func.count()).select_from(_P).where(_archived_filter(archived))
    with _reading(bind) as session:
        return int(session.execute(query).scalar_one())


class PatientArchiveState(BaseModel):
    """Whether a patient is archived, who created it (its owner) and who archived it."""

    model_config = ConfigDict(frozen=True)

    id: str
    code: str
    created_by: str = Field(description="who saved version 1 (the patient's owner)")
    archived_at: datetime | None = Field(description="UTC; None = active")
    archived_by: str | None = None


def _archive_state(session: Session, patient_id: str, lock: bool = False) -> PatientArchiveState:
    query = (
        sa.select(_P.c.id, _P.c.code, _P.c.archived_at, _P.c.archived_by, _V.c.changed_by)
        .join(_V, sa.and_(_V.c.patient_id == _P.c.id, _V.c.version == 1))
        .where(_P.c.id == patient_id)
    )
    if lock:
        query = query.with_for_update(of=_P)
    row = session.execute(query).mappings().one_or_none()
    if row is None:
        raise PatientNotFound(patient_id)
    return PatientArchiveState(
        id=row["id"],
        code=row["code"],
        created_by=row["changed_by"],
        archived_at=None if row["archived_at"] is None else _aware(row["archived_at"]),
        archived_by=row["archived_by"],
    )


def archive_state(bind: Bind, patient_id: str) -> PatientArchiveState:
    """Whether ``patient_id`` is archived, and its owner.

    Raises:
        PatientNotFound: No such patient.
    """
    with _reading(bind) as session:
        return _archive_state(session, patient_id)


def archive_patient(
    bind: Bind,
    patient_id: str,
    *,
    archived: bool,
    changed_by: str,
) -> PatientArchiveState:
    """Archive (``archived=True``) or restore a patient, in one write transaction.

    Nothing stored is deleted: the versions stay; the patient leaves (or rejoins) the default
    list of :func:`list_patients`. Archiving an archived patient (or restoring an active one)
    changes nothing and returns the state.

    Args:
        bind: Engine or Session (a session is committed, as by every writing call).
        patient_id: The patient.
        archived: The new state.
        changed_by: Who archives or restores it.

    Raises:
        PatientNotFound: No such patient.
    """
    actor = _actor(changed_by)
    with _writing(bind) as session:
        state = _archive_state(session, patient_id, lock=True)
        if (state.archived_at is not None) == archived:
            return state
        now = _now()
        session.execute(
            sa.update(_P)
            .where(_P.c.id == patient_id)
            .values(
                archived_at=now if archived else None,
                archived_by=actor if archived else None,
            )
        )
        return state.model_copy(
            update={
                "archived_at": now if archived else None,
                "archived_by": actor if archived else None,
            }
        )


def update_patient(
    bind: Bind,
    patient_id: str,
    changes: PatientUpdate,
    *,
    expected_version: int,
    changed_by: str,
    change_note: str | None = None,
) -> PatientPublic:
    """Save a change as a new version, if ``expected_version`` is still the latest.

    Args:
        bind: Engine or Session.
        patient_id: The patient.
        changes: The fields to change.
        expected_version: The version the change is based on (what the user saw).
        changed_by: Who makes the change.
        change_note: Optional reason.

    Returns:
        The new version (``expected_version + 1``).

    Raises:
        PatientNotFound: No such patient.
        VersionConflict: Someone saved another version first; nothing was written.
        DuplicatePatientCode: The new clinic code is taken.
    """
    actor, note = _actor(changed_by), _note(change_note)
    if isinstance(expected_version, bool) or not isinstance(expected_version, int):
        raise ValueError("expected_version must be an integer version number")
    new_version = expected_version + 1
    try:
        with _writing(bind) as session:
            now = _now()
            base = session.execute(
                sa.select(_V.c.data).where(
                    _V.c.patient_id == patient_id, _V.c.version == expected_version
                )
            ).scalar_one_or_none()
            if base is None:
                current = _current_version(session, patient_id)
                if current is None:
                    raise PatientNotFound(patient_id)
                raise VersionConflict(patient_id, expected_version, current)
            data = changes.apply_to(PatientData.model_validate(base))
            moved = cast(
                "sa.CursorResult[Any]",
                session.execute(
                    sa.update(_P)
                    .where(_P.c.id == patient_id, _P.c.current_version == expected_version)
                    .values(current_version=new_version, code=data.code, updated_at=now)
                ),
            )
            if moved.rowcount != 1:
                raise VersionConflict(
                    patient_id, expected_version, _current_version(session, patient_id)
                )
            values = _version_values(patient_id, new_version, data, actor, note, now)
            session.execute(sa.insert(_V).values(**values))
    except IntegrityError as exc:
        if _is_code_violation(exc):
            raise DuplicatePatientCode(changes.code or "?") from None
        raise VersionConflict(patient_id, expected_version, None) from None
    return _to_public(patient_id, values)


def export_patient(bind: Bind, patient_id: str) -> dict[str, Any]:
    """The export document of a patient (every version), ready for :func:`json.dumps`.

    Raises:
        PatientNotFound: No such patient.
    """
    versions = patient_history(bind, patient_id)
    document = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "exported_at": _now().isoformat(),
        "patient_id": patient_id,
        "versions": [
            {
                "version": v.version,
                "created_at": v.created_at.isoformat(),
                "changed_by": v.changed_by,
                "change_note": v.change_note,
                "data": _data_of(v),
            }
            for v in versions
        ],
    }
    return document


def _data_of(public: PatientPublic) -> dict[str, Any]:
    fields = PatientData.model_fields
    return {k: v for k, v in public.model_dump(mode="json").items() if k in fields}


def export_patient_json(bind: Bind, patient_id: str) -> str:
    """:func:`export_patient` as indented JSON text."""
    return json.dumps(export_patient(bind, patient_id), indent=2, ensure_ascii=False) + "\n"


def import_patient(
    bind: Bind, document: str | bytes | Mapping[str, Any], *, changed_by: str
) -> PatientPublic:
    """Import an exported patient with its whole history; all or nothing.

    The versions of the file are stored as they were (same id, numbers, authors and
    times) and one more version records the import itself (``changed_by``).

    Args:
        bind: Engine or Session.
        document: The JSON text (or the parsed document).
        changed_by: Who imports it.

    Returns:
        The stored latest version (the import record).

    Raises:
        InvalidDocument: The file is not a valid patient document, or the patient is
            already stored; nothing was changed.
        DuplicatePatientCode: Another patient uses the clinic code; nothing was changed.
    """
    actor = _actor(changed_by)
    try:
        if isinstance(document, str | bytes):
            doc = PatientDocument.model_validate_json(document)
        else:
            doc = PatientDocument.model_validate(dict(document))
    except ValidationError as exc:
        raise InvalidDocument(
            "the file is not a valid exotwin patient document; nothing was imported:\n"
            + describe_validation_error(exc)
        ) from None
    patient_id = doc.patient_id
    last = doc.versions[-1]
    now = _now()
    rows = [
        _version_values(patient_id, v.version, v.data, v.changed_by, v.change_note, v.created_at)
        for v in doc.versions
    ]
    note = f"imported from a file exported at {doc.exported_at.isoformat()}"
    rows.append(_version_values(patient_id, last.version + 1, last.data, actor, note, now))
    try:
        with _writing(bind) as session:
            if _current_version(session, patient_id) is not None:
                raise InvalidDocument(
                    f"patient {patient_id} is already stored; nothing was imported "
                    "(export it from here, or import into another database)"
                )
            session.execute(
                sa.insert(_P).values(
                    id=patient_id,
                    code=last.data.code,
                    current_version=len(rows),
                    created_at=_aware(doc.versions[0].created_at),
                    updated_at=now,
                )
            )
            session.execute(sa.insert(_V), rows)
    except IntegrityError as exc:
        if _is_code_violation(exc):
            raise DuplicatePatientCode(last.data.code) from None
        raise
    return _to_public(patient_id, rows[-1])
