"""SQLite's write-ahead log is checkpointed by a thread of the server's own (server/core/db.py:
BackgroundCheckpoints), not inside the commits of labels and uploads: the app's connections make no automatic
checkpoints, the thread copies what was committed into the database file, and ``sqlite_checkpoint_interval_s`` 0
leaves SQLite's automatic checkpoints as they are. PostgreSQL has none of this."""

from __future__ import annotations

import shutil
import sqlite3
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.main import create_app
from tests.server.conftest import ADMIN, study_body
from tests.server.test_release import arrays, claim, npz


def sqlite_only(db_url: str) -> Path:
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite's write-ahead log (PostgreSQL checkpoints by itself)")
    return Path(db_url.split("///", 1)[1])


def autocheckpoint(app) -> int:
    with app.state.engine.connect() as c:
        return c.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar_one()


def slugs_in_the_database_file(path: Path, tmp_path: Path) -> set[str]:
    """The studies the database file itself holds, without its write-ahead log: what has been checkpointed."""
    alone = tmp_path / "alone.db"
    shutil.copyfile(path, alone)  # the -wal file is not copied: only the checkpointed pages are read
    conn = sqlite3.connect(alone)
    try:
        return {slug for (slug,) in conn.execute("SELECT slug FROM studies")}
    finally:
        conn.close()


def test_the_servers_thread_checkpoints_and_no_commit_does(settings, db_url, tmp_path):
    path = sqlite_only(db_url)
    app = create_app(settings.model_copy(update={"sqlite_checkpoint_interval_s": 0.05}))
    with TestClient(app) as client:
        assert autocheckpoint(app) == 0
        before = app.state.checkpoints.checkpoints
        assert client.post("/api/admin/studies", json=study_body(slug="first"), headers=ADMIN).status_code == 201
        deadline = time.monotonic() + 30
        while "first" not in slugs_in_the_database_file(path, tmp_path) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "first" in slugs_in_the_database_file(path, tmp_path)
        assert app.state.checkpoints.checkpoints > before
        thread = app.state.checkpoints._thread
        assert thread is not None and thread.is_alive()
    assert not thread.is_alive()  # stopped with the app


def test_interval_zero_leaves_sqlites_own_checkpoints(settings, db_url):
    sqlite_only(db_url)
    app = create_app(settings.model_copy(update={"sqlite_checkpoint_interval_s": 0.0}))
    with TestClient(app):
        assert autocheckpoint(app) == 1000  # SQLite's default
        assert app.state.checkpoints._thread is None


def test_no_commit_checkpoints_however_much_log_it_fills(settings, db_url, tmp_path):
    """Two segment uploads of about 2.6 MB each: more than the 1,000 pages of log after which SQLite's own
    automatic checkpoint would copy them in the commit that passed it (and does, with interval 0). With the
    server's thread (a long interval here), the database file has none of them, and the app reads both."""
    path = sqlite_only(db_url)
    for interval, checkpointed in ((3600.0, 0), (0.0, 2)):
        app = create_app(settings.model_copy(update={"sqlite_checkpoint_interval_s": interval}))
        with TestClient(app) as client:
            slug = f"big{int(interval)}"
            body = study_body(slug=slug, segment_length=500, queries_per_session=2, feedback_budget=2)
            assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
            r = client.post(f"/api/studies/{slug}/enter", json={"PROLIFIC_PID": f"PID-{slug}", "STUDY_ID": "s",
                                                              "SESSION_ID": "x"})  # fmt: skip
            assert r.status_code == 200, r.text
            assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
            base, h = claim(client)
            assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 2}, headers=h).status_code \
                == 201  # fmt: skip
            for pos in (0, 1):
                archive = npz(arrays(pos, length=500, obs=720))
                assert 2_500_000 < len(archive) < 4_000_000
                r = client.put(f"{base}/sessions/0/pairs/{pos}/segments", content=archive, headers=h,
                               params={"segment0": f"e{pos}:t0", "segment1": f"e{pos}:t1"})  # fmt: skip
                assert r.status_code == 201, r.text
            run = int(base.rsplit("/", 1)[1])
            with app.state.engine.connect() as c:
                stored = c.exec_driver_sql(f"SELECT count(*) FROM pair_segments WHERE run_id = {run}").scalar_one()
            assert stored == 2
            alone = tmp_path / "alone.db"
            shutil.copyfile(path, alone)
            conn = sqlite3.connect(alone)
            try:
                in_file = conn.execute(f"SELECT count(*) FROM pair_segments WHERE run_id = {run}").fetchone()[0]
            finally:
                conn.close()
            assert in_file == checkpointed, (interval, in_file)
