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
