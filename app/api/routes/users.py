"""Clinician accounts: your own account and sessions; admins manage every account.

* ``GET/PATCH /users/me`` — a new password needs ``current_password`` and signs out every
  other session of the account; ``GET /users/me/sessions``, ``DELETE
  /users/me/sessions/{id}``.
* Admins: ``GET/POST /users/``, ``PATCH /users/{id}`` (role, active, full name; deactivating
  signs the account out), ``POST /users/{id}/password`` (reset; signs it out),
  ``GET/DELETE /users/{id}/sessions``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, status
from sqlmodel import Session, col, func, select

from app.api.deps import CurrentAuth, CurrentSuperuser, SessionDep, as_utc
from app.core import accounts, audit
from app.core.security import verify_password
from app.core.writes import begin_write
from app.models import (
    AdminUserUpdate,
    AuthSessionPublic,
    Message,
    PasswordReset,
    User,
    UserCreate,
    UserPublic,
    UsersPublic,
    UserUpdate,
)

__all__ = ["router"]

router = APIRouter(prefix="/users", tags=["users"])

UserId = Path(ge=1, le=2**62, description="User id.")
_ADMIN: dict[int | str, dict[str, Any]] = {
    401: {"description": "Not signed in"},
    403: {"description": "Admins only"},
    404: {"description": "No such user"},
}


def _public(user: User) -> UserPublic:
    return UserPublic.model_validate(user, from_attributes=True)


def _sessions(session: Session, user_id: int, current_id: int | None) -> list[AuthSessionPublic]:
    return [
        AuthSessionPublic(
            id=row.id or 0,
            user_id=row.user_id,
            created_at=as_utc(row.created_at),
            expires_at=as_utc(row.expires_at),
            client_ip=row.client_ip,
            current=row.id == current_id,
        )
        for row in accounts.list_sessions(session, user_id)
    ]


def _user_or_404(session: Session, user_id: int) -> User:
    user = session.get(User, user_id)
    if user is None:
        raise HTTPException(status_code=404, detail=f"user {user_id} does not exist")
    return user


def _unprocessable(field: str, msg: str) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": ["body", field], "msg": msg, "type": "value_error"}],
    )


@router.get("/me", responses={401: {"description": "Not signed in"}})
def read_user_me(auth: CurrentAuth) -> UserPublic:
    """The signed-in user."""
    return _public(auth.user)


@router.patch(
    "/me",
    responses={401: {"description": "Not signed in"}, 422: {"description": "Bad change"}},
)
def update_user_me(body: UserUpdate, auth: CurrentAuth, session: SessionDep) -> UserPublic:
    """Change your full name and/or password (with ``current_password``; every other
    session of your account is signed out)."""
    user = auth.user
    if body.password is not None:
        if body.current_password is None:
            raise _unprocessable(
                "current_password", "changing the password needs the current password"
            )
        if not verify_password(body.current_password, user.hashed_password):
            raise _unprocessable("current_password", "the current password is wrong")
        try:
            accounts.set_password(
                session, user, body.password, actor=user, keep_session_id=auth.auth_session.id
            )
        except ValueError as exc:
            raise _unprocessable("password", str(exc)) from exc
    if body.full_name is not None:
        begin_write(session)
        row = session.get(User, user.id)
        assert row is not None
        row.full_name = body.full_name
        session.add(row)
        audit.record(session, None, user, "user.update", detail="full_name", commit=False)
        session.commit()
    fresh = session.get(User, user.id)
    session.commit()
    return _public(fresh or user)


@router.get("/me/sessions", responses={401: {"description": "Not signed in"}})
def read_my_sessions(auth: CurrentAuth, session: SessionDep) -> list[AuthSessionPublic]:
    """Your live sessions (``current`` marks this one)."""
    return _sessions(session, auth.user.id or 0, auth.auth_session.id)


@router.delete(
    "/me/sessions/{session_id}",
    responses={401: {"description": "Not signed in"}, 404: {"description": "No such session"}},
)
def revoke_my_session(
    auth: CurrentAuth, session: SessionDep, session_id: int = Path(ge=1, le=2**62)
) -> Message:
    """Sign out one of your sessions (e.g. a forgotten browser)."""
    ids = {s.id for s in accounts.list_sessions(session, auth.user.id or 0)}
    if session_id not in ids:
        raise HTTPException(status_code=404, detail=f"you have no session {session_id}")
    begin_write(session)
    from app.models import AuthSession

    row = session.get(AuthSession, session_id)
    if row is not None:
        session.delete(row)
    audit.record(
        session, None, auth.user, "session.revoke", detail=f"session {session_id}", commit=False
    )
    session.commit()
    return Message(message=f"session {session_id} signed out")


@router.get("/", responses=_ADMIN)
def read_users(
    _: CurrentSuperuser,
    session: SessionDep,
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=100, ge=1, le=500),
) -> UsersPublic:
    """List users (admins only)."""
    count = session.exec(select(func.count()).select_from(User)).one()
    users = session.exec(select(User).order_by(col(User.id)).offset(skip).limit(limit)).all()
    session.commit()
    return UsersPublic(data=[_public(u) for u in users], count=count)


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    responses={**_ADMIN, 409: {"description": "Username taken"}},
)
def create_user_route(body: UserCreate, admin: CurrentSuperuser, session: SessionDep) -> UserPublic:
    """Create a clinician account (admins only)."""
    try:
        user = accounts.create_user(session, body, admin)
    except ValueError as exc:
        if "already exists" in str(exc):
            raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from exc
        raise _unprocessable("password", str(exc)) from exc
    return _public(user)


@router.patch("/{user_id}", responses={**_ADMIN, 422: {"description": "Bad change"}})
def update_user(
    body: AdminUserUpdate, admin: CurrentSuperuser, session: SessionDep, user_id: int = UserId
) -> UserPublic:
    """Change an account's role, active flag or full name (admins only)."""
    user = _user_or_404(session, user_id)
    try:
        if body.role is not None and body.role != user.role:
            accounts.set_role(session, user, body.role, admin)
        if body.is_active is not None and body.is_active != user.is_active:
            accounts.set_active(session, user, body.is_active, admin)
    except accounts.AccountError as exc:
        raise _unprocessable("role" if body.role is not None else "is_active", str(exc)) from exc
    if body.full_name is not None:
        begin_write(session)
        row = session.get(User, user_id)
        assert row is not None
        row.full_name = body.full_name
        session.add(row)
        audit.record(
            session, None, admin, "user.update", detail=f"{row.username}: full_name", commit=False
        )
        session.commit()
    fresh = session.get(User, user_id)
    session.refresh(fresh)
    session.commit()
    return _public(fresh or user)


@router.post("/{user_id}/password", responses={**_ADMIN, 422: {"description": "Weak password"}})
def reset_password(
    body: PasswordReset, admin: CurrentSuperuser, session: SessionDep, user_id: int = UserId
) -> Message:
    """Set a new password for an account and sign it out everywhere (admins only)."""
    user = _user_or_404(session, user_id)
    try:
        revoked = accounts.set_password(session, user, body.new_password, actor=admin)
    except ValueError as exc:
        raise _unprocessable("new_password", str(exc)) from exc
    return Message(message=f"password of {user.username} reset; {revoked} session(s) signed out")


@router.get("/{user_id}/sessions", responses=_ADMIN)
def read_user_sessions(
    _: CurrentSuperuser, session: SessionDep, user_id: int = UserId
) -> list[AuthSessionPublic]:
    """The live sessions of an account (admins only)."""
    _user_or_404(session, user_id)
    return _sessions(session, user_id, None)


@router.delete("/{user_id}/sessions", responses=_ADMIN)
def revoke_user_sessions(
    admin: CurrentSuperuser, session: SessionDep, user_id: int = UserId
) -> Message:
    """Sign an account out everywhere (admins only)."""
    user = _user_or_404(session, user_id)
    begin_write(session)
    revoked = accounts.revoke_sessions(session, user_id, commit=False)
    audit.record(
        session,
        None,
        admin,
        "session.revoke_all",
        detail=f"{user.username}: {revoked} session(s)",
        commit=False,
    )
    session.commit()
    return Message(message=f"{user.username}: {revoked} session(s) signed out")
