"""Settings from the environment (prefix ``PREFSTUDY_``) behind a cached getter."""

from __future__ import annotations

import ipaddress
from functools import lru_cache
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEV_SECRET = "dev-secret-change-me"
DEV_ADMIN_TOKEN = "dev-admin-token"
DEV_WORKER_TOKEN = "dev-worker-token"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PREFSTUDY_", env_file=None, extra="ignore")

    environment: str = "development"
    """development (local only) or production; any environment but development refuses the default secrets and
    marks cookies Secure."""
    database_url: str = ""
    """SQLAlchemy URL; empty = SQLite at <data_dir>/prefstudy.db. postgresql+psycopg://... selects PostgreSQL."""
    data_dir: Path = Path("prefstudy-data")
    """Where the SQLite database and the content-hashed clips live."""
    sqlite_synchronous: Literal["NORMAL", "FULL"] = "NORMAL"
    """SQLite only: NORMAL keeps every acknowledged label through a killed or crashed server process, and an
    operating-system crash or power loss may lose the last ones (no fsync per commit); FULL fsyncs every commit, so
    they survive a power loss too, at one fsync per label (docs/operations.md, "How the server stores data")."""
    sqlite_checkpoint_interval_s: float = Field(default=1.0, ge=0.0)
    """SQLite only: the server copies the write-ahead log into the database file (a passive checkpoint) this often,
    in a thread of its own, so no label's commit does it while holding the writer lock; 0: SQLite checkpoints in
    the commit that fills 1,000 pages of log, as it does by default (docs/benchmarks.md, "Tenth pass")."""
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
    """Mark the session cookies Secure (HTTPS only). Forced on outside local development (any environment but
    development, or `prefstudy serve` on a non-loopback address)."""
    public_origin: str = ""
    """The origin browsers reach the server at, scheme://host[:port] (e.g. https://study.example.org); browser writes
    whose Origin differs are refused. Set it behind a reverse proxy; empty = the request's Host header."""
    label_rate_per_s: float = 5.0
    """Labels a participant may post per second, sustained (people label a pair in a second or more)."""
    label_burst: int = 20
    """Labels a participant may post at once before the rate applies."""
    participant_session_seconds: int = 60 * 60 * 24 * 30
    """How long a participant's session cookie is valid, checked by the server on every request (the signed cookie
    carries its time of issue); after it the participant opens their study link again."""
    entry_rate_per_min: float = 30.0
    """Study entries and consents a client (IP address) may make per minute, sustained; more are a 429."""
    entry_burst: int = 30
    """Study entries and consents a client may make at once before the rate applies."""
    gil_switch_interval_ms: float = Field(default=0.5, gt=0, le=100)
    """Python's thread switch interval in each server process (sys.setswitchinterval, set at start; Python's own
    default is 5 ms): how long the event loop waits for the GIL while a request thread computes, and the other way
    round. Shorter answers requests sooner under load (docs/benchmarks.md, "Fourth pass")."""
    gc_freeze_at_start: bool = True
    """Collect once at start and then keep what the started process holds out of the garbage collector's full
    passes (``gc.freeze``; each pass would stop every request for about 70 ms: docs/benchmarks.md, "Fifth pass").
    Off only where many apps start in one process (the tests), as each start pays a full collection."""

    @model_validator(mode="after")
    def _refuse_default_secrets(self) -> Settings:
        if not self.local_development:
            self.cookie_secure = True  # HTTPS only: a session cookie never travels in clear outside development
            bad = self.default_secrets()
            if bad:
                raise ValueError(
                    f"default {', '.join(bad)} refused outside development: set PREFSTUDY_"
                    + ", PREFSTUDY_".join(b.upper() for b in bad)
                )
        return self

    @model_validator(mode="after")
    def _normalise_public_origin(self) -> Settings:
        if self.public_origin:
            self.public_origin = normalise_origin(self.public_origin)
        return self

    @property
    def local_development(self) -> bool:
        return self.environment == "development"

    def default_secrets(self) -> list[str]:
        """The names of the secrets still at their published development defaults."""
        return [
            n
            for n, v, d in (
                ("secret_key", self.secret_key, DEV_SECRET),
                ("admin_token", self.admin_token, DEV_ADMIN_TOKEN),
                ("worker_token", self.worker_token, DEV_WORKER_TOKEN),
            )
            if v == d
        ]

    def for_listening(self, host: str) -> Settings:
        """These settings for a server listening on ``host``: on a non-loopback address the server is reachable
        from other machines, so the default secrets are refused (ValueError) and cookies are Secure, whatever the
        environment."""
        if is_loopback(host):
            return self
        bad = self.default_secrets()
        if bad:
            raise ValueError(
                f"refusing to listen on {host} with the default {', '.join(bad)}: set PREFSTUDY_"
                + ", PREFSTUDY_".join(b.upper() for b in bad)
                + " (or listen on 127.0.0.1)"
            )
        return self.model_copy(update={"cookie_secure": True})

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'prefstudy.db').resolve()}"

    @property
    def clip_dir(self) -> Path:
        return self.data_dir / "clips"


def is_loopback(host: str) -> bool:
    """Whether a listening address is reachable only from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name other than localhost: it may resolve to anything
        return False


def normalise_origin(origin: str) -> str:
    """scheme://host[:port] in lowercase, without a default port (as browsers send Origin); ValueError otherwise."""
    parts = urlsplit(origin.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/"):
        raise ValueError(f"public_origin must be scheme://host[:port], not {origin!r}")
    port = parts.port
    default = {"http": 80, "https": 443}[parts.scheme]
    host = parts.hostname if ":" not in parts.hostname else f"[{parts.hostname}]"
    return f"{parts.scheme}://{host}" + (f":{port}" if port and port != default else "")


@lru_cache
def get_settings() -> Settings:
    return Settings()
