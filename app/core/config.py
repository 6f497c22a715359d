"""One settings class for the whole service (environment prefix ``EXOTWIN_``)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["REPO_ROOT", "Settings", "get_settings"]

#: Repository root (the package is installed editable; urdf/ and static/ live here).
REPO_ROOT = Path(__file__).resolve().parents[2]


class Settings(BaseSettings):
    """Service configuration, read from ``EXOTWIN_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="EXOTWIN_", extra="ignore")

    #: Folder for the embedded SQLite database, fitted-device cache and logs.
    data_dir: Path = REPO_ROOT / "var"
    #: SQLAlchemy URL; empty means SQLite at ``data_dir/exotwin.db``.
    database_url: str = ""

    # --- planning service (service helper) ---------------------------------------------
    #: Run Alembic migrations when the app starts.
    migrate_on_startup: bool = True
    #: Lifetime of a sign-in session / bearer token, minutes.
    session_ttl_minutes: int = 480
    #: Mark the session cookie ``Secure`` (enable behind HTTPS).
    cookie_secure: bool = False
    #: Failed sign-ins allowed per (username, client IP) inside the window.
    login_max_attempts: int = 5
    #: Rate-limit window for failed sign-ins, seconds.
    login_window_seconds: int = 900
    #: Start the viser 3D view with the app.
    viewer_enabled: bool = True
    #: Bind address of the viser 3D view (loopback only by default).
    viewer_host: str = "127.0.0.1"
    #: First port tried for the viser 3D view (viser moves up if it is taken).
    viewer_port: int = 8081
    #: Threads that run simulations (never the event loop).
    simulation_workers: int = 2
    #: Patient-fitted tabulations kept in memory (LRU), one per patient version + contact.
    tabulation_cache_size: int = 32

    # --- hardening (issue 11) -------------------------------------------------------------
    #: Comma-separated addresses of reverse proxies whose ``X-Forwarded-For`` /
    #: ``X-Forwarded-Proto`` headers are trusted (``*`` = any). Empty (default): none, the
    #: peer address is the client address (rate limits and the audit log use it).
    forwarded_allow_ips: str = ""
    #: Largest request body that is not a multipart upload (JSON, forms), bytes.
    max_json_body_bytes: int = 1_000_000
    #: Largest ``multipart/form-data`` body (bag and dataset uploads), bytes.
    max_upload_body_bytes: int = 40_000_000
    #: Threads that run the (synchronous) API handlers per process; further requests wait
    #: on the event loop. The database pool is sized from it: ``request_threads +
    #: simulation_workers + 4`` connections, so a handler thread never waits for a
    #: connection that only another (queued) request could give back.
    request_threads: int = 32
    #: FastAPI's native OpenTelemetry (traces, metrics, logs through the globally
    #: configured providers). Off by default: the service ships no OpenTelemetry setup, and
    #: the per-request probe of the global providers was ~8% of a patient read's CPU.
    telemetry: bool = False
    #: Sign-in password hashes (argon2id, 64 MiB each) computed at once per process; further
    #: sign-ins wait in their own queue without holding a request slot.
    login_hash_concurrency: int = 2
    #: Sign-ins allowed to wait for a hash slot; beyond this the answer is 503 + Retry-After.
    login_queue_max: int = 64

    # --- session records (issue 15) ------------------------------------------------------
    #: Largest recording file kept with a session record, bytes.
    recording_max_bytes: int = 20_000_000
    #: Days a session's recording file is kept after the session ended (0 = keep for ever);
    #: the measures derived from it stay. Checked at start-up and on every new record.
    recording_retention_days: int = 0
    #: Whether a live (ROS) session writes its own recording (the accepted device messages,
    #: raw, as an MCAP file under the recordings folder) and leaves a session record on stop.
    live_recording: bool = True

    def forwarded_ips(self) -> list[str]:
        """The trusted proxy addresses (empty: none)."""
        return [ip.strip() for ip in self.forwarded_allow_ips.split(",") if ip.strip()]

    def db_pool_size(self) -> int:
        """Connections of the database pool per process (see ``request_threads``)."""
        return self.request_threads + max(1, self.simulation_workers) + 4

    def resolved_database_url(self) -> str:
        """The database URL in use (the SQLite default when none is set)."""
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.data_dir / 'exotwin.db').as_posix()}"


@lru_cache
def get_settings() -> Settings:
    """Settings singleton (tests build their own :class:`Settings`)."""
    return Settings()
