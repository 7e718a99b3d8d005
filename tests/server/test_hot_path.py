"""The participant hot path's mechanisms, on SQLite and PostgreSQL: signed clip URLs (served on the signature, the
cookie path still refusing anyone else's clip), the counters that replace COUNTs (exactly once, duplicates not
counted), long-polls that are woken by the last label instead of asking the database every 0.2 s, and SQLite's
writer: participants' writes before waiting workers' writes, its synchronous level a setting; on PostgreSQL, wake-ups
that travel between server processes (LISTEN/NOTIFY)."""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import create_engine, event, func, select, text

from server.cli import wait_healthy
from server.core.all_models import FeedbackSession, Label, Participant
from server.core.db import WriterLock, engine_writer_locks, make_engine
from server.core.notify import Notifier, PostgresBridge
from server.core.security import CLIP_URL_WINDOW_S, clip_signature, clip_url_expiry
from server.core.settings import Settings
from server.main import create_app
from server.queries import router as queries_router
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def setup_one(client: TestClient, size: int = 2) -> dict:
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    upload_session(client, run, size=size)
    return run


def test_signed_clip_urls_serve_without_a_cookie_and_nothing_else(client: TestClient, app, settings):
    setup_one(client)
    q = client.get("/api/me/next").json()["query"]
    sha, url = q["left_clip"], q["left_url"]
    assert url.startswith(f"/api/clips/{sha}.mp4?p=") and q["right_url"] != url
    anonymous = TestClient(app)  # no cookie at all: the signature alone authorises, as a reverse proxy would
    r = anonymous.get(url)
    assert r.status_code == 200 and r.content[4:8] == b"ftyp" and "immutable" in r.headers["cache-control"]
    assert anonymous.get(url, headers={"If-None-Match": f'"{sha}"'}).status_code == 304
    # a signature for another clip, a changed participant or expiry, an expired one: the cookie path decides (401)
    other = q["right_clip"]
    assert anonymous.get(url.replace(sha, other)).status_code == 401
    pid = url.split("p=")[1].split("&")[0]
    assert anonymous.get(url.replace(f"p={pid}", f"p={int(pid) + 1}")).status_code == 401
    e = clip_url_expiry(time.time())
    assert anonymous.get(url.replace(f"e={e}", f"e={e + CLIP_URL_WINDOW_S}")).status_code == 401
    expired = e - 3 * CLIP_URL_WINDOW_S
    stale = f"/api/clips/{sha}.mp4?p={pid}&e={expired}&s={clip_signature(settings, sha, int(pid), expired)}"
    assert anonymous.get(stale).status_code == 401
    assert client.get(stale).status_code == 200  # its owner still gets it by cookie
    # another participant: no signature for this clip, and the cookie path refuses them
    enter(anonymous, "bob")
    assert anonymous.get(f"/api/clips/{sha}.mp4").status_code == 404
    assert anonymous.get(stale).status_code == 404
    anonymous.close()


def test_counters_count_each_label_once(client: TestClient, app):
    setup_one(client, size=3)
    seen = []
    for _ in range(3):
        q = client.get("/api/me/next").json()["query"]
        seen.append(q["query_id"])
        body = {"query_id": q["query_id"], "choice": "left", "response_ms": 500}
        assert client.post("/api/me/labels", json=body).status_code == 201
        assert client.post("/api/me/labels", json=body).status_code == 200  # a repeat: stored and counted once
        wrong = client.post("/api/me/labels", json={**body, "choice": "right"})
        assert wrong.status_code == 409
    with app.state.sessionmaker() as s:
        fs = s.scalars(select(FeedbackSession)).one()
        p = s.scalars(select(Participant)).one()
        n = s.scalar(select(func.count()).select_from(Label))
        assert (n, fs.labelled, p.labels_given, fs.status) == (3, 3, 3, "labelled")
        assert fs.completed_at is not None
    assert client.get("/api/me/next").json()["labels_given"] == 3


def count_statements(app):
    seen: list[str] = []

    def before(_conn, _cursor, statement, *_args) -> None:
        seen.append(statement)

    event.listen(app.state.engine, "before_cursor_execute", before)
    return seen, lambda: event.remove(app.state.engine, "before_cursor_execute", before)


def test_a_long_poll_looks_at_the_database_twice_while_nothing_happens(client: TestClient, app):
    run = setup_one(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    seen, stop = count_statements(app)
    try:
        r = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", params={"wait": 1.5}, headers=h)
    finally:
        stop()
    assert r.status_code == 200 and not r.json()["complete"]
    # once when it arrives and once at its deadline (polling every 0.2 s would have made 7 or more looks)
    looks = [s for s in seen if "FROM labels" in s or "JOIN labels" in s]
    assert len(looks) == 2, seen


def hold_long_polls(monkeypatch, settings) -> None:
    """Long-polls held up to a minute, looking at the database again only after an hour: within the test's
    30 s only a wake-up can answer one."""
    monkeypatch.setattr(queries_router, "LONG_POLL_RECHECK_S", 3600.0)
    monkeypatch.setattr(settings, "long_poll_seconds", 60.0)


def test_a_long_poll_is_answered_by_the_last_label(client: TestClient, app, settings, monkeypatch):
    hold_long_polls(monkeypatch, settings)
    run = setup_one(client, size=1)
    h = {"Authorization": f"Bearer {run['token']}"}
    q = client.get("/api/me/next").json()["query"]
    out: dict = {}

    def poll() -> None:
        worker = TestClient(app)
        url = f"/api/trainer/runs/{run['run_id']}/sessions/0/labels"
        out["r"] = worker.get(url, params={"wait": 60}, headers=h)

    seen, stop = count_statements(app)
    t = threading.Thread(target=poll)
    t.start()
    try:
        deadline = time.monotonic() + 30
        while not [s for s in seen if "JOIN labels" in s] and time.monotonic() < deadline:
            time.sleep(0.02)  # until the long-poll has looked once (and so listens)
        r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "right", "response_ms": 5})
        assert r.status_code == 201
        t.join(timeout=30)
    finally:
        stop()
    assert not t.is_alive(), "the long-poll was not answered"
    body = out["r"].json()
    assert body["complete"] and [lab["choice"] for lab in body["labels"]] == ["right"]
    # woken once: it looked when it arrived and once more after the label (not every 0.2 s)
    assert len([s for s in seen if "JOIN labels" in s]) == 2, seen


def test_a_dropped_postgresql_connection_is_retried_not_pinged(client: TestClient, app, db_url):
    """No pre-ping per checkout: when the server has dropped the pool's connections (a restart, an idle timeout),
    the hot path's first statement fails, the pool is invalidated and the request runs again on a new connection."""
    if not db_url.startswith("postgresql"):
        return  # SQLite has no server to drop connections
    assert app.state.engine.pool._pre_ping is False
    setup_one(client, size=2)
    assert client.get("/api/me/next").status_code == 200  # the pool holds a connection now
    dbname = db_url.rsplit("/", 1)[1]
    killer = create_engine(db_url.rsplit("/", 1)[0] + "/postgres", isolation_level="AUTOCOMMIT")
    with killer.connect() as c:
        dropped = c.execute(
            text("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE datname = :d"), {"d": dbname}
        ).scalar_one()
    killer.dispose()
    assert dropped >= 1
    r = client.get("/api/me/next")
    assert r.status_code == 200, r.text
    q = r.json()["query"]
    with killer.connect() as c:
        c.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = :d"), {"d": dbname})
    killer.dispose()
    r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
    assert r.status_code == 201, r.text
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Label)) == 1


def test_a_long_poll_is_answered_when_the_participant_ends_the_study(client: TestClient, app, settings, monkeypatch):
    hold_long_polls(monkeypatch, settings)
    run = setup_one(client, size=2)
    h = {"Authorization": f"Bearer {run['token']}"}
    out: dict = {}

    def poll() -> None:
        url = f"/api/trainer/runs/{run['run_id']}/sessions/0/labels"
        out["r"] = TestClient(app).get(url, params={"wait": 60}, headers=h)

    seen, stop = count_statements(app)
    t = threading.Thread(target=poll)
    t.start()
    try:
        deadline = time.monotonic() + 30
        while not [s for s in seen if "JOIN labels" in s] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert client.post("/api/me/finish", json={"reason": "stop"}).status_code == 200
        t.join(timeout=30)
    finally:
        stop()
    assert not t.is_alive(), "the long-poll was not answered"
    body = out["r"].json()
    assert body["complete"] and body["participant_finished"] and body["labels"] == []


# ---- SQLite's writer: participants before workers, and the synchronous setting


def test_participants_writes_go_before_waiting_workers_writes_but_never_starve_them():
    lock = WriterLock()
    lock.MAX_PASSES = 2
    order: list[str] = []

    def writer(name: str, background: bool) -> threading.Thread:
        def go() -> None:
            lock.acquire(background=background)
            order.append(name)
            lock.release()

        t = threading.Thread(target=go)
        t.start()
        return t

    def until(cond) -> None:
        deadline = time.monotonic() + 10
        while not cond():
            assert time.monotonic() < deadline, "a writer never queued"
            time.sleep(0.005)

    lock.acquire()  # a write in progress
    threads = [writer("upload", True)]
    until(lambda: lock.waiting(True) == 1)
    for k in range(3):
        threads.append(writer(f"label{k}", False))
        until(lambda k=k: lock.waiting(False) == k + 1)
    lock.release()
    for t in threads:
        t.join(timeout=10)
    # two labels that came after the upload go first (MAX_PASSES), then the upload, then the last label
    assert [n[:5] for n in order] == ["label", "label", "uploa", "label"], order


def test_workers_requests_write_as_background_and_participants_do_not(client: TestClient, app, db_url, monkeypatch):
    if not db_url.startswith("sqlite"):
        return  # the writer lock is SQLite's
    lock = engine_writer_locks[app.state.engine]
    seen: list[bool] = []
    real = lock.acquire

    def acquire(background: bool = False) -> None:
        seen.append(background)
        real(background)

    monkeypatch.setattr(lock, "acquire", acquire)
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "alice")
    seen.clear()
    run = claim(client)  # the claim and the uploads: a worker's requests
    upload_session(client, run, size=1)
    assert seen and all(seen), seen
    seen.clear()
    q = client.get("/api/me/next").json()["query"]
    r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
    assert r.status_code == 201, r.text
    assert seen == [False]
    seen.clear()
    h = {"Authorization": f"Bearer {run['token']}"}
    r = client.post(f"/api/trainer/runs/{run['run_id']}/heartbeat", json={"step": 1, "phase": "train"}, headers=h)
    assert r.status_code == 200, r.text
    assert seen == [True]


def test_sqlite_synchronous_is_the_servers_setting(tmp_path):
    def level(**kw) -> int:
        (tmp_path / "d").mkdir(exist_ok=True)
        s = Settings(data_dir=tmp_path / "d", **kw)
        app = create_app(s)
        with app.state.engine.connect() as c:
            out = c.exec_driver_sql("PRAGMA synchronous").scalar()
        app.state.engine.dispose()
        return out

    assert level() == 1  # NORMAL: no fsync per commit; a killed process still loses nothing (WAL)
    assert level(sqlite_synchronous="FULL") == 2
    with pytest.raises(ValidationError, match="sqlite_synchronous"):
        Settings(sqlite_synchronous="OFF")
    with pytest.raises(ValueError, match="sqlite_synchronous must be one of NORMAL, FULL, not 'OFF'"):
        make_engine(f"sqlite:///{tmp_path / 'x.db'}", sqlite_synchronous="OFF")


def test_a_label_acknowledged_with_synchronous_normal_survives_a_killed_process(tmp_path):
    """NORMAL's promise, checked: a child process commits a label-sized write and is killed (SIGKILL) right after
    the commit returned; the row is there when the database is opened again."""
    db = tmp_path / "k.db"
    child = (
        "import os, signal, sys\n"
        "from server.core.db import make_engine\n"
        "e = make_engine(sys.argv[1], sqlite_synchronous='NORMAL')\n"
        "with e.connect() as c:\n"
        "    c.exec_driver_sql('CREATE TABLE t (x INTEGER)')\n"
        "    c.commit()\n"
        "    c.exec_driver_sql('INSERT INTO t VALUES (42)')\n"
        "    c.commit()\n"
        "    print('acknowledged', flush=True)\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    out = subprocess.run([sys.executable, "-c", child, f"sqlite:///{db}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == -9 and "acknowledged" in out.stdout, out.stderr
    assert (tmp_path / "k.db-wal").exists()  # not checkpointed: the row lives only in the WAL
    with sqlite3.connect(db) as c:
        assert c.execute("SELECT x FROM t").fetchall() == [(42,)]


# ---- wake-ups across server processes (PostgreSQL LISTEN/NOTIFY)


def test_a_label_taken_by_another_server_process_answers_the_long_poll_at_once(
    client: TestClient, app, db_url, settings, monkeypatch
):
    """Two server processes on one PostgreSQL database: this test's app holds the worker's long-poll (its recheck
    set to an hour), a real `prefstudy serve` process takes the participant's last label; only its NOTIFY can answer
    the long-poll in time."""
    if not db_url.startswith("postgresql"):
        return  # one SQLite server process: nothing to bridge
    hold_long_polls(monkeypatch, settings)
    assert app.state.wake_bridge.listening.wait(10), "this app's listener never connected"
    run = setup_one(client, size=1)
    q = client.get("/api/me/next").json()["query"]
    port = free_port()
    env = {
        **os.environ,
        "PREFSTUDY_DATABASE_URL": db_url,
        "PREFSTUDY_DATA_DIR": str(settings.data_dir),
        "PREFSTUDY_SECRET_KEY": settings.secret_key,  # the participant's cookie is valid on both processes
        "PREFSTUDY_ADMIN_TOKEN": settings.admin_token,
        "PREFSTUDY_WORKER_TOKEN": settings.worker_token,
    }
    other = subprocess.Popen([sys.executable, "-m", "prefstudy", "serve", "--port", str(port)], env=env)
    out: dict = {}
    try:
        base = f"http://127.0.0.1:{port}"
        wait_healthy(base, other, 60)

        def poll() -> None:
            url = f"/api/trainer/runs/{run['run_id']}/sessions/0/labels"
            out["r"] = TestClient(app).get(
                url, params={"wait": 60}, headers={"Authorization": f"Bearer {run['token']}"}
            )

        seen, stop = count_statements(app)
        t = threading.Thread(target=poll)
        t.start()
        try:
            deadline = time.monotonic() + 30
            while not [s for s in seen if "JOIN labels" in s] and time.monotonic() < deadline:
                time.sleep(0.02)  # until the long-poll has looked once (and so listens)
            cookies = {k: v for k, v in client.cookies.items()}
            with httpx.Client(base_url=base, cookies=cookies) as participant:
                r = participant.post(
                    "/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5}
                )
            assert r.status_code == 201, r.text
            t.join(timeout=30)
        finally:
            stop()
        assert not t.is_alive(), "the long-poll was not answered: the other process's wake-up did not arrive"
    finally:
        other.terminate()
        other.wait(timeout=20)
    body = out["r"].json()
    assert body["complete"] and [lab["choice"] for lab in body["labels"]] == ["left"]


def test_a_wake_up_bridge_ignores_its_own_and_malformed_notifications(db_url):
    if not db_url.startswith("postgresql"):
        return
    engine = create_engine(db_url)
    target = Notifier()
    bridge = PostgresBridge(engine, target)
    woken: list = []
    target.wake_here = woken.append  # type: ignore[method-assign]
    own = json.dumps({"s": bridge.sender, "k": ["session", 1, 0]})
    bridge.deliver(own)  # its own: this process woke its listeners already
    bridge.deliver("not json")
    bridge.deliver('{"k": ["run", 1]}')
    assert woken == []
    bridge.deliver('{"s": "another", "k": ["session", 1, 0]}')
    assert woken == [("session", 1, 0)]
    engine.dispose()


def test_a_started_app_keeps_what_it_holds_out_of_the_collectors_full_passes(settings):
    """At start (the lifespan, which each server process runs) the objects the process holds are frozen
    (``gc.freeze``): a full collection no longer scans them, a pause of about 70 ms each on a process of this size.
    An app served inside another program (this test) undoes its own freeze when it stops, and leaves a freeze the
    program made before it (a pre-fork server's) in place; ``gc_freeze_at_start = false`` (the tests' settings)
    does nothing to the collector."""
    import gc

    settings = settings.model_copy(update={"gc_freeze_at_start": True})
    gc.unfreeze()
    with TestClient(create_app(settings)) as c:
        assert c.get("/healthz").status_code == 200
        assert gc.get_freeze_count() > 10_000  # modules, mappers, schemas: well over ten thousand objects
    assert gc.get_freeze_count() == 0
    gc.freeze()  # the program's own freeze, before the app starts
    try:
        held = gc.get_freeze_count()
        with TestClient(create_app(settings)) as c:
            assert c.get("/healthz").status_code == 200
        assert gc.get_freeze_count() >= held
        gc.unfreeze()
        with TestClient(create_app(settings.model_copy(update={"gc_freeze_at_start": False}))) as c:
            assert c.get("/healthz").status_code == 200
            assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()
