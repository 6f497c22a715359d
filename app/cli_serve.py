"""``exotwin serve`` and ``exotwin users add|list``: run the planning service, manage accounts.

``exotwin serve`` creates the SQLite database if needed, applies the migrations, prints the
URL of the page (and, on a fresh database, how to create the first user) and runs uvicorn
on 127.0.0.1 (the 3D view gets its own loopback port).
"""

from __future__ import annotations

import argparse
import getpass
import ipaddress
import sys
from typing import Any

__all__ = ["register"]


def _settings(args: argparse.Namespace) -> Any:
    from app.core.config import Settings

    overrides: dict[str, Any] = {}
    if getattr(args, "database_url", None):
        overrides["database_url"] = args.database_url
    if getattr(args, "viewer_port", None) is not None:
        overrides["viewer_port"] = args.viewer_port
    if getattr(args, "no_viewer", False):
        overrides["viewer_enabled"] = False
    return Settings(**overrides)


def _user_count(url: str) -> int:
    from sqlmodel import Session, func, select

    from app.core.db import make_engine
    from app.models import User

    engine = make_engine(url)
    try:
        with Session(engine) as session:
            return int(session.exec(select(func.count()).select_from(User)).one())
    finally:
        engine.dispose()


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.core.db import run_migrations
    from app.main import create_app

    settings = _settings(args)
    url = settings.resolved_database_url()
    run_migrations(url)
    print(f"exotwin: database ready ({url}), migrations applied")
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback:
        print(
            f"exotwin: WARNING binding {args.host}: the service is reachable from the network; "
            "put it behind HTTPS and set EXOTWIN_COOKIE_SECURE=true",
            file=sys.stderr,
        )
    if _user_count(url) == 0:
        print("exotwin: no users yet — create the first one (in another terminal):")
        print(f"    {_command_name()} users add YOUR_NAME --superuser")
    print(f"exotwin: planning page on http://{args.host}:{args.port}/  (API docs: /docs)")
    settings = settings.model_copy(update={"migrate_on_startup": False})
    app = create_app(settings)

    class _Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            live = getattr(app.state, "live", None)
            if live is not None:
                live.begin_shutdown()  # end the live feeds (SSE): uvicorn waits for them
            super().handle_exit(sig, frame)

    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        timeout_graceful_shutdown=5,  # and cancel whatever still runs after 5 s
    )
    _Server(config).run()
    return 0


def _command_name() -> str:
    """How the user can call ``exotwin`` again: bare if it is on PATH, else its path."""
    import shutil
    from pathlib import Path

    launched = Path(sys.argv[0]).resolve()
    on_path = shutil.which("exotwin")
    if launched.name == "exotwin" and (on_path is None or Path(on_path).resolve() != launched):
        try:
            return str(launched.relative_to(Path.cwd()))
        except ValueError:
            return str(launched)
    return "exotwin"


def _read_password(args: argparse.Namespace) -> str:
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        password = getpass.getpass("Password (8–128 characters): ")
        if getpass.getpass("Repeat password: ") != password:
            raise SystemExit("exotwin: the passwords differ; nothing was saved")
    return password


def _users_add(args: argparse.Namespace) -> int:
    from pydantic import ValidationError
    from sqlmodel import Session

    from app.core.db import make_engine, run_migrations
    from app.core.users import create_user
    from app.models import UserCreate

    settings = _settings(args)
    url = settings.resolved_database_url()
    run_migrations(url)
    password = _read_password(args)
    try:
        user_in = UserCreate(
            username=args.username,
            password=password,
            full_name=args.full_name,
            is_superuser=args.superuser,
        )
    except ValidationError as exc:
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"])
            print(f"exotwin: {field}: {err['msg']}", file=sys.stderr)
        return 2
    engine = make_engine(url)
    try:
        with Session(engine) as session:
            user = create_user(session, user_in)
    except ValueError as exc:
        print(f"exotwin: {exc}", file=sys.stderr)
        return 1
    finally:
        engine.dispose()
    role = "superuser" if user.is_superuser else "user"
    print(f"exotwin: created {role} {user.username!r} (id {user.id})")
    return 0


def _users_list(args: argparse.Namespace) -> int:
    from sqlmodel import Session, select

    from app.core.db import make_engine, run_migrations
    from app.models import User

    settings = _settings(args)
    url = settings.resolved_database_url()
    run_migrations(url)
    engine = make_engine(url)
    try:
        with Session(engine) as session:
            for user in session.exec(select(User).order_by(User.id)).all():
                flags = ("superuser " if user.is_superuser else "") + (
                    "" if user.is_active else "inactive"
                )
                print(f"{user.id}\t{user.username}\t{user.full_name or ''}\t{flags.strip()}")
    finally:
        engine.dispose()
    return 0


def register(subparsers: Any) -> None:
    """Add ``serve`` and ``users`` to the ``exotwin`` parser."""
    serve = subparsers.add_parser("serve", help="run the planning service (page, API, 3D view)")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    serve.add_argument("--viewer-port", type=int, default=None, help="first port of the 3D view")
    serve.add_argument("--no-viewer", action="store_true", help="do not start the 3D view")
    serve.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    serve.add_argument("--log-level", default="info", help="uvicorn log level")
    serve.set_defaults(func=_serve)

    users = subparsers.add_parser("users", help="manage clinician accounts")
    users_sub = users.add_subparsers(dest="users_command", metavar="ACTION", required=True)
    add = users_sub.add_parser("add", help="create an account (password prompted)")
    add.add_argument("username")
    add.add_argument("--full-name", default=None)
    add.add_argument("--superuser", action="store_true", help="may create other users")
    add.add_argument(
        "--password-stdin", action="store_true", help="read the password from stdin (one line)"
    )
    add.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    add.set_defaults(func=_users_add)
    lst = users_sub.add_parser("list", help="list accounts")
    lst.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    lst.set_defaults(func=_users_list)
