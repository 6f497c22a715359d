"""The live feed across worker processes: PostgreSQL ``LISTEN``/``NOTIFY``, ownership in the
database.

With ``exotwin serve --workers N`` on PostgreSQL a browser's feed (``GET
/mirror/live/stream``) may land on any worker, while the live session (the mirror and its
source thread) runs in exactly one of them. This module joins them without an extra service:

* **Ownership** lives in the table ``live_owner`` (one row, migration ``0005``):
  :meth:`LiveFeedBus.claim` takes the server's one live slot in a transaction that locks
  the row (``SELECT … FOR UPDATE``), so two workers starting a session at once get exactly
  one winner and the other a :class:`~app.live.sessions.LiveBusy` (409). The owner renews
  ``heartbeat_at`` every second; a slot whose heartbeat is older than :data:`STALE_S`
  (its worker was killed) is free again. Session ids come from the row too, so they are
  unique across workers.
* **The feed**: the owning worker publishes each new state (display rate, at most
  :data:`PUBLISH_HZ`) and a status every second with ``NOTIFY exotwin_live`` (JSON, well
  under PostgreSQL's 8000-byte payload limit); the session's info and planned overlay
  (larger) are written to the row and announced. Every worker ``LISTEN``\\ s on one
  connection of its own (a thread) and keeps the latest remote session, state and status,
  which its streams send exactly as local ones.
* **Stop** on a worker that does not own the session is sent to the owner as a targeted
  ``NOTIFY`` (``stop``); the caller waits until the slot is free.

SQLite has no ``LISTEN``/``NOTIFY`` and one file lock: the bus is off, and a SQLite server
runs the live mirror in a single worker (``exotwin serve`` with ``--workers 1``, the
default). Messages are JSON ``{"o": owner, "k": kind, "d": data}``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Engine, text

__all__ = ["CHANNEL", "PUBLISH_HZ", "STALE_S", "LiveFeedBus"]

log = logging.getLogger("exotwin.live.feed")

#: The ``NOTIFY`` channel.
CHANNEL = "exotwin_live"
#: Highest rate at which the owner publishes states, Hz (the page shows ≤ 60 Hz).
PUBLISH_HZ = 30.0
#: A live slot whose owner has not renewed its heartbeat for this long is free, s.
STALE_S = 5.0
_HEARTBEAT_S = 1.0
_MAX_NOTIFY_BYTES = 7900


def _dsn(engine: Engine) -> str:
    url = engine.url.render_as_string(hide_password=False)
    return url.replace("postgresql+psycopg://", "postgresql://", 1)


class LiveFeedBus:
    """One worker's end of the shared live feed (see the module doc).

    Args:
        engine: The app's engine; on anything but PostgreSQL the bus is off
            (:attr:`enabled` false) and every method is a no-op for a single worker.
        manager: The worker's :class:`~app.live.sessions.LiveManager`.
    """

    def __init__(self, engine: Engine, manager: Any) -> None:
        self.engine = engine
        self.manager = manager
        self.enabled = engine.dialect.name == "postgresql"
        self.identity = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self._lock = threading.Lock()
        #: latest remote ``{"session": info, "overlay": ...}`` (or None), state, status
        self.remote_session: dict[str, Any] | None = None
        self.remote_state: dict[str, Any] | None = None
        self.remote_status: dict[str, Any] | None = None
        self._owned_id: int | None = None
        self._published: tuple[int, float] | None = None
        self._announced: int | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.listening = threading.Event()

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start the listener and publisher threads (PostgreSQL only)."""
        if not self.enabled:
            return
        for target, name in ((self._listen, "listen"), (self._publish, "publish")):
            thread = threading.Thread(target=target, name=f"exotwin-live-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        try:
            self._refresh_remote_session()
        except Exception as error:  # e.g. not migrated yet: the listener retries
            log.warning("live feed: no live_owner row readable yet (%s)", error)

    def close(self) -> None:
        """Stop the threads and give the slot back if this worker holds it."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5)
        if self.enabled and self._owned_id is not None:
            with contextlib.suppress(Exception):
                self.release(self._owned_id)

    # -- ownership --------------------------------------------------------------------------
    def claim(self, patient_id: str) -> int:
        """Take the server's live slot for a new session.

        Returns:
            The new session's id (unique across workers).

        Raises:
            LiveBusy: Another worker runs a session (fresh heartbeat).
        """
        from app.live.sessions import LiveBusy

        if not self.enabled:
            raise RuntimeError("the live-feed bus is off (SQLite): use LiveManager alone")
        now = datetime.now(UTC)
        with self.engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO live_owner (slot, next_id) VALUES (1, 1) "
                    "ON CONFLICT (slot) DO NOTHING"
                )
            )
            row = conn.execute(
                text(
                    "SELECT owner, session_id, heartbeat_at, next_id FROM live_owner "
                    "WHERE slot = 1 FOR UPDATE"
                )
            ).one()
            owner, session_id, heartbeat, next_id = row
            fresh = heartbeat is not None and now - heartbeat < timedelta(seconds=STALE_S)
            if owner is not None and owner != self.identity and fresh:
                raise LiveBusy(
                    f"a live session is running (session {session_id}, in another worker); "
                    "stop it first (POST .../stop)"
                )
            conn.execute(
                text(
                    "UPDATE live_owner SET owner = :o, session_id = :s, patient_id = :p, "
                    "heartbeat_at = :t, session_json = NULL, next_id = :n WHERE slot = 1"
                ),
                {"o": self.identity, "s": next_id, "p": patient_id, "t": now, "n": next_id + 1},
            )
        with self._lock:
            self._owned_id = int(next_id)
            self._announced = None
        return int(next_id)

    def release(self, session_id: int | None = None) -> None:
        """Free the slot if this worker holds it (for ``session_id``, when given)."""
        if not self.enabled:
            return
        with self.engine.begin() as conn:
            done = conn.execute(
                text(
                    "UPDATE live_owner SET owner = NULL, heartbeat_at = NULL, "
                    "session_json = NULL WHERE slot = 1 AND owner = :o"
                    + ("" if session_id is None else " AND session_id = :s")
                ),
                {"o": self.identity, "s": session_id},
            ).rowcount
            if done:
                self._notify(conn, "session", None)
        with self._lock:
            if session_id is None or self._owned_id == session_id:
                self._owned_id = None

    def owner(self) -> tuple[str | None, int | None]:
        """``(owner, session_id)`` of a live (fresh) slot, else ``(None, None)``."""
        if not self.enabled:
            return None, None
        with self.engine.connect() as conn:
            row = conn.execute(
                text("SELECT owner, session_id, heartbeat_at FROM live_owner WHERE slot = 1")
            ).one_or_none()
        if row is None or row[0] is None or row[2] is None:
            return None, None
        if datetime.now(UTC) - row[2] >= timedelta(seconds=STALE_S):
            return None, None
        return row[0], row[1]

    def request_stop(self, timeout_s: float = 10.0) -> bool:
        """Ask the owning worker to stop its session; wait until the slot is free.

        Returns:
            Whether a session in another worker was stopped.
        """
        owner, _ = self.owner()
        if owner is None or owner == self.identity:
            return False
        with self.engine.begin() as conn:
            self._notify(conn, "stop", {"to": owner})
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.owner()[0] != owner:
                return True
            time.sleep(0.05)
        return False

    # -- remote view ------------------------------------------------------------------------
    def remote(self) -> tuple[dict[str, Any] | None, dict[str, Any] | None, dict | None]:
        """``(session event data, latest state, latest status)`` of a session running in
        another worker, or ``(None, None, None)``."""
        with self._lock:
            if self.remote_session is None:
                return None, None, None
            return self.remote_session, self.remote_state, self.remote_status

    # -- threads ----------------------------------------------------------------------------
    def _notify(self, conn: Any, kind: str, data: Any) -> None:
        message = json.dumps(
            {"o": self.identity, "k": kind, "d": data}, allow_nan=False, separators=(",", ":")
        )
        if len(message.encode()) > _MAX_NOTIFY_BYTES:
            log.warning("live feed: %s message of %d bytes not sent", kind, len(message))
            return
        conn.execute(text("SELECT pg_notify(:c, :m)"), {"c": CHANNEL, "m": message})

    def _refresh_remote_session(self) -> None:
        with self.engine.connect() as conn:
            row = conn.execute(
                text("SELECT owner, session_json, heartbeat_at FROM live_owner WHERE slot = 1")
            ).one_or_none()
        fresh = (
            row is not None
            and row[0] is not None
            and row[2] is not None
            and datetime.now(UTC) - row[2] < timedelta(seconds=STALE_S)
        )
        with self._lock:
            if fresh and row is not None and row[0] != self.identity and row[1]:
                self.remote_session = json.loads(row[1])
            else:
                self.remote_session = None
                self.remote_state = self.remote_status = None

    def _listen(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(_dsn(self.engine), autocommit=True) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.listening.set()
                    self._refresh_remote_session()
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=0.5):
                            self._handle(note.payload)
            except Exception as error:  # the database went away: retry
                self.listening.clear()
                log.warning("live feed: listener reconnects after %s", error)
                self._stop.wait(1.0)

    def _handle(self, payload: str) -> None:
        try:
            message = json.loads(payload)
        except ValueError:
            return
        sender, kind, data = message.get("o"), message.get("k"), message.get("d")
        if kind == "stop":
            if isinstance(data, dict) and data.get("to") == self.identity:
                threading.Thread(target=self.manager.stop, daemon=True).start()
            return
        if sender == self.identity:
            return
        if kind == "session":
            self._refresh_remote_session()
        elif kind == "state":
            with self._lock:
                self.remote_state = data
        elif kind == "status":
            with self._lock:
                self.remote_status = data

    def _publish(self) -> None:
        period = 1.0 / PUBLISH_HZ
        next_beat = 0.0
        while not self._stop.wait(period):
            try:
                self._publish_once(next_beat_due=time.monotonic() >= next_beat)
                if time.monotonic() >= next_beat:
                    next_beat = time.monotonic() + _HEARTBEAT_S
            except Exception as error:
                log.warning("live feed: publish failed: %s", error)
                self._stop.wait(1.0)

    def _publish_once(self, next_beat_due: bool) -> None:
        with self._lock:
            owned = self._owned_id
        if owned is None:
            return
        session = self.manager.current()
        if session is None or session.id != owned or not session.running:
            if session is not None and session.id == owned:
                self._send([("status", {"session": session.info(), "server_time": time.time()})])
                self.release(owned)  # finished: the slot is free for every worker
            elif not getattr(self.manager, "_starting", False):
                self.release(owned)  # stopped (or a failed start) here
            elif next_beat_due:
                self._send([], beat=True)  # still building the mirror: keep the claim
            return
        if self._announced != owned:
            info = session.info()
            overlay = session.overlay.to_dict() if session.overlay else None
            body = json.dumps({"session": info, "overlay": overlay}, allow_nan=False)
            with self.engine.begin() as conn:
                conn.execute(
                    text(
                        "UPDATE live_owner SET session_json = :j, heartbeat_at = :t "
                        "WHERE slot = 1 AND owner = :o"
                    ),
                    {"j": body, "t": datetime.now(UTC), "o": self.identity},
                )
                self._notify(conn, "session", None)
            self._announced = owned
        messages: list[tuple[str, Any]] = []
        entry = session.latest()
        if entry is not None and (owned, entry[0].stamp) != self._published:
            self._published = (owned, entry[0].stamp)
            messages.append(("state", session.payload(*entry)))
        if next_beat_due:
            messages.append(("status", {"session": session.info(), "server_time": time.time()}))
        self._send(messages, beat=next_beat_due)

    def _send(self, messages: list[tuple[str, Any]], beat: bool = False) -> None:
        if not messages and not beat:
            return
        with self.engine.begin() as conn:
            for kind, data in messages:
                self._notify(conn, kind, data)
            if beat:
                conn.execute(
                    text("UPDATE live_owner SET heartbeat_at = :t WHERE slot = 1 AND owner = :o"),
                    {"t": datetime.now(UTC), "o": self.identity},
                )
