"""``exotwin serve`` and ``exotwin users …``: run the planning service, manage accounts.

``exotwin serve`` creates the SQLite database if needed, applies the migrations, prints the
URL of the page (and, on a fresh database, how to create the first user) and runs uvicorn
on 127.0.0.1 (the 3D view gets its own loopback port). ``--workers N`` runs N uvicorn worker
processes (sessions and sign-in limits live in the database, so they are shared; use
PostgreSQL). Proxy headers (``X-Forwarded-For``) are trusted only from the addresses in
``EXOTWIN_FORWARDED_ALLOW_IPS`` (default: none).

A data folder that cannot be written, or a database that cannot be reached, stops the
start with one line naming the path / URL and what to do.

Account commands (``exotwin users``): ``add``, ``list``, ``passwd`` (set a password; signs
the account out), ``deactivate`` / ``activate``, ``role``, ``sessions``, ``revoke``.
"""

from __future__ import annotations

import argparse
import getpass
import ipaddress
import sys
from typing import Any

__all__ = ["check_startup", "register", "uvicorn_options"]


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


def uvicorn_options(settings: Any) -> dict[str, Any]:
    """Proxy-header options passed to uvicorn explicitly (uvicorn's own default trusts
    ``X-Forwarded-For`` from 127.0.0.1, which let anyone on the host forge their address)."""
    ips = settings.forwarded_ips()
    return {"proxy_headers": bool(ips), "forwarded_allow_ips": ips or [], "server_header": False}


def _hide(url: str) -> str:
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


def check_startup(settings: Any) -> str:
    """Prepare the data folder and database; returns the URL or raises ``SystemExit`` with
    one line saying which path / URL failed and what to do."""
    import os
    import tempfile

    from sqlalchemy.exc import SQLAlchemyError

    from app.core.db import run_migrations

    if not settings.database_url:
        folder = settings.data_dir
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".exotwin-write-check-"):
                pass
            db = folder / "exotwin.db"
            if db.exists() and not os.access(db, os.W_OK):
                raise PermissionError(f"{db} is read-only")
        except OSError as exc:
            raise SystemExit(
                f"exotwin: the data folder {folder} is not usable ({exc.strerror or exc}): make "
                "it writable for this user, or set EXOTWIN_DATA_DIR to a writable folder"
            ) from None
    url = settings.resolved_database_url()
    try:
        run_migrations(url)
    except SQLAlchemyError as exc:
        reason = str(getattr(exc, "orig", exc) or exc).strip().splitlines()[0][:200]
        raise SystemExit(
            f"exotwin: cannot use the database {_hide(url)} ({reason}): start the database "
            "server or fix --database-url / EXOTWIN_DATABASE_URL (and its permissions)"
        ) from None
    return url


def _serve(args: argparse.Namespace) -> int:
    import os

    import uvicorn

    from app.main import create_app

    settings = _settings(args)
    url = check_startup(settings)
    print(f"exotwin: database ready ({_hide(url)}), migrations applied")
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
        # the command for *this* server's database (its data folder or URL), not ./var
        where = f" --database-url '{_hide(url)}'" if settings.database_url else ""
        env = "" if settings.database_url else f"EXOTWIN_DATA_DIR='{settings.data_dir}' "
        print(
            "exotwin: no users yet — open the page on this machine to create the first admin "
            "(first-run page), or in another terminal:"
        )
        print(f"    {env}{_command_name()} users add YOUR_NAME --superuser{where}")
    print(f"exotwin: planning page on http://{args.host}:{args.port}/  (API docs: /docs)")
    if args.workers > 1:
        # Each worker builds its own app from the environment (spawned processes).
        os.environ["EXOTWIN_DATABASE_URL"] = url
        os.environ["EXOTWIN_MIGRATE_ON_STARTUP"] = "false"
        os.environ["EXOTWIN_VIEWER_ENABLED"] = "false"  # one 3D view per server, not per worker
        if url.startswith("sqlite"):
            print(
                "exotwin: NOTE several workers on SQLite share one file lock, and the live "
                "mirror's feed reaches only the worker that runs it; use PostgreSQL "
                "(or one worker)",
                file=sys.stderr,
            )
            print(f"exotwin: {args.workers} worker processes (3D view off)")
        else:
            print(
                f"exotwin: {args.workers} worker processes (3D view off; the live mirror "
                "feeds every worker through PostgreSQL LISTEN/NOTIFY)"
            )
        uvicorn.run(
            "app.main:create_app",
            factory=True,
            host=args.host,
            port=args.port,
            workers=args.workers,
            log_level=args.log_level,
            timeout_graceful_shutdown=5,
            **uvicorn_options(settings),
        )
        return 0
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
        **uvicorn_options(settings),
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
        password = getpass.getpass("Password (at least 10 characters, not a common one): ")
        if getpass.getpass("Repeat password: ") != password:
            raise SystemExit("exotwin: the passwords differ; nothing was saved")
    return password


def _open(args: argparse.Namespace) -> Any:
    from app.core.db import make_engine

    settings = _settings(args)
    url = check_startup(settings)
    return make_engine(url)


def _users_add(args: argparse.Namespace) -> int:
    from pydantic import ValidationError
    from sqlmodel import Session

    from app.core.accounts import create_user
    from app.models import UserCreate

    engine = _open(args)
    password = _read_password(args)
    try:
        user_in = UserCreate(
            username=args.username,
            password=password,
            full_name=args.full_name,
            is_superuser=args.superuser,
            role=args.role,
        )
    except ValidationError as exc:
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"])
            print(f"exotwin: {field}: {err['msg']}", file=sys.stderr)
        engine.dispose()
        return 2
    try:
        with Session(engine) as session:
            user = create_user(session, user_in)
    except ValueError as exc:
        print(f"exotwin: {exc}", file=sys.stderr)
        return 1
    finally:
        engine.dispose()
    print(f"exotwin: created {user.role} {user.username!r} (id {user.id})")
    return 0


def _users_list(args: argparse.Namespace) -> int:
    from sqlmodel import Session, col, select

    from app.models import User

    engine = _open(args)
    try:
        with Session(engine) as session:
            for user in session.exec(select(User).order_by(col(User.id))).all():
                flags = user.role + ("" if user.is_active else " inactive")
                print(f"{user.id}\t{user.username}\t{user.full_name or ''}\t{flags}")
    finally:
        engine.dispose()
    return 0


def _users_action(args: argparse.Namespace) -> int:
    """passwd / deactivate / activate / role / sessions / revoke."""
    from sqlmodel import Session

    from app.core import accounts

    engine = _open(args)
    try:
        with Session(engine, expire_on_commit=False) as session:
            user = accounts.find_user(session, args.username)
            action = args.users_command
            if action == "passwd":
                revoked = accounts.set_password(session, user, _read_password(args))
                print(f"exotwin: password of {user.username!r} set; {revoked} session(s) revoked")
            elif action in ("deactivate", "activate"):
                revoked = accounts.set_active(session, user, action == "activate")
                print(f"exotwin: {user.username!r} {action}d; {revoked} session(s) revoked")
            elif action == "role":
                accounts.set_role(session, user, args.role)
                print(f"exotwin: {user.username!r} is now {args.role}")
            elif action == "sessions":
                for row in accounts.list_sessions(session, user.id or 0):
                    print(
                        f"{row.id}\t{row.created_at:%Y-%m-%d %H:%M}\t"
                        f"expires {row.expires_at:%Y-%m-%d %H:%M}\t{row.client_ip or ''}"
                    )
            elif action == "revoke":
                revoked = accounts.revoke_sessions(session, user.id or 0)
                print(f"exotwin: {user.username!r}: {revoked} session(s) revoked")
    except ValueError as exc:  # AccountError and password-policy errors
        print(f"exotwin: {exc}", file=sys.stderr)
        return 1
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
    serve.add_argument(
        "--workers", type=int, default=1, help="uvicorn worker processes (use PostgreSQL)"
    )
    serve.set_defaults(func=_serve)

    users = subparsers.add_parser("users", help="manage clinician accounts")
    users_sub = users.add_subparsers(dest="users_command", metavar="ACTION", required=True)
    add = users_sub.add_parser("add", help="create an account (password prompted)")
    add.add_argument("username")
    add.add_argument("--full-name", default=None)
    add.add_argument("--superuser", action="store_true", help="admin (same as --role admin)")
    add.add_argument("--role", choices=("admin", "therapist", "readonly"), default=None)
    add.add_argument(
        "--password-stdin", action="store_true", help="read the password from stdin (one line)"
    )
    add.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    add.set_defaults(func=_users_add)
    lst = users_sub.add_parser("list", help="list accounts")
    lst.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    lst.set_defaults(func=_users_list)
    for name, text in (
        ("passwd", "set a new password (prompted; signs the account out everywhere)"),
        ("deactivate", "deactivate an account (signs it out everywhere)"),
        ("activate", "re-activate an account"),
        ("role", "change the role: admin, therapist, readonly"),
        ("sessions", "list the live sessions of an account"),
        ("revoke", "sign an account out everywhere"),
    ):
        cmd = users_sub.add_parser(name, help=text)
        cmd.add_argument("username")
        if name == "role":
            cmd.add_argument("role", choices=("admin", "therapist", "readonly"))
        if name == "passwd":
            cmd.add_argument("--password-stdin", action="store_true", help="read it from stdin")
        cmd.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
        cmd.set_defaults(func=_users_action)
