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
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from fastapi.security import OAuth2PasswordRequestForm
from sqlmodel import Session, delete, select

from app import audit
from app.api.deps import (
    CurrentAuth,
    OptionalAuth,
    SessionDep,
    SettingsDep,
    as_utc,
    client_ip,
)
from app.core.config import Settings
from app.core.security import (
    SESSION_COOKIE,
    dummy_verify,
    hash_password,
    hash_token,
    needs_rehash,
    new_token,
    verify_password,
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

_AUTH_RESPONSES = {
    401: {"description": "Wrong username or password"},
    429: {"description": "Too many failed attempts for this username from this address"},
}


def authenticate(
    request: Request, session: Session, settings: Settings, username: str, password: str
) -> User:
    """Check credentials under the rate limit.

    Raises:
        HTTPException: 429 when rate-limited, 401 on wrong credentials or inactive user.
    """
    limiter = request.app.state.login_limiter
    ip = client_ip(request)
    wait = limiter.retry_after(username, ip)
    if wait > 0:
        raise HTTPException(
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
            detail=f"Too many failed sign-ins; retry in {math.ceil(wait)} s",
            headers={"Retry-After": str(math.ceil(wait))},
        )
    user = session.exec(select(User).where(User.username == username)).first()
    if user is None:
        dummy_verify(password)
        ok = False
    else:
        ok = verify_password(password, user.hashed_password) and user.is_active
    if not ok or user is None:
        limiter.record_failure(username, ip)
        audit.record(session, request, None, "login.failed", username=username)
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="Wrong username or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    limiter.reset(username, ip)
    if needs_rehash(user.hashed_password):
        begin_write(session)
        user.hashed_password = hash_password(password)
        session.add(user)
        session.commit()
    return user


def _open_session(
    request: Request, response: Response, session: Session, settings: Settings, user: User
) -> Token:
    now = datetime.now(UTC)
    begin_write(session)
    session.exec(
        delete(AuthSession).where(AuthSession.user_id == user.id, AuthSession.expires_at < now)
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
def login(
    body: LoginRequest,
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
) -> Token:
    """Sign in with a JSON body; sets the session cookie and returns the bearer token."""
    user = authenticate(request, session, settings, body.username, body.password)
    return _open_session(request, response, session, settings, user)


@router.post("/login/access-token", responses=_AUTH_RESPONSES)
def login_access_token(
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
) -> Token:
    """OAuth2 password flow (form fields ``username``, ``password``), as used by ``/docs``."""
    user = authenticate(request, session, settings, form.username[:64], form.password[:128])
    return _open_session(request, response, session, settings, user)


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
