"""Account lifecycle shared by the API (:mod:`app.api.routes.users`) and the CLI
(``exotwin users …``): create, change / reset the password, activate / deactivate, change
the role, list and revoke sessions. Every change writes its audit entry in the same
transaction."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import delete
from sqlmodel import Session, col, select

from app.core import audit
from app.core.security import hash_password
from app.core.writes import begin_write, rows_matched
from app.models import ROLES, AuthSession, User, UserCreate, check_password_policy

__all__ = [
    "AccountError",
    "create_user",
    "find_user",
    "list_sessions",
    "revoke_sessions",
    "set_active",
    "set_password",
    "set_role",
]


class AccountError(ValueError):
    """An account operation that cannot be done; the message says what to change."""


def find_user(session: Session, username_or_id: str | int) -> User:
    """The user with this username (or id), else :class:`AccountError`."""
    if isinstance(username_or_id, int) or str(username_or_id).isdigit():
        user = session.get(User, int(username_or_id))
    else:
        user = session.exec(select(User).where(User.username == username_or_id)).first()
    if user is None:
        names = [u.username for u in session.exec(select(User).order_by(col(User.id))).all()]
        raise AccountError(f"no user {username_or_id!r}; existing: {', '.join(names) or 'none'}")
    return user


def create_user(session: Session, user_in: UserCreate, actor: User | None = None) -> User:
    """Insert a user with an argon2 password hash (role from ``user_in``).

    Raises:
        ValueError: when the username is taken.
    """
    role = user_in.role or ("admin" if user_in.is_superuser else "therapist")
    check_password_policy(user_in.password, [user_in.username, user_in.full_name or ""])
    begin_write(session)
    if session.exec(select(User).where(User.username == user_in.username)).first():
        session.rollback()
        raise ValueError(f"username {user_in.username!r} already exists")
    user = User(
        username=user_in.username,
        full_name=user_in.full_name,
        is_active=user_in.is_active,
        is_superuser=role == "admin",
        role=role,
        hashed_password=hash_password(user_in.password),
    )
    session.add(user)
    session.flush()
    audit.record(
        session,
        None,
        actor,
        "user.create",
        detail=f"{user.username} ({role})",
        username="cli",
        commit=False,
    )
    session.commit()
    session.refresh(user)
    return user


def revoke_sessions(
    session: Session, user_id: int, keep_session_id: int | None = None, *, commit: bool = True
) -> int:
    """Delete the sessions of a user (all but ``keep_session_id``); returns how many."""
    if commit:
        begin_write(session)
    stmt = delete(AuthSession).where(col(AuthSession.user_id) == user_id)
    if keep_session_id is not None:
        stmt = stmt.where(col(AuthSession.id) != keep_session_id)
    count = rows_matched(session.execute(stmt))
    if commit:
        session.commit()
    return int(count)


def set_password(
    session: Session,
    user: User,
    new_password: str,
    actor: User | None = None,
    keep_session_id: int | None = None,
) -> int:
    """Store a new password and revoke every session but ``keep_session_id``.

    Returns:
        The number of sessions signed out.
    """
    check_password_policy(new_password, [user.username, user.full_name or ""])
    new_hash = hash_password(new_password)
    begin_write(session)
    row = session.get(User, user.id)
    assert row is not None
    row.hashed_password = new_hash
    row.password_changed_at = datetime.now(UTC)
    session.add(row)
    revoked = revoke_sessions(session, row.id or 0, keep_session_id, commit=False)
    own = actor is not None and actor.id == row.id
    audit.record(
        session,
        None,
        actor,
        "user.password" if own else "user.password_reset",
        detail=f"{row.username}: {revoked} other session(s) revoked",
        username="cli",
        commit=False,
    )
    session.commit()
    return revoked


def set_active(session: Session, user: User, active: bool, actor: User | None = None) -> int:
    """Activate or deactivate an account (deactivating revokes its sessions)."""
    if not active and actor is not None and actor.id == user.id:
        raise AccountError("you cannot deactivate your own account (ask another admin)")
    begin_write(session)
    row = session.get(User, user.id)
    assert row is not None
    row.is_active = active
    session.add(row)
    revoked = 0 if active else revoke_sessions(session, row.id or 0, commit=False)
    audit.record(
        session,
        None,
        actor,
        "user.activate" if active else "user.deactivate",
        detail=f"{row.username}: {revoked} session(s) revoked",
        username="cli",
        commit=False,
    )
    session.commit()
    return revoked


def set_role(session: Session, user: User, role: str, actor: User | None = None) -> None:
    """Change an account's role (one of :data:`app.models.ROLES`)."""
    if role not in ROLES:
        raise AccountError(f"role {role!r} is not one of {', '.join(ROLES)}")
    begin_write(session)
    row = session.get(User, user.id)
    assert row is not None
    if row.role == "admin" and role != "admin":
        admins = session.exec(
            select(User).where(User.role == "admin", User.is_active == True)  # noqa: E712
        ).all()
        if len(admins) <= 1:
            session.rollback()
            raise AccountError(f"{row.username} is the last active admin; make another first")
    old = row.role
    row.role = role
    row.is_superuser = role == "admin"
    session.add(row)
    audit.record(
        session,
        None,
        actor,
        "user.role",
        detail=f"{row.username}: {old} -> {role}",
        username="cli",
        commit=False,
    )
    session.commit()


def list_sessions(session: Session, user_id: int) -> list[AuthSession]:
    """The live (unexpired) sessions of a user, oldest first."""
    now = datetime.now(UTC)
    rows = session.exec(
        select(AuthSession).where(AuthSession.user_id == user_id).order_by(col(AuthSession.id))
    ).all()
    out = []
    for row in rows:
        expires = (
            row.expires_at.replace(tzinfo=UTC) if row.expires_at.tzinfo is None else row.expires_at
        )
        if expires > now:
            out.append(row)
    session.commit()
    return out
