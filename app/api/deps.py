"""FastAPI dependencies: database session, settings, the signed-in user.

Use the ``Annotated`` aliases in route signatures::

    def read_plan(plan_id: int, session: SessionDep, user: CurrentUser) -> PlanPublic: ...
"""

from __future__ import annotations

from collections.abc import AsyncGenerator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any

import anyio
import sqlalchemy as sa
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
    "READER_COLUMNS",
    "READ_SECURITY",
    "AuthContext",
    "BearerCredentials",
    "CurrentAuth",
    "CurrentSuperuser",
    "CurrentUser",
    "CurrentWriter",
    "OptionalAuth",
    "Reader",
    "SessionCookie",
    "SessionDep",
    "SettingsDep",
    "as_utc",
    "authenticate_read_row",
    "authenticate_reader",
    "client_ip",
    "get_current_auth",
    "get_current_superuser",
    "get_current_user",
    "get_current_writer",
    "get_db",
    "get_optional_auth",
    "get_settings_dep",
    "is_admin",
    "read_credentials",
    "reader_statement",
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
    """The client address of the request: the peer, or — only when the peer is a proxy
    listed in ``EXOTWIN_FORWARDED_ALLOW_IPS`` — what uvicorn took from ``X-Forwarded-For``."""
    return request.client.host if request.client else "unknown"


#: Threads that close request sessions: separate from the handler threads so that giving a
#: connection back never waits for a handler thread (the pool-deadlock of issue 11).
_CLOSE_LIMITER = anyio.CapacityLimiter(4)


async def get_db(request: Request) -> AsyncGenerator[Session, None]:
    """One SQLModel session per request on the app's engine.

    An async dependency: the session is closed (its connection returned to the pool) on a
    small thread pool of its own, not on one of the request-handler threads that may all be
    waiting for a connection.
    """
    session = Session(request.app.state.engine, expire_on_commit=False)
    try:
        yield session
    finally:
        await anyio.to_thread.run_sync(session.close, limiter=_CLOSE_LIMITER)


SessionDep = Annotated[Session, Depends(get_db, scope="function")]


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
    return _authenticate(request, session, bearer, cookie, keep_transaction=False)


BearerCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
SessionCookie = Annotated[str | None, Depends(_cookie)]


def authenticate_reader(
    request: Request,
    session: Session,
    bearer: HTTPAuthorizationCredentials | None,
    cookie: str | None,
) -> User:
    """Authenticate inside the caller's thread and session, for a read that goes on in the
    same transaction (on PostgreSQL the transaction is kept open: auth and read are one pool
    checkout and one commit; the read's audit entry is committed by
    :class:`app.core.audit.ReadAuditBatcher` before the read is answered).

    Call it from the one worker-thread function that does the whole request (an ``async``
    route hands that function to the thread pool once, with :data:`BearerCredentials` and
    :data:`SessionCookie`): a connection must never be held while waiting for a thread
    (issue 11's pool deadlock).
    """
    return _authenticate(request, session, bearer, cookie, keep_transaction=True).user


@dataclass(frozen=True, slots=True)
class Reader:
    """Who a read signed in as: the columns a read and its audit entry need (no ORM object;
    see :func:`authenticate_read_row`)."""

    id: int
    username: str
    role: str
    is_superuser: bool


#: Columns of :func:`reader_statement` before the caller's own (their index in the row).
READER_COLUMNS = 6


def reader_statement(*extra: Any) -> sa.Select[Any]:
    """One SQL statement that authenticates a read and fetches ``extra`` (e.g. a scalar
    subquery with its own bind parameter) in the same round trip. Bind ``token_hash``.

    Build it once at import: SQLAlchemy caches its compiled form.
    """
    auth: sa.Table = AuthSession.__table__  # type: ignore[attr-defined]
    user: sa.Table = User.__table__  # type: ignore[attr-defined]
    return (
        sa.select(
            auth.c.expires_at,
            user.c.id,
            user.c.username,
            user.c.role,
            user.c.is_superuser,
            user.c.is_active,
            *extra,
        )
        .select_from(auth.join(user, user.c.id == auth.c.user_id))
        .where(auth.c.token_hash == sa.bindparam("token_hash"))
    )


def read_credentials(
    request: Request,
) -> tuple[HTTPAuthorizationCredentials | None, str | None]:
    """``(bearer, cookie)`` of the request exactly as the :data:`BearerCredentials` and
    :data:`SessionCookie` dependencies find them, read directly (a hot read route declares
    its security in ``openapi_extra`` instead: :data:`READ_SECURITY`)."""
    authorization = request.headers.get("authorization")
    bearer = None
    if authorization:
        scheme, _, param = authorization.partition(" ")
        credentials = param.strip()
        if scheme and credentials and scheme.lower() == "bearer":
            bearer = HTTPAuthorizationCredentials(scheme=scheme, credentials=credentials)
    return bearer, request.cookies.get(SESSION_COOKIE)


#: The OpenAPI security of a route that reads its credentials with :func:`read_credentials`
#: (the same two schemes as the dependencies declare).
READ_SECURITY: dict[str, Any] = {"security": [{"HTTPBearer": []}, {"APIKeyCookie": []}]}


def authenticate_read_row(
    request: Request,
    conn: sa.Connection,
    statement: sa.Select[Any],
    params: dict[str, Any],
) -> tuple[Reader, Any] | None:
    """The sign-in check of a ``GET`` in one Core query (:func:`reader_statement`), no ORM,
    with the credentials of :func:`read_credentials`.

    Returns:
        ``(reader, row)`` (the caller's columns from ``row[READER_COLUMNS:]``), or ``None``
        when the session has expired or its user is inactive: then the caller runs the full
        check (:func:`authenticate_reader`), which deletes the expired session and says why.

    Raises:
        HTTPException: 401 without a token or with an unknown one.
    """
    if request.method not in _SAFE_METHODS:  # pragma: no cover - a programming error
        raise RuntimeError("authenticate_read_row is for GET/HEAD only (no CSRF check)")
    bearer, cookie = read_credentials(request)
    token = bearer.credentials if bearer is not None else cookie
    if not token or len(token) > 256:
        raise _unauthorized()
    # a Core row of the statement's columns (Any: SQLAlchemy 2.1 types Row[Any] as one column)
    row: Any = conn.execute(statement, {"token_hash": hash_token(token), **params}).first()
    if row is None:
        raise _unauthorized("Session not found or signed out")
    if as_utc(row[0]) <= datetime.now(UTC) or not row[5]:
        return None
    reader = Reader(id=row[1], username=row[2], role=row[3], is_superuser=bool(row[4]))
    request.state.user = reader  # for the audit entry of a later refusal (403/404/429)
    return reader, row


def _authenticate(
    request: Request,
    session: Session,
    bearer: HTTPAuthorizationCredentials | None,
    cookie: str | None,
    *,
    keep_transaction: bool,
) -> AuthContext:
    token = bearer.credentials if bearer is not None else cookie
    via_cookie = bearer is None
    if not token or len(token) > 256:
        raise _unauthorized()
    # one round trip: the session row and its user together
    found = session.exec(
        select(AuthSession, User)
        .join(User, User.id == AuthSession.user_id)  # type: ignore[arg-type]
        .where(AuthSession.token_hash == hash_token(token))
    ).first()
    if found is None:
        raise _unauthorized("Session not found or signed out")
    row, user = found
    if as_utc(row.expires_at) <= datetime.now(UTC):
        begin_write(session)
        stale = session.get(AuthSession, row.id)
        if stale is not None:
            session.delete(stale)
        session.commit()
        raise _unauthorized("Session expired; sign in again")
    if not user.is_active:
        raise _unauthorized("User inactive")
    request.state.user = user  # for the audit entry of a later refusal (403/404/429)
    if via_cookie and request.method not in _SAFE_METHODS:
        sent = request.headers.get(CSRF_HEADER, "")
        if not sent or not constant_time_equal(sent, row.csrf_token):
            session.commit()
            raise HTTPException(
                status_code=status.HTTP_403_FORBIDDEN,
                detail=f"Missing or wrong {CSRF_HEADER} header for a cookie-authenticated write",
            )
    if not keep_transaction or session.get_bind().dialect.name == "sqlite":
        # end the read transaction: later writes start fresh (no stale SQLite snapshot)
        session.commit()
    # else (a sync read route on PostgreSQL, READ COMMITTED: every statement sees the latest
    # commits) the route goes on in this transaction on this connection: no second pool
    # checkout and pre-ping for a read that writes its audit entry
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


def is_admin(user: User) -> bool:
    """``True`` for the admin role (or a legacy superuser flag)."""
    return user.role == "admin" or bool(user.is_superuser)


def get_current_superuser(user: CurrentUser) -> User:
    """The signed-in user, who must be an admin (else 403)."""
    if not is_admin(user):
        raise HTTPException(
            status_code=status.HTTP_403_FORBIDDEN,
            detail=f"admins only (you are {user.username!r}, role {user.role!r})",
        )
    return user


CurrentSuperuser = Annotated[User, Depends(get_current_superuser)]


def get_current_writer(user: CurrentUser) -> User:
    """The signed-in user, who may change data: a therapist or an admin (read-only: 403)."""
    if user.role not in ("admin", "therapist") and not user.is_superuser:
        raise HTTPException(
            status_code=status.HTTP_403_FORBIDDEN,
            detail=(
                f"role {user.role!r} is read-only: it may read patients, plans and "
                "simulations but not change them (ask an admin for the therapist role)"
            ),
        )
    return user


CurrentWriter = Annotated[User, Depends(get_current_writer)]
