"""Password hashing, session tokens and the sign-in rate limiter.

* Passwords are hashed with **argon2id** (``argon2-cffi``, memory-hard; its default
  parameters: 64 MiB, 3 passes, 4 lanes). Hashes are re-computed on sign-in when the
  parameters change (:func:`needs_rehash`).
* A sign-in creates a server-side session: a random 256-bit token that the client holds
  either as an ``HttpOnly; SameSite=Strict`` cookie (the browser page) or as a bearer token
  (API clients). Only the SHA-256 of the token is stored, so a database leak does not leak
  live sessions. Sessions expire after ``Settings.session_ttl_minutes``.
* Cookie-authenticated requests that change state must also carry the session's CSRF token
  in the ``X-CSRF-Token`` header (synchroniser token; bearer requests are not exposed to
  CSRF because browsers never attach them on their own).
* Failed sign-ins are rate-limited per (username, client IP) in a sliding window kept in
  the database (:class:`DbLoginLimiter`, table ``login_attempt``): atomic (an attempt is
  counted *before* its password is checked, under a write lock), shared by every worker
  process, and kept across restarts.
* Sign-in hashing runs on its own small thread pool (:class:`PasswordHashPool`) with a
  bounded queue, so a burst of sign-ins (64 MiB of argon2 memory each) cannot starve the
  rest of the API; past the queue the answer is 503 with ``Retry-After``.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import secrets
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from typing import Any

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

__all__ = [
    "CSRF_HEADER",
    "SESSION_COOKIE",
    "DbLoginLimiter",
    "HashQueueFull",
    "LoginRateLimiter",
    "PasswordHashPool",
    "constant_time_equal",
    "dummy_verify",
    "hash_password",
    "hash_token",
    "needs_rehash",
    "new_token",
    "verify_password",
]

#: Name of the session cookie set by ``POST /api/v1/login``.
SESSION_COOKIE = "exotwin_session"
#: Header carrying the CSRF token on cookie-authenticated unsafe requests.
CSRF_HEADER = "X-CSRF-Token"

_hasher = PasswordHasher()
_DUMMY_HASH = _hasher.hash("exotwin-dummy-password")


def hash_password(password: str) -> str:
    """Hash ``password`` with argon2id; returns the PHC-format string."""
    return _hasher.hash(password)


def verify_password(password: str, password_hash: str) -> bool:
    """Check ``password`` against an argon2 hash (``False`` on mismatch or bad hash)."""
    try:
        return _hasher.verify(password_hash, password)
    except (VerifyMismatchError, VerificationError, InvalidHashError):
        return False


def dummy_verify(password: str) -> None:
    """Spend the time of one verification (unknown user: do not leak that by timing)."""
    verify_password(password, _DUMMY_HASH)


def needs_rehash(password_hash: str) -> bool:
    """``True`` when the hash was made with older argon2 parameters."""
    try:
        return _hasher.check_needs_rehash(password_hash)
    except InvalidHashError:
        return True


def new_token() -> str:
    """A fresh random token (256 bits, URL-safe base64)."""
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """SHA-256 hex digest of a session token (what the database stores)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def constant_time_equal(a: str, b: str) -> bool:
    """Compare two strings in constant time."""
    return hmac.compare_digest(a.encode("utf-8"), b.encode("utf-8"))


class LoginRateLimiter:
    """Sliding-window limiter of failed sign-ins per (username, client IP).

    Args:
        max_attempts: failures allowed inside the window; the next attempt is refused.
        window_seconds: length of the window, s.
    """

    def __init__(self, max_attempts: int = 5, window_seconds: float = 900.0) -> None:
        self.max_attempts = int(max_attempts)
        self.window_seconds = float(window_seconds)
        self._failures: dict[tuple[str, str], deque[float]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(username: str, ip: str) -> tuple[str, str]:
        return (username.strip().lower(), ip)

    def _prune(self, key: tuple[str, str], now: float) -> deque[float]:
        window = self._failures.setdefault(key, deque())
        while window and now - window[0] > self.window_seconds:
            window.popleft()
        return window

    def retry_after(self, username: str, ip: str) -> float:
        """Seconds until the next attempt is allowed (0 when allowed now)."""
        now = time.monotonic()
        with self._lock:
            window = self._prune(self._key(username, ip), now)
            if len(window) < self.max_attempts:
                return 0.0
            return max(0.0, self.window_seconds - (now - window[0]))

    def record_failure(self, username: str, ip: str) -> None:
        """Count one failed sign-in."""
        now = time.monotonic()
        with self._lock:
            self._prune(self._key(username, ip), now).append(now)

    def reset(self, username: str, ip: str) -> None:
        """Forget the failures of a (username, IP) pair after a successful sign-in."""
        with self._lock:
            self._failures.pop(self._key(username, ip), None)


def _limiter_key(username: str, ip: str) -> str:
    """Stored key of a (username, IP) pair: a digest, so no typed username is kept."""
    return hashlib.sha256(f"{username.strip().lower()}\x00{ip}".encode()).hexdigest()


class DbLoginLimiter:
    """Sliding-window limiter of sign-ins per (username, client IP) in the database.

    :meth:`reserve` counts the attempt before the password is checked, inside one write
    transaction (``BEGIN IMMEDIATE`` on SQLite, a per-key advisory lock on PostgreSQL), so
    40 simultaneous wrong passwords give exactly ``max_attempts`` answers 401 and the rest
    429, whichever worker process answers; :meth:`reset` forgets a pair after a success.

    Args:
        engine: SQLAlchemy engine of the service database (table ``login_attempt``).
        max_attempts: attempts allowed inside the window; the next one is refused.
        window_seconds: length of the window, s.
    """

    def __init__(self, engine: Any, max_attempts: int = 5, window_seconds: float = 900.0) -> None:
        self.engine = engine
        self.max_attempts = int(max_attempts)
        self.window_seconds = float(window_seconds)

    def reserve(self, username: str, ip: str) -> float:
        """Count one attempt unless the pair is over the limit.

        Returns:
            0 when the attempt may go on (it is counted), else the seconds until the next
            attempt is allowed (nothing counted).
        """
        from sqlalchemy import delete, func, select
        from sqlmodel import Session, col

        from app.core.writes import begin_write
        from app.models import LoginAttempt

        key = _limiter_key(username, ip)
        now = datetime.now(UTC)
        start = now - timedelta(seconds=self.window_seconds)
        with Session(self.engine) as session:
            begin_write(session)
            if self.engine.dialect.name == "postgresql":
                session.execute(
                    select(func.pg_advisory_xact_lock(int(key[:15], 16)))  # 60-bit lock id
                )
            session.execute(
                delete(LoginAttempt).where(
                    col(LoginAttempt.key) == key, col(LoginAttempt.at) < start
                )
            )
            rows = session.execute(
                select(col(LoginAttempt.at))
                .where(col(LoginAttempt.key) == key)
                .order_by(col(LoginAttempt.at))
            ).all()
            if len(rows) >= self.max_attempts:
                session.commit()
                oldest = rows[0][0]
                oldest = oldest.replace(tzinfo=UTC) if oldest.tzinfo is None else oldest
                return max(1.0, self.window_seconds - (now - oldest).total_seconds())
            session.add(LoginAttempt(key=key, at=now))
            session.commit()
        return 0.0

    def retry_after(self, username: str, ip: str) -> float:
        """Seconds until the next attempt is allowed (0 when allowed now); counts nothing."""
        from sqlalchemy import func, select
        from sqlmodel import Session, col

        from app.models import LoginAttempt

        key = _limiter_key(username, ip)
        now = datetime.now(UTC)
        start = now - timedelta(seconds=self.window_seconds)
        with Session(self.engine) as session:
            count, oldest = session.execute(
                select(func.count(), func.min(LoginAttempt.at)).where(
                    col(LoginAttempt.key) == key, col(LoginAttempt.at) >= start
                )
            ).one()
        if count < self.max_attempts or oldest is None:
            return 0.0
        oldest = oldest.replace(tzinfo=UTC) if oldest.tzinfo is None else oldest
        return max(1.0, self.window_seconds - (now - oldest).total_seconds())

    def reset(self, username: str, ip: str) -> None:
        """Forget the attempts of a (username, IP) pair after a successful sign-in."""
        from sqlalchemy import delete
        from sqlmodel import Session, col

        from app.core.writes import begin_write
        from app.models import LoginAttempt

        with Session(self.engine) as session:
            begin_write(session)
            session.execute(
                delete(LoginAttempt).where(col(LoginAttempt.key) == _limiter_key(username, ip))
            )
            session.commit()


class HashQueueFull(RuntimeError):
    """More sign-ins are waiting for a hash slot than the queue allows."""


class PasswordHashPool:
    """argon2 verification and hashing on a few threads of their own, with a bounded queue.

    Args:
        workers: hashes computed at once (each takes 64 MiB and ~50 ms of one core).
        queue_max: sign-ins allowed to wait; one more raises :class:`HashQueueFull`.
    """

    def __init__(self, workers: int = 2, queue_max: int = 64) -> None:
        self.workers = max(1, int(workers))
        self.queue_max = max(1, int(queue_max))
        self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix="exotwin-argon2")
        self._pending = 0
        self._lock = threading.Lock()

    async def _run(self, fn: Any, *args: Any) -> Any:
        with self._lock:
            if self._pending >= self.queue_max + self.workers:
                raise HashQueueFull(f"{self._pending} sign-ins already waiting")
            self._pending += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)
        finally:
            with self._lock:
                self._pending -= 1

    async def verify(self, password: str, password_hash: str | None) -> bool:
        """:func:`verify_password` (or :func:`dummy_verify` without a hash) on the pool."""
        if password_hash is None:
            await self._run(dummy_verify, password)
            return False
        return bool(await self._run(verify_password, password, password_hash))

    async def hash(self, password: str) -> str:
        """:func:`hash_password` on the pool."""
        return str(await self._run(hash_password, password))

    def close(self) -> None:
        """Stop the threads."""
        self._executor.shutdown(wait=False, cancel_futures=True)
