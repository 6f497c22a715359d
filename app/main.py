"""The planning service: ``create_app()`` builds the FastAPI app (API, page, 3D view).

* API under ``/api/v1`` (OpenAPI docs at ``/docs``, Swagger UI served locally by
  :mod:`app.docs`), every patient, plan and simulation endpoint behind sign-in.
* The page at ``/`` (``static/``), plotly.js served from the installed ``plotly`` package
  at ``/vendor/plotly.min.js`` (no CDN).
* The lifespan applies the Alembic migrations, opens the engine, starts the simulation
  thread pool, the viser 3D view and the live-session manager (:mod:`app.live`; one live
  mirror source per server), and stops them again.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Any

import anyio
from fastapi import APIRouter, FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import Scope

from app.api.routes import analysis, login, mirror, patients, plans, simulations, users, utils
from app.api.routes import course as course_routes
from app.api.routes import goals as goal_routes
from app.api.routes import setup as setup_routes
from app.core.config import REPO_ROOT, Settings, get_settings
from app.core.guard import RequestGuard, json_safe
from app.core.security import DbLoginLimiter, PasswordHashPool
from app.docs import DOCS_CSP, DOCS_PATHS, install_offline_docs
from app.planning import Planner
from patients import store
from patients.errors import (
    DeviceFitError,
    DuplicatePatientCode,
    InvalidDocument,
    PatientNotFound,
    VersionConflict,
)

__all__ = ["API_PREFIX", "STATIC_DIR", "api_router", "create_app", "plotly_js_path"]

log = logging.getLogger("exotwin.app")


def warn_if_twin_uncompiled() -> bool:
    """Log a warning when the twin's compiled stage is not in use (the operator's cue).

    Simulations are then still exact (the Python path runs the same algorithm) but several
    times slower, so plans and their checks take seconds instead of milliseconds.

    Returns:
        True when the warning was logged.
    """
    from twin import native

    if native.load() is not None:
        return False
    log.warning(
        "the twin's compiled stage is not in use (%s): simulations run the Python path, "
        "several times slower; build it with 'exotwin native build'",
        native.status(),
    )
    return True


API_PREFIX = "/api/v1"
STATIC_DIR = REPO_ROOT / "static"

api_router = APIRouter()
api_router.include_router(login.router)
api_router.include_router(users.router)
api_router.include_router(patients.router)
api_router.include_router(plans.router)
api_router.include_router(simulations.router)
api_router.include_router(goal_routes.router)
api_router.include_router(analysis.router)
api_router.include_router(mirror.router)
api_router.include_router(course_routes.router)
api_router.include_router(utils.router)
api_router.include_router(setup_routes.router)


def plotly_js_path() -> Path:
    """The ``plotly.min.js`` bundled in the installed ``plotly`` Python package."""
    return Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))


def _error(status: int, detail: object) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": detail})


#: Refusals written to the audit log (401 is not: every page load without a session is one).
AUDITED_STATUSES = frozenset({403, 404, 413, 429})


async def _audit_refusal(request: Request, status: int, reason: str) -> None:
    engine = getattr(request.app.state, "engine", None)
    if engine is None or not request.url.path.startswith(API_PREFIX):
        return
    from app.core.audit import record_refusal

    try:
        await anyio.to_thread.run_sync(record_refusal, engine, request, status, reason)
    except Exception as exc:  # pragma: no cover - the refusal itself must still be answered
        log.warning("audit of a refusal failed: %s", exc)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code in AUDITED_STATUSES:
            await _audit_refusal(request, exc.status_code, str(exc.detail)[:300])
        headers = getattr(exc, "headers", None)
        if exc.status_code in (204, 304):
            return Response(status_code=exc.status_code, headers=headers)
        return JSONResponse(
            status_code=exc.status_code,
            content={"detail": json_safe(exc.detail)},
            headers=headers,
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        # JSON-safe echo: NaN/Infinity and unpaired surrogates in `input` must not turn the
        # 422 into a 500 (the JSON renderer refuses them).
        errors = []
        for error in exc.errors():
            item = {k: v for k, v in error.items() if k in ("loc", "msg", "type", "input", "ctx")}
            errors.append(json_safe(item))
        return _error(422, errors)

    @app.exception_handler(PatientNotFound)
    async def _not_found(request: Request, exc: PatientNotFound) -> JSONResponse:
        await _audit_refusal(request, 404, str(exc))
        return _error(404, str(exc))

    @app.exception_handler(VersionConflict)
    async def _conflict(request: Request, exc: VersionConflict) -> JSONResponse:
        # In the clinic's words: the patient's clinic code (not its id), and the edit is kept
        # in the page to reapply over the stored version.
        try:
            found = await anyio.to_thread.run_sync(
                store.get_patient, request.app.state.engine, exc.patient_id
            )
            code = found.code
        except PatientNotFound:
            code = None
        message = str(exc)
        if code is not None:
            now = (
                f"the stored one is version {exc.current_version}"
                if exc.current_version is not None
                else "it changed"
            )
            message = (
                f"patient {code} was changed by someone else (your edit is based on version "
                f"{exc.expected_version}, {now}); nothing was saved and your edit is kept: "
                "review it and save again to apply it over the stored version"
            )
        return _error(
            409,
            {
                "message": message,
                "code": code,
                "expected_version": exc.expected_version,
                "current_version": exc.current_version,
            },
        )

    @app.exception_handler(DuplicatePatientCode)
    async def _dup(_: Request, exc: DuplicatePatientCode) -> JSONResponse:
        return _error(409, str(exc))

    @app.exception_handler(InvalidDocument)
    async def _invalid(_: Request, exc: InvalidDocument) -> JSONResponse:
        return _error(422, [{"loc": ["body"], "msg": str(exc), "type": "invalid_document"}])

    @app.exception_handler(DeviceFitError)
    async def _fit(_: Request, exc: DeviceFitError) -> JSONResponse:
        return _error(422, [{"loc": ["body", "patient_id"], "msg": str(exc), "type": "device_fit"}])


class _SecurityHeaders:
    """Content-Security-Policy, ``nosniff``, ``no-referrer``, ``DENY`` framing, and
    ``Cache-Control: no-store`` on API answers — unless the route set its own."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        app = scope.get("app")

        async def send_with_headers(message: Any) -> None:
            if message["type"] == "http.response.start":
                viewer = getattr(app.state, "viewer", None) if app is not None else None
                frame = viewer.url if viewer is not None and viewer.running else "'none'"
                if path in DOCS_PATHS:
                    policy = DOCS_CSP  # Swagger UI from this server only (app.docs)
                else:
                    policy = (
                        "default-src 'self'; script-src 'self'; style-src 'self' "
                        f"'unsafe-inline'; img-src 'self' data: blob:; frame-src {frame}; "
                        "frame-ancestors 'none'; object-src 'none'; base-uri 'none'; "
                        "form-action 'self'"
                    )
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                wanted = [
                    (b"content-security-policy", policy),
                    (b"x-content-type-options", "nosniff"),
                    (b"referrer-policy", "no-referrer"),
                    (b"x-frame-options", "DENY"),
                ]
                if path.startswith(API_PREFIX):
                    wanted.append((b"cache-control", "no-store"))
                headers += [(k, v.encode("latin-1")) for k, v in wanted if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app.

    Args:
        settings: configuration; ``None`` reads ``EXOTWIN_*`` environment variables.

    Returns:
        The FastAPI application (use it as a context manager / under uvicorn so the
        lifespan runs).
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from app.core.db import make_engine, run_migrations
        from app.viewer import Viewer

        url = settings.resolved_database_url()
        if settings.migrate_on_startup:
            await anyio.to_thread.run_sync(run_migrations, url)
        # Handler threads and database pool sized together (issue 11: 80 concurrent
        # requests used to exhaust a 15-connection pool held by 40 threads).
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads
        app.state.engine = make_engine(
            url, pool_size=settings.db_pool_size(), max_overflow=4, pool_timeout=60
        )
        from app.core.audit import ReadAuditBatcher

        app.state.read_audit = ReadAuditBatcher(app.state.engine)
        app.state.login_limiter = DbLoginLimiter(
            app.state.engine, settings.login_max_attempts, settings.login_window_seconds
        )
        app.state.hash_pool = PasswordHashPool(
            settings.login_hash_concurrency, settings.login_queue_max
        )
        app.state.planner = Planner(settings)
        warn_if_twin_uncompiled()
        from app.session_records import purge_expired_recordings

        await anyio.to_thread.run_sync(
            purge_expired_recordings,
            app.state.engine,
            settings.data_dir,
            settings.recording_retention_days,
        )
        from app.session_records import RecordJobs

        # the measures of replayed and live sessions are derived off the request path; a
        # record still pending when the server last stopped is finished now
        app.state.record_jobs = RecordJobs(app.state.engine, settings, app.state.planner)
        recovered = await anyio.to_thread.run_sync(app.state.record_jobs.recover)
        if recovered:
            log.info("finishing the measures of pending session records %s", recovered)
        app.state.viewer = None
        if settings.viewer_enabled:
            viewer = Viewer(settings.viewer_host, settings.viewer_port)
            try:
                await anyio.to_thread.run_sync(viewer.start)
                app.state.viewer = viewer
                log.info("3D view on %s", viewer.url)
            except OSError as exc:  # pragma: no cover - no free port
                log.warning("3D view not started: %s", exc)
        from app.live import LiveManager

        app.state.live = LiveManager(app.state.viewer)
        from app.live.feed import LiveFeedBus

        # PostgreSQL: the live feed reaches streams on every worker (LISTEN/NOTIFY) and the
        # live slot is owned in the database; SQLite: off (one worker)
        app.state.live_bus = LiveFeedBus(app.state.engine, app.state.live)
        await anyio.to_thread.run_sync(app.state.live_bus.start)
        try:
            yield
        finally:
            await anyio.to_thread.run_sync(app.state.live.close)  # live threads joined
            await anyio.to_thread.run_sync(app.state.live_bus.close)
            if app.state.viewer is not None:
                await anyio.to_thread.run_sync(app.state.viewer.stop)
            await anyio.to_thread.run_sync(app.state.record_jobs.close)
            await anyio.to_thread.run_sync(app.state.planner.close)
            app.state.hash_pool.close()
            await anyio.to_thread.run_sync(app.state.read_audit.close)
            app.state.engine.dispose()

    app = FastAPI(
        title="exotwin planning service",
        version="0.1.0",
        description=(
            "Plan exoskeleton sessions on a patient-fitted digital twin. Degrees and mm at "
            "this API; SI inside the twin. The spasticity prior is a planning prior, not "
            "clinical truth."
        ),
        openapi_url=f"{API_PREFIX}/openapi.json",
        docs_url=None,  # served offline by app.docs (no CDN)
        redoc_url=None,
        lifespan=lifespan,
        telemetry=(
            None if settings.telemetry else {"tracing": False, "metrics": False, "logs": False}
        ),
    )
    install_offline_docs(app, f"{API_PREFIX}/openapi.json")
    app.state.settings = settings
    app.state.viewer = None
    _install_error_handlers(app)
    app.include_router(api_router, prefix=API_PREFIX)

    # Security headers as a pure ASGI middleware (set on ``http.response.start``): a
    # ``BaseHTTPMiddleware`` costs a task group and memory streams per request, a large
    # share of a cheap request's CPU under load (issue 11's load targets).
    app.add_middleware(_SecurityHeaders)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly_js() -> FileResponse:
        return FileResponse(plotly_js_path(), media_type="text/javascript")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    async def _guard_refused(scope: Scope, status: int, reason: str) -> None:
        await _audit_refusal(Request(scope), status, reason)

    # Outermost of the app's own middleware: before routing, body parsing and sign-in.
    app.add_middleware(
        RequestGuard,
        max_json_body_bytes=settings.max_json_body_bytes,
        max_upload_body_bytes=settings.max_upload_body_bytes,
        on_refused=_guard_refused,
    )
    return app
