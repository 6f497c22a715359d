"""Audit log: who read or changed which patient, plan or simulation, every refusal, and when.

The table ``audit_log`` is append-only: there is no route that edits or deletes an entry,
and database triggers (migration 0003) refuse ``UPDATE``/``DELETE`` on SQLite and
PostgreSQL alike. Changes write their entry in the same transaction as the change
(``commit=False`` inside the caller's write transaction), so no committed change exists
without its entry. Admins read it at ``GET /api/v1/utils/audit`` and export it as CSV or
JSON at ``GET /api/v1/utils/audit/export``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import queue
import threading
from typing import Any, Protocol

from fastapi import Request
from sqlmodel import Session

from app.core.guard import CONTROL_CHARS, json_safe
from app.core.writes import begin_write
from app.models import AuditLog, User, utcnow

__all__ = [
    "Actor",
    "ReadAuditBatcher",
    "at_commit",
    "entry_values",
    "record",
    "record_refusal",
    "safe_text",
    "unknown_username",
]


class Actor(Protocol):
    """Who acted: a :class:`app.models.User` or the lighter ``app.api.deps.Reader``."""

    @property
    def id(self) -> int | None: ...

    @property
    def username(self) -> str: ...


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


def entry_values(
    request: Request | None,
    user: Actor | None,
    action: str,
    *,
    patient_id: str | None = None,
    detail: str | None = None,
) -> dict[str, Any]:
    """The column values of one audit entry (as :func:`record` writes them)."""
    return {
        "at": utcnow(),
        "user_id": user.id if user is not None else None,
        "username": safe_text(user.username if user is not None else "?", 64) or "?",
        "action": action[:32],
        "patient_id": safe_text(patient_id, 64),
        "detail": safe_text(detail, 500) if detail else None,
        "client_ip": request.client.host if request is not None and request.client else None,
    }


class ReadAuditBatcher:
    """Group commit of *read* audit entries (``patient.read``): many concurrent reads share
    one multi-row ``INSERT`` and one commit instead of one transaction each.

    :meth:`record` returns only once the entry is committed (or raises), so no read is
    answered without its entry — the batch only shares the commit. Changes never come
    here: they write their entry in their own transaction (:func:`record`).

    Args:
        engine: The app's engine.
        max_batch: Most entries in one ``INSERT``.
    """

    def __init__(self, engine: Any, max_batch: int = 500) -> None:
        self.engine = engine
        self.max_batch = max_batch
        self._queue: queue.Queue[tuple[dict[str, Any], concurrent.futures.Future[None]] | None] = (
            queue.Queue()
        )
        self._thread = threading.Thread(target=self._run, name="exotwin-audit", daemon=True)
        self._thread.start()
        self.batches = 0

    def submit(self, values: dict[str, Any]) -> concurrent.futures.Future[None]:
        """Queue one entry (:func:`entry_values`); the future is done once it is committed
        (its exception is the database's error, if the batch failed)."""
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._queue.put((values, done))
        return done

    def record(self, values: dict[str, Any], timeout_s: float = 60.0) -> None:
        """Append one entry (:func:`entry_values`); wait until it is committed.

        Raises:
            RuntimeError: the entry was not committed within ``timeout_s``.
            Exception: the database's error, if the batch failed.
        """
        try:
            self.submit(values).result(timeout_s)
        except concurrent.futures.TimeoutError:
            raise RuntimeError(f"the audit entry was not written within {timeout_s:g} s") from None

    async def record_async(self, values: dict[str, Any], timeout_s: float = 60.0) -> None:
        """:meth:`record` for the event loop: waits without holding a worker thread (so a
        burst of reads does not keep the request threads waiting for the shared commit)."""
        try:
            await asyncio.wait_for(asyncio.wrap_future(self.submit(values)), timeout_s)
        except TimeoutError:
            raise RuntimeError(f"the audit entry was not written within {timeout_s:g} s") from None

    def close(self) -> None:
        """Write what is queued and stop the thread."""
        self._queue.put(None)
        self._thread.join(timeout=30)

    def _run(self) -> None:
        from sqlalchemy import insert

        table = AuditLog.__table__  # type: ignore[attr-defined]
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.max_batch:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    stop = True
                    break
                batch.append(more)
            error: BaseException | None = None
            try:
                with Session(self.engine) as session:
                    begin_write(session)
                    session.execute(insert(table), [item[0] for item in batch])
                    session.commit()
                self.batches += 1
            except BaseException as exc:  # every waiting read gets the error (500)
                error = exc
            for _, done in batch:
                if done.set_running_or_notify_cancel():  # False: its waiter gave up
                    if error is None:
                        done.set_result(None)
                    else:
                        done.set_exception(error)
            if stop:
                return
