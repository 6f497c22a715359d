"""Audit log: who read or changed which patient, and when (table ``auditlog``)."""

from __future__ import annotations

from fastapi import Request
from sqlmodel import Session

from app.core.writes import begin_write
from app.models import AuditLog, User

__all__ = ["record"]


def record(
    session: Session,
    request: Request | None,
    user: User | None,
    action: str,
    *,
    patient_id: str | None = None,
    detail: str | None = None,
    username: str | None = None,
    commit: bool = True,
) -> AuditLog:
    """Append one audit entry.

    Args:
        session: open database session.
        request: the HTTP request (for the client IP), or ``None`` (CLI).
        user: acting user, or ``None`` (e.g. a failed sign-in).
        action: short verb, e.g. ``patient.read``, ``patient.update``, ``simulation.run``.
        patient_id: the patient concerned, if any.
        detail: free text (≤ 500 characters, truncated).
        username: name to log when ``user`` is ``None``.
        commit: write and commit in a fresh immediate transaction; ``False`` adds the
            entry to the caller's (already begun) write transaction.
    """
    if commit:
        begin_write(session)
    entry = AuditLog(
        user_id=user.id if user is not None else None,
        username=(user.username if user is not None else (username or "?"))[:64],
        action=action[:32],
        patient_id=patient_id,
        detail=detail[:500] if detail else None,
        client_ip=(request.client.host if request is not None and request.client else None),
    )
    session.add(entry)
    if commit:
        session.commit()
    return entry
