"""Sign-in and sign-out: ``POST /login`` (JSON), ``POST /login/access-token`` (OAuth2 form).

A successful sign-in returns a bearer token and also sets it as an ``HttpOnly;
SameSite=Strict`` cookie; the returned ``csrf_token`` must accompany cookie-authenticated
writes in ``X-CSRF-Token``. Failed attempts are limited per (username, client IP): after
``Settings.login_max_attempts`` failures inside ``login_window_seconds`` the answer is 429
with ``Retry-After``.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from fastapi.security import OAuth2PasswordRequestForm
from sqlmodel import Session, col, delete, select
from starlette.concurrency import run_in_threadpool

from app.api.deps import (
    CurrentAuth,
    OptionalAuth,
    SessionDep,
    SettingsDep,
    as_utc,
    client_ip,
)
from app.core import audit
from app.core.config import Settings
from app.core.guard import CONTROL_CHARS
from app.core.security import (
    SESSION_COOKIE,
    HashQueueFull,
    hash_token,
    needs_rehash,
    new_token,
)
from app.core.writes import begin_write
from app.models import (
    AuthSession,
    LoginRequest,
    Message,
    SessionInfo,
    SessionStatus,
    Token,
    User,
    UserPublic,
)

__all__ = ["authenticate", "router"]

router = APIRouter(tags=["login"])

_AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"description": "Wrong username or password"},
    429: {"description": "Too many failed attempts for this username from this address"},
    503: {"description": "Too many sign-ins at once (retry after the Retry-After seconds)"},
}


def _lookup(engine: Any, username: str) -> tuple[int, str, bool] | None:
    with Session(engine) as session:
        user = session.exec(select(User).where(User.username == username)).first()
        return None if user is None else (user.id or 0, user.hashed_password, user.is_active)


def _refused(request: Request, status_code: int, detail: str, headers: dict[str, str]):
    return HTTPException(status_code=status_code, detail=detail, headers=headers)


def _log_failure(engine: Any, request: Request, username: str, known: bool) -> None:
    with Session(engine) as session:
        audit.record(
            session,
            request,
            None,
            "login.failed",
            username=username if known else audit.unknown_username(username),
        )


def _finish(engine: Any, user_id: int, new_hash: str | None) -> User:
    with Session(engine, expire_on_commit=False) as session:
        if new_hash is not None:
            begin_write(session)
        user = session.get(User, user_id)
        if user is None:  # pragma: no cover - deleted between lookup and now
            raise HTTPException(status_code=401, detail="Wrong username or password")
        if new_hash is not None:
            user.hashed_password = new_hash
            session.add(user)
        session.commit()
        return user


async def authenticate(request: Request, settings: Settings, username: str, password: str) -> User:
    """Check credentials under the rate limit, hashing on the sign-in pool.

    The attempt is counted first (atomically, in the database), then the password is
    verified on :class:`app.core.security.PasswordHashPool` without holding a request
    thread or a database connection.

    Raises:
        HTTPException: 429 when rate-limited, 503 when too many sign-ins wait for a hash
            slot, 401 on wrong credentials or an inactive user.
    """
    for field, value in (("username", username), ("password", password)):
        if CONTROL_CHARS.search(value) or any(0xD800 <= ord(c) <= 0xDFFF for c in value):
            raise HTTPException(
                status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                detail=[
                    {
                        "loc": ["body", field],
                        "msg": "control characters and unpaired surrogates are not allowed",
                        "type": "value_error",
                    }
                ],
            )
    engine = request.app.state.engine
    limiter = request.app.state.login_limiter
    ip = client_ip(request)
    wait = await run_in_threadpool(limiter.reserve, username, ip)
    if wait > 0:
        raise _refused(
            request,
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"Too many failed sign-ins; retry in {math.ceil(wait)} s",
            {"Retry-After": str(math.ceil(wait))},
        )
    found = await run_in_threadpool(_lookup, engine, username)
    pool = request.app.state.hash_pool
    try:
        ok = await pool.verify(password, found[1] if found else None)
    except HashQueueFull:
        raise _refused(
            request,
            status.HTTP_503_SERVICE_UNAVAILABLE,
            "Too many sign-ins at once; retry in a few seconds",
            {"Retry-After": "2"},
        ) from None
    if not ok or found is None or not found[2]:
        await run_in_threadpool(_log_failure, engine, request, username, found is not None)
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="Wrong username or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    await run_in_threadpool(limiter.reset, username, ip)
    new_hash = await pool.hash(password) if needs_rehash(found[1]) else None
    return await run_in_threadpool(_finish, engine, found[0], new_hash)


def _open_session(request: Request, response: Response, settings: Settings, user: User) -> Token:
    now = datetime.now(UTC)
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        begin_write(session)
        session.exec(
            delete(AuthSession).where(
                col(AuthSession.user_id) == user.id, col(AuthSession.expires_at) < now
            )
        )
        token = new_token()
        row = AuthSession(
            token_hash=hash_token(token),
            csrf_token=new_token(),
            user_id=user.id or 0,
            expires_at=now + timedelta(minutes=settings.session_ttl_minutes),
            client_ip=client_ip(request),
        )
        session.add(row)
        audit.record(session, request, user, "login", commit=False)
        session.commit()
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=settings.session_ttl_minutes * 60,
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,
        path="/",
    )
    return Token(access_token=token, expires_at=row.expires_at, csrf_token=row.csrf_token)


@router.post("/login", responses=_AUTH_RESPONSES)
async def login(
    body: LoginRequest,
    request: Request,
    response: Response,
    settings: SettingsDep,
) -> Token:
    """Sign in with a JSON body; sets the session cookie and returns the bearer token."""
    user = await authenticate(request, settings, body.username, body.password)
    return await run_in_threadpool(_open_session, request, response, settings, user)


@router.post("/login/access-token", responses=_AUTH_RESPONSES)
async def login_access_token(
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    request: Request,
    response: Response,
    settings: SettingsDep,
) -> Token:
    """OAuth2 password flow (form fields ``username``, ``password``), as used by ``/docs``."""
    user = await authenticate(request, settings, form.username[:64], form.password[:128])
    return await run_in_threadpool(_open_session, request, response, settings, user)


@router.get("/login/session", responses={401: {"description": "Not signed in"}})
def read_session(auth: CurrentAuth) -> SessionInfo:
    """The current session: user, CSRF token and expiry (lets the page survive a reload)."""
    return SessionInfo(
        user=UserPublic.model_validate(auth.user, from_attributes=True),
        csrf_token=auth.auth_session.csrf_token,
        expires_at=as_utc(auth.auth_session.expires_at),
    )


@router.get("/login/status")
def read_status(auth: OptionalAuth) -> SessionStatus:
    """Whether the caller is signed in (always 200: the page asks before showing a form)."""
    if auth is None:
        return SessionStatus(signed_in=False)
    return SessionStatus(
        signed_in=True,
        session=SessionInfo(
            user=UserPublic.model_validate(auth.user, from_attributes=True),
            csrf_token=auth.auth_session.csrf_token,
            expires_at=as_utc(auth.auth_session.expires_at),
        ),
    )


@router.post("/logout", responses={401: {"description": "Not signed in"}})
def logout(auth: CurrentAuth, request: Request, response: Response, session: SessionDep) -> Message:
    """End the current session (token and cookie stop working)."""
    begin_write(session)
    row = session.get(AuthSession, auth.auth_session.id)
    if row is not None:
        session.delete(row)
    audit.record(session, request, auth.user, "logout", commit=False)
    session.commit()
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return Message(message="Signed out")
