"""Audit log: who read or changed which patient, plan or simulation, every refusal, and when.

The table ``audit_log`` is append-only: there is no route that edits or deletes an entry,
and database triggers (migration 0003) refuse ``UPDATE``/``DELETE`` on SQLite and
PostgreSQL alike. Changes write their entry in the same transaction as the change
(``commit=False`` inside the caller's write transaction), so no committed change exists
without its entry. Admins read it at ``GET /api/v1/utils/audit`` and export it as CSV or
JSON at ``GET /api/v1/utils/audit/export``.
"""

from __future__ import annotations

import hashlib
from typing import Any

from fastapi import Request
from sqlmodel import Session

from app.core.guard import CONTROL_CHARS, json_safe
from app.core.writes import begin_write
from app.models import AuditLog, User

__all__ = ["at_commit", "record", "record_refusal", "safe_text", "unknown_username"]


def safe_text(value: str | None, limit: int) -> str | None:
    """``value`` printable and JSON-safe (controls and lone surrogates escaped), truncated."""
    if value is None:
        return None
    text = str(json_safe(value))
    text = CONTROL_CHARS.sub(lambda m: f"\\x{ord(m.group()):02x}", text)
    return text[:limit]


def unknown_username(typed: str) -> str:
    """How a failed sign-in for a username that does not exist is logged: never the typed
    text (it may be a password typed in the wrong field), only a short digest."""
    return (
        "unknown:"
        + hashlib.sha256(typed.strip().lower().encode("utf-8", "replace")).hexdigest()[:12]
    )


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
        action: short verb, e.g. ``patient.read``, ``plan.delete``, ``denied.403``.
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
        username=safe_text(user.username if user is not None else (username or "?"), 64) or "?",
        action=action[:32],
        patient_id=safe_text(patient_id, 64),
        detail=safe_text(detail, 500) if detail else None,
        client_ip=(request.client.host if request is not None and request.client else None),
    )
    session.add(entry)
    if commit:
        session.commit()
    return entry


def record_refusal(engine: Any, request: Request | None, status: int, reason: str) -> None:
    """Append a ``denied.<status>`` entry (403, 404, 429, CSRF, cross-origin, too large) in a
    transaction of its own; the acting user is the one the request signed in as, if any."""
    user = getattr(request.state, "user", None) if request is not None else None
    path = request.url.path if request is not None else "?"
    method = request.method if request is not None else "?"
    with Session(engine, expire_on_commit=False) as session:
        record(
            session,
            request,
            user,
            f"denied.{status}",
            username=None if user is not None else "anonymous",
            detail=f"{method} {path}: {reason}",
        )


def at_commit(
    session: Session,
    request: Request | None,
    user: User | None,
    action: str,
    *,
    patient_id: str | None = None,
    detail: str | None = None,
    resolve_patient: Any = None,
) -> None:
    """Add the entry to whatever transaction ``session`` commits next (e.g. one that
    :mod:`patients.store` opens and commits itself), so the change and its entry are one
    transaction. ``resolve_patient(session)`` may find the patient id inside it."""
    from sqlalchemy import event

    def _add(sess: Session) -> None:
        pid = patient_id if resolve_patient is None else resolve_patient(sess)
        record(sess, request, user, action, patient_id=pid, detail=detail, commit=False)

    event.listen(session, "before_commit", _add, once=True)
