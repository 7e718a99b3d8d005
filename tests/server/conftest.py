"""Server test fixtures: a real database per test (SQLite file, or a PostgreSQL database cloned from a template
that `alembic upgrade head` built), the app behind FastAPI's TestClient, and small factories."""

from __future__ import annotations

import hashlib
import os
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest
from alembic import command
from alembic.config import Config
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from server.core.db import drop_database
from server.core.settings import Settings
from server.main import create_app

ROOT = Path(__file__).resolve().parents[2]
PG_ADMIN_URL = os.environ.get("PREFSTUDY_TEST_POSTGRES", "")
ADMIN = {"Authorization": "Bearer test-admin"}
WORKER = {"Authorization": "Bearer test-worker"}


def migrate(url: str) -> None:
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", url)
    command.upgrade(cfg, "head")


def _pg_url(db: str) -> str:
    base, _, _ = PG_ADMIN_URL.rpartition("/")
    return f"{base}/{db}"


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    if not PG_ADMIN_URL:
        if os.environ.get("CI"):
            pytest.fail("PREFSTUDY_TEST_POSTGRES is not set: .ci/run starts PostgreSQL and sets it")
        pytest.skip("PostgreSQL not configured (set PREFSTUDY_TEST_POSTGRES)")
    name = f"prefstudy_tmpl_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    migrate(_pg_url(name))
    yield name
    drop_database(admin, name)
    admin.dispose()


def scratch_database(prefix: str, template: str | None = None) -> Iterator[str]:
    """A PostgreSQL database of its own for one test (a copy of ``template`` when given, else empty): yields its URL,
    then drops it."""
    name = f"{prefix}{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    copy = f' TEMPLATE "{template}"' if template else ""
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"{copy}'))
    yield _pg_url(name)
    drop_database(admin, name)
    admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path) -> Iterator[str]:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'test.db'}"
        migrate(url)
        yield url
        return
    yield from scratch_database("prefstudy_t_", template=request.getfixturevalue("pg_template"))


@pytest.fixture(params=["sqlite", "postgresql"])
def empty_url(request, tmp_path) -> Iterator[str]:
    """An empty database of each kind, for migration tests that build the schema step by step."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'm.db'}"
        return
    if not PG_ADMIN_URL:
        pytest.skip("PostgreSQL not configured (set PREFSTUDY_TEST_POSTGRES)")
    yield from scratch_database("prefstudy_m_")


@pytest.fixture
def settings(db_url, tmp_path) -> Settings:
    return Settings(
        database_url=db_url,
        data_dir=tmp_path / "data",
        admin_token="test-admin",
        worker_token="test-worker",
        secret_key="test-secret",
        lease_seconds=30.0,
        long_poll_seconds=2.0,
        entry_burst=100_000,  # many entries from one test client; tests/server/test_entry.py tries the limit
        gc_freeze_at_start=False,  # hundreds of app starts in one process: each would pay a full collection
    )


@pytest.fixture
def app(settings):
    return create_app(settings)


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def study_body(**kw) -> dict:
    body = dict(
        slug="demo",
        title="Demo",
        env_id="metaworld/window-open",
        algo="adloss",
        feedback_budget=4,
        queries_per_session=2,
        feedback_every=500,
        segment_length=10,
        steps=2000,
        consent_text="You may stop at any time.",
        consent_version="1",
        task_text="Open the window.",
        allowed_answers=["left", "right"],
        require_signed_links=False,  # plain ?pid= entries; tests/server/test_entry.py tries signed links
    )
    body.update(kw)
    return body


def fake_mp4(seed: int) -> tuple[str, bytes]:
    body = b"\x00\x00\x00\x18ftypisom" + hashlib.sha256(str(seed).encode()).digest() * 4
    return hashlib.sha256(body).hexdigest(), body


def upload_clips(client: TestClient, base: str, headers: dict[str, str], seeds: Iterable[int]) -> list[str]:
    """Upload a fake clip per seed (:func:`fake_mp4`) to the run at ``base`` (``/api/trainer/runs/<id>``) with its
    token's ``headers``; returns their sha256s in order."""
    shas = []
    for seed in seeds:
        sha, body = fake_mp4(seed)
        r = client.put(f"{base}/clips/{sha}", content=body, headers=headers)
        assert r.status_code == 204, r.text
        shas.append(sha)
    return shas
