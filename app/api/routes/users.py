"""Clinician accounts: read/update yourself; superusers list and create users."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, status
from sqlmodel import func, select

from app.api.deps import CurrentSuperuser, CurrentUser, SessionDep
from app.core.security import hash_password
from app.core.users import create_user
from app.core.writes import begin_write
from app.models import User, UserCreate, UserPublic, UsersPublic, UserUpdate

__all__ = ["router"]

router = APIRouter(prefix="/users", tags=["users"])


@router.get("/me", responses={401: {"description": "Not signed in"}})
def read_user_me(user: CurrentUser) -> UserPublic:
    """The signed-in user."""
    return UserPublic.model_validate(user, from_attributes=True)


@router.patch("/me", responses={401: {"description": "Not signed in"}})
def update_user_me(body: UserUpdate, user: CurrentUser, session: SessionDep) -> UserPublic:
    """Change your full name and/or password."""
    begin_write(session)
    if body.full_name is not None:
        user.full_name = body.full_name
    if body.password is not None:
        user.hashed_password = hash_password(body.password)
    session.add(user)
    session.commit()
    session.refresh(user)
    return UserPublic.model_validate(user, from_attributes=True)


@router.get(
    "/", responses={401: {"description": "Not signed in"}, 403: {"description": "Not superuser"}}
)
def read_users(
    _: CurrentSuperuser,
    session: SessionDep,
    skip: int = Query(default=0, ge=0, le=1_000_000),
    limit: int = Query(default=100, ge=1, le=500),
) -> UsersPublic:
    """List users (superusers only)."""
    count = session.exec(select(func.count()).select_from(User)).one()
    users = session.exec(select(User).order_by(User.id).offset(skip).limit(limit)).all()
    return UsersPublic(
        data=[UserPublic.model_validate(u, from_attributes=True) for u in users], count=count
    )


@router.post(
    "/",
    status_code=status.HTTP_201_CREATED,
    responses={
        401: {"description": "Not signed in"},
        403: {"description": "Not superuser"},
        409: {"description": "Username taken"},
    },
)
def create_user_route(body: UserCreate, _: CurrentSuperuser, session: SessionDep) -> UserPublic:
    """Create a clinician account (superusers only)."""
    try:
        user = create_user(session, body)
    except ValueError as exc:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from exc
    return UserPublic.model_validate(user, from_attributes=True)
