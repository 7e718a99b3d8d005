"""Settings from the environment (prefix ``PREFSTUDY_``) behind a cached getter."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEV_SECRET = "dev-secret-change-me"
DEV_ADMIN_TOKEN = "dev-admin-token"
DEV_WORKER_TOKEN = "dev-worker-token"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PREFSTUDY_", env_file=None, extra="ignore")

    environment: str = "development"
    """development or production; production refuses the default secrets."""
    database_url: str = ""
    """SQLAlchemy URL; empty = SQLite at <data_dir>/prefstudy.db. postgresql+psycopg://... selects PostgreSQL."""
    data_dir: Path = Path("prefstudy-data")
    """Where the SQLite database and the content-hashed clips live."""
    secret_key: str = DEV_SECRET
    """Signs participant session cookies."""
    admin_token: str = DEV_ADMIN_TOKEN
    """Bearer token of the admin API (researchers, the oracle labeller)."""
    worker_token: str = DEV_WORKER_TOKEN
    """Bearer token with which trainer workers claim runs (each run then has its own token)."""
    lease_seconds: float = 30.0
    """A claimed run whose worker has not heartbeated for this long can be claimed by another worker."""
    max_clip_bytes: int = 5_000_000
    """Largest accepted clip upload."""
    long_poll_seconds: float = 20.0
    """Longest a worker's wait-for-labels request is held open."""
    cookie_secure: bool = False
    """Mark the session cookie Secure (set in production behind HTTPS)."""
    label_rate_per_s: float = 5.0
    """Labels a participant may post per second, sustained (people label a pair in a second or more)."""
    label_burst: int = 20
    """Labels a participant may post at once before the rate applies."""

    @model_validator(mode="after")
    def _refuse_default_secrets(self) -> Settings:
        if self.environment != "development":
            bad = [
                n
                for n, v, d in (
                    ("secret_key", self.secret_key, DEV_SECRET),
                    ("admin_token", self.admin_token, DEV_ADMIN_TOKEN),
                    ("worker_token", self.worker_token, DEV_WORKER_TOKEN),
                )
                if v == d
            ]
            if bad:
                raise ValueError(
                    f"default {', '.join(bad)} refused outside development: set PREFSTUDY_"
                    + ", PREFSTUDY_".join(b.upper() for b in bad)
                )
        return self

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'prefstudy.db').resolve()}"

    @property
    def clip_dir(self) -> Path:
        return self.data_dir / "clips"


@lru_cache
def get_settings() -> Settings:
    return Settings()
