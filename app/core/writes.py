"""Write transactions that cannot fail on a stale SQLite snapshot.

In WAL mode a read transaction that later writes fails at once ("database is locked") if
another connection committed in between. Every write of the service therefore ends the
open read transaction first and starts a fresh ``BEGIN IMMEDIATE`` one (it queues on the
write lock under the busy timeout instead). On PostgreSQL the option is ignored.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import CursorResult, Result
from sqlalchemy.orm import Session

__all__ = ["begin_write", "rows_matched"]


def begin_write(session: Session) -> None:
    """End any open (read) transaction of ``session`` and begin an immediate write one.

    Raises:
        ValueError: the session has unflushed ORM changes (commit them first).
    """
    if session.new or session.dirty or session.deleted:
        raise ValueError("the session has unsaved ORM changes; commit them first")
    if session.in_transaction():
        session.commit()
    session.connection(execution_options={"sqlite_begin": "IMMEDIATE"})


def rows_matched(result: Result[Any]) -> int:
    """Rows an UPDATE or DELETE matched, from its result (``Session.execute`` is typed to
    return a plain ``Result``; for these statements it is a ``CursorResult``).

    Raises:
        TypeError: ``result`` is not the result of an UPDATE or DELETE.
    """
    if not isinstance(result, CursorResult):
        raise TypeError(f"rows_matched needs an UPDATE/DELETE result, got {type(result).__name__}")
    return int(result.rowcount or 0)
