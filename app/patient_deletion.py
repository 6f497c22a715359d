"""Deleting a patient for good: its versions, session records, simulations and recordings.

Only an archived patient can be deleted (archive first, :func:`patients.store.archive_patient`),
and not while a live session runs for it. In one write transaction
(:func:`delete_patient`):

* the patient's ``simulation`` rows are deleted (``simulation.patient_id`` has no foreign key,
  so nothing in the schema would remove them; they hold the patient's fitted results);
* its ``session_record`` rows go with the ``patient`` row (``ON DELETE CASCADE``, revision
  0004); they are counted first for the audit entry;
* its ``patient_version`` rows and then the ``patient`` row are deleted;
* one ``patient.delete`` audit entry names the clinic code and what was removed.

Plans are not patient data (a plan has no patient; a session record's ``plan_id`` is
``ON DELETE SET NULL`` the other way round), so they stay. The audit log keeps its entries
about the patient (the id stays as text). After the commit the recording files under
``<data_dir>/recordings/<patient id>/`` are removed
(:func:`app.session_records.delete_patient_recordings`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlmodel import Session, col

from app.core import audit
from app.core.writes import begin_write, rows_matched
from app.models import LiveOwner, Simulation
from app.session_records import RECORDINGS_DIR, SessionRecord, delete_patient_recordings
from patients import store
from patients.tables import PatientRow, PatientVersionRow

__all__ = ["PatientDeleteRefused", "PatientDeleted", "delete_patient"]


class PatientDeleteRefused(Exception):
    """The patient cannot be deleted now (→ 409); the message names why and what to do."""


@dataclass(frozen=True)
class PatientDeleted:
    """What a patient's deletion removed."""

    patient_id: str
    code: str
    versions: int
    sessions: int
    simulations: int
    recordings: int


def delete_patient(
    session: Session,
    data_dir: Path,
    patient_id: str,
    user: Any,
    request: Any = None,
) -> PatientDeleted:
    """Delete an archived patient with its versions, session records, simulations and
    recording files, audited (``patient.delete``) in the same transaction.

    Args:
        session: A session without unsaved changes (it is committed).
        data_dir: The service's data dir (the recordings folder is under it).
        patient_id: The patient.
        user: Who deletes it (an admin; the caller checks the role).
        request: The HTTP request for the audit entry (``None``: none).

    Raises:
        PatientNotFound: No such patient.
        PatientDeleteRefused: The patient is not archived, or a live session runs for it.
    """
    begin_write(session)
    try:
        state = store.archive_state(session, patient_id)
        if state.archived_at is None:
            raise PatientDeleteRefused(
                f"patient {state.code} is not archived: archive it first "
                f"(POST /patients/{patient_id}/archive), then delete it"
            )
        live = session.get(LiveOwner, 1)
        if live is not None and live.owner and live.patient_id == patient_id:
            raise PatientDeleteRefused(
                f"a live session runs for patient {state.code}: stop it first"
            )

        def count(column: Any) -> int:
            return int(
                session.execute(sa.select(sa.func.count()).where(column == patient_id)).scalar_one()
            )

        sessions = count(col(SessionRecord.patient_id))
        versions = count(col(PatientVersionRow.patient_id))
        simulations = rows_matched(
            session.execute(sa.delete(Simulation).where(col(Simulation.patient_id) == patient_id))
        )
        session.execute(
            sa.delete(PatientVersionRow).where(col(PatientVersionRow.patient_id) == patient_id)
        )
        session.execute(sa.delete(PatientRow).where(col(PatientRow.id) == patient_id))
        left = count(col(SessionRecord.patient_id))
        if left:  # the cascade is the schema's; a database without it must not keep rows
            session.execute(
                sa.delete(SessionRecord).where(col(SessionRecord.patient_id) == patient_id)
            )
        folder = Path(data_dir) / RECORDINGS_DIR / patient_id
        files = sum(1 for p in folder.iterdir() if p.is_file()) if folder.is_dir() else 0
        audit.record(
            session,
            request,
            user,
            "patient.delete",
            patient_id=patient_id,
            detail=(
                f"patient {state.code} deleted: {versions} versions, {sessions} session records, "
                f"{int(simulations or 0)} simulations, {files} recording files"
            ),
            commit=False,
        )
        session.commit()
    except BaseException:
        session.rollback()
        raise
    removed = delete_patient_recordings(data_dir, patient_id)
    return PatientDeleted(
        patient_id=patient_id,
        code=state.code,
        versions=versions,
        sessions=sessions,
        simulations=int(simulations or 0),
        recordings=removed,
    )
