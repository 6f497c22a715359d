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
* Failed sign-ins are rate-limited per (username, client IP) in a sliding window.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import deque

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

__all__ = [
    "CSRF_HEADER",
    "SESSION_COOKIE",
    "LoginRateLimiter",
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
