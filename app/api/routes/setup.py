"""First run: create the first admin from the page while the server has no user yet.

``GET /setup/status`` says whether the server has any user (and, only while it has none,
the command that creates one for *this* server's database — the same data folder or URL
the server uses, not the working directory's). ``POST /setup/admin`` creates the first admin
(username, password under the usual policy) and is refused with 409 as soon as any user
exists, and with 403 from a client that is not on this machine (loopback), so that nobody
on the network can claim a fresh server. The check and the insert are one write transaction
(SQLite ``BEGIN IMMEDIATE``, a PostgreSQL advisory lock), so two first-run requests cannot
both win. Audited as ``user.create``.
"""

from __future__ import annotations

import ipaddress
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import text
from sqlmodel import func, select

from app.api.deps import SessionDep
from app.core import audit
from app.core.security import hash_password
from app.core.writes import begin_write
from app.models import User, UserPublic, check_password_policy

__all__ = ["FirstAdmin", "router"]

router = APIRouter(prefix="/setup", tags=["setup"])


class FirstAdmin(BaseModel):
    """The first account of a fresh server (an admin)."""

    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=3, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")
    full_name: str | None = Field(default=None, max_length=255)
    password: str = Field(min_length=1, max_length=128)


def _users(session: SessionDep) -> int:
    return int(session.exec(select(func.count()).select_from(User)).one())


def _hint(request: Request) -> str:
    settings = request.app.state.settings
    if settings.database_url:
        return "exotwin users add YOUR_NAME --superuser --database-url 'THE SERVER'S URL'"
    return f"EXOTWIN_DATA_DIR='{settings.data_dir}' exotwin users add YOUR_NAME --superuser"


def _local(request: Request) -> bool:
    host = request.client.host if request.client else ""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host in ("localhost", "testclient")


@router.get("/status")
def setup_status(request: Request, session: SessionDep) -> dict[str, Any]:
    """``needs_admin``: no user exists yet (then also ``command``: how to create one in a
    terminal for this server's database, and ``here``: whether this page may create it)."""
    needs = _users(session) == 0
    session.commit()
    if not needs:
        return {"needs_admin": False}
    return {"needs_admin": True, "command": _hint(request), "here": _local(request)}


@router.post(
    "/admin",
    status_code=status.HTTP_201_CREATED,
    responses={
        403: {"description": "Not from this machine (loopback): use the command instead"},
        409: {"description": "The server already has users"},
        422: {"description": "Bad username or a weak password"},
    },
)
def create_first_admin(body: FirstAdmin, request: Request, session: SessionDep) -> UserPublic:
    """Create the first admin of a server that has no user (then sign in as usual)."""
    if not _local(request):
        raise HTTPException(
            status_code=status.HTTP_403_FORBIDDEN,
            detail="the first admin can be created from the page only on the server's own "
            f"machine (http://127.0.0.1/…); elsewhere run: {_hint(request)}",
        )
    if _users(session) > 0:  # the common refusal first: no password hashing for it
        session.commit()
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail="this server already has users: sign in, or ask an admin for an account",
        )
    try:
        check_password_policy(body.password, [body.username, body.full_name or ""])
    except ValueError as exc:
        raise HTTPException(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[{"loc": ["body", "password"], "msg": str(exc), "type": "value_error"}],
        ) from exc
    hashed = hash_password(body.password)
    session.commit()
    begin_write(session)
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(7301)"))  # one first run at a time
    if _users(session) > 0:  # again inside the write transaction: two first runs at once
        session.rollback()
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail="this server already has users: sign in, or ask an admin for an account",
        )
    user = User(
        username=body.username,
        full_name=body.full_name,
        is_active=True,
        is_superuser=True,
        role="admin",
        hashed_password=hashed,
    )
    session.add(user)
    session.flush()
    audit.record(
        session,
        request,
        user,
        "user.create",
        detail=f"{user.username} (admin, first run)",
        commit=False,
    )
    session.commit()
    session.refresh(user)
    out = UserPublic.model_validate(user, from_attributes=True)
    session.commit()
    return out
