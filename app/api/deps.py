"""FastAPI dependencies: database session, settings, the signed-in user.

Use the ``Annotated`` aliases in route signatures::

    def read_plan(plan_id: int, session: SessionDep, user: CurrentUser) -> PlanPublic: ...
"""

from __future__ import annotations

from collections.abc import Generator
from datetime import UTC, datetime
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer
from sqlmodel import Session, select

from app.core.config import Settings
from app.core.security import (
    CSRF_HEADER,
    SESSION_COOKIE,
    constant_time_equal,
    hash_token,
)
from app.core.writes import begin_write
from app.models import AuthSession, User

__all__ = [
    "AuthContext",
    "CurrentAuth",
    "CurrentSuperuser",
    "CurrentUser",
    "OptionalAuth",
    "SessionDep",
    "SettingsDep",
    "as_utc",
    "client_ip",
    "get_current_auth",
    "get_current_superuser",
    "get_current_user",
    "get_db",
    "get_optional_auth",
    "get_settings_dep",
]

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_bearer = HTTPBearer(auto_error=False, description="Token from POST /api/v1/login.")
_cookie = APIKeyCookie(
    name=SESSION_COOKIE, auto_error=False, description="Session cookie set by the sign-in."
)


def as_utc(value: datetime) -> datetime:
    """Treat naive datetimes (SQLite drops the zone) as UTC."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


def client_ip(request: Request) -> str:
    """The peer address of the request (no proxy headers are trusted)."""
    return request.client.host if request.client else "unknown"


def get_db(request: Request) -> Generator[Session, None, None]:
    """One SQLModel session per request on the app's engine."""
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_db)]


def get_settings_dep(request: Request) -> Settings:
    """The settings the app was created with."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


class AuthContext:
    """The signed-in user and the session row that authenticated the request."""

    def __init__(self, user: User, auth_session: AuthSession, via_cookie: bool) -> None:
        self.user = user
        self.auth_session = auth_session
        self.via_cookie = via_cookie


def _unauthorized(detail: str = "Not signed in") -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail=detail,
        headers={"WWW-Authenticate": "Bearer"},
    )


def get_current_auth(
    request: Request,
    session: SessionDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    cookie: Annotated[str | None, Depends(_cookie)],
) -> AuthContext:
    """Authenticate by bearer token or session cookie (cookie writes need the CSRF header).

    Raises:
        HTTPException: 401 without a valid, unexpired session; 403 when a cookie-
            authenticated unsafe request lacks the matching ``X-CSRF-Token``.
    """
    token = bearer.credentials if bearer is not None else cookie
    via_cookie = bearer is None
    if not token or len(token) > 256:
        raise _unauthorized()
    row = session.exec(
        select(AuthSession).where(AuthSession.token_hash == hash_token(token))
    ).first()
    if row is None:
        raise _unauthorized("Session not found or signed out")
    if as_utc(row.expires_at) <= datetime.now(UTC):
        begin_write(session)
        stale = session.get(AuthSession, row.id)
        if stale is not None:
            session.delete(stale)
        session.commit()
        raise _unauthorized("Session expired; sign in again")
    user = session.get(User, row.user_id)
    if user is None or not user.is_active:
        raise _unauthorized("User inactive")
    if via_cookie and request.method not in _SAFE_METHODS:
        sent = request.headers.get(CSRF_HEADER, "")
        if not sent or not constant_time_equal(sent, row.csrf_token):
            raise HTTPException(
                status_code=status.HTTP_403_FORBIDDEN,
                detail=f"Missing or wrong {CSRF_HEADER} header for a cookie-authenticated write",
            )
    session.commit()  # end the read transaction: later writes start fresh (no stale snapshot)
    return AuthContext(user, row, via_cookie)


CurrentAuth = Annotated[AuthContext, Depends(get_current_auth)]


def get_optional_auth(
    request: Request,
    session: SessionDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    cookie: Annotated[str | None, Depends(_cookie)],
) -> AuthContext | None:
    """Like :func:`get_current_auth` but ``None`` instead of 401/403 (for status checks)."""
    try:
        return get_current_auth(request, session, bearer, cookie)
    except HTTPException:
        return None


OptionalAuth = Annotated[AuthContext | None, Depends(get_optional_auth)]


def get_current_user(auth: CurrentAuth) -> User:
    """The signed-in user."""
    return auth.user


CurrentUser = Annotated[User, Depends(get_current_user)]


def get_current_superuser(user: CurrentUser) -> User:
    """The signed-in user, who must be a superuser (else 403)."""
    if not user.is_superuser:
        raise HTTPException(status_code=status.HTTP_403_FORBIDDEN, detail="Superuser only")
    return user


CurrentSuperuser = Annotated[User, Depends(get_current_superuser)]
