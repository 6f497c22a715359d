"""Clinician accounts shared by the users route and ``exotwin users add`` (kept out of
``app/api/routes/`` so that the command line does not import a route module)."""

from __future__ import annotations

from sqlmodel import Session, select

from app.core.security import hash_password
from app.core.writes import begin_write
from app.models import User, UserCreate

__all__ = ["create_user"]


def create_user(session: Session, user_in: UserCreate) -> User:
    """Insert a user with an argon2 password hash.

    Raises:
        ValueError: when the username is taken.
    """
    begin_write(session)
    if session.exec(select(User).where(User.username == user_in.username)).first():
        raise ValueError(f"username {user_in.username!r} already exists")
    user = User.model_validate(user_in, update={"hashed_password": hash_password(user_in.password)})
    session.add(user)
    session.commit()
    session.refresh(user)
    return user
