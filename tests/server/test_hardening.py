"""Issue 20's server items on SQLite and PostgreSQL: the cross-site check believes the browser's Sec-Fetch-Site and a
configured public origin, never X-Forwarded-Host; a reachable server refuses the default secrets; run tokens (403 for
a wrong, foreign or superseded token, nothing written by a finished run's, the check in the write's transaction);
two last labels at once complete their session once (real HTTP, concurrent requests); a re-uploaded pair that
differs is refused; clip and SQLite durability."""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import timedelta

import httpx
import pytest
import uvicorn
from sqlalchemy import event, func, select
from sqlalchemy.orm import Session

from server.core.all_models import Clip, FeedbackSession, Label, QueryPair, Run
from server.core.db import engine_writer_locks, make_engine
from server.core.settings import Settings
from server.main import create_app
from server.queries.service import clip_path
from server.runs.schemas import Progress
from server.runs.service import authenticate_run, heartbeat
from tests.server.conftest import ADMIN, ROOT, fake_mp4, study_body
from tests.server.test_api import claim, enter, setup_one, upload_session

# ---- the cross-site check (items 1 and 3)


def test_same_origin_browser_posts_pass_even_with_origin_null(client):
    """Chromium posts a form of a no-referrer page with `Origin: null`; its Sec-Fetch-Site says same-origin."""
    r = client.post(
        "/admin/login",
        data={"token": "test-admin", "next": "/admin"},
        headers={"Origin": "null", "Sec-Fetch-Site": "same-origin"},
        follow_redirects=False,
    )
    assert r.status_code == 303 and "prefstudy_admin" in r.cookies
    for fetch_site in ("cross-site", "same-site"):
        r = client.post("/admin/login", data={"token": "test-admin"}, headers={"Sec-Fetch-Site": fetch_site})
        assert r.status_code == 403 and r.json()["detail"] == "cross-site request refused"
    # a browser without Sec-Fetch-Site: Origin null is still refused
    assert client.post("/admin/login", data={"token": "test-admin"}, headers={"Origin": "null"}).status_code == 403


def test_admin_pages_send_a_referrer_policy_that_keeps_origin(client):
    assert client.get("/admin/login").headers["referrer-policy"] == "same-origin"


def test_x_forwarded_host_is_not_trusted(client):
    """Any client can send X-Forwarded-Host; the Origin is compared with the Host (or the public origin)."""
    client.post("/api/admin/studies", json=study_body(), headers=ADMIN)
    client.post("/api/studies/demo/enter", json={"pid": "zoe"})
    body = {"agree": True, "consent_version": "1"}
    h = {"Origin": "https://evil.example", "X-Forwarded-Host": "evil.example"}
    r = client.post("/api/me/consent", json=body, headers=h)
    assert r.status_code == 403 and r.json()["detail"] == "cross-site request refused"


@pytest.fixture
def proxied(settings) -> Iterator[httpx.Client]:
    from fastapi.testclient import TestClient

    app = create_app(settings.model_copy(update={"public_origin": "https://study.example.org"}))
    with TestClient(app, base_url="http://server:8000") as c:
        yield c


def test_behind_a_proxy_the_configured_public_origin_decides(proxied):
    proxied.post("/api/admin/studies", json=study_body(), headers=ADMIN)
    proxied.post("/api/studies/demo/enter", json={"pid": "zoe"})
    body = {"agree": True, "consent_version": "1"}
    for origin in ("http://server:8000", "https://evil.example", "http://study.example.org"):
        h = {"Origin": origin, "X-Forwarded-Host": "study.example.org"}
        assert proxied.post("/api/me/consent", json=body, headers=h).status_code == 403, origin
    r = proxied.post("/api/me/consent", json=body, headers={"Origin": "https://study.example.org"})
    assert r.status_code == 200


def test_public_origin_is_normalised_and_checked():
    s = Settings(public_origin="HTTPS://Study.Example.org:443/")
    assert s.public_origin == "https://study.example.org"
    assert Settings(public_origin="http://h:8080").public_origin == "http://h:8080"
    with pytest.raises(ValueError):
        Settings(public_origin="study.example.org/path")


# ---- default secrets on a reachable server (item 2)


def test_default_secrets_are_refused_on_a_reachable_address():
    s = Settings()
    assert s.for_listening("127.0.0.1") is s and s.for_listening("localhost") is s and not s.cookie_secure
    for host in ("0.0.0.0", "::", "192.168.1.5", "study.example.org"):
        with pytest.raises(ValueError, match="PREFSTUDY_SECRET_KEY, PREFSTUDY_ADMIN_TOKEN, PREFSTUDY_WORKER_TOKEN"):
            s.for_listening(host)
    own = Settings(secret_key="k", admin_token="a", worker_token="w")
    assert own.for_listening("0.0.0.0").cookie_secure  # reachable: Secure cookies


def test_outside_development_cookies_are_secure(settings):
    from fastapi.testclient import TestClient

    prod = settings.model_copy(update={"environment": "production"})
    prod = Settings.model_validate(prod.model_dump())
    assert prod.cookie_secure
    with TestClient(create_app(prod), base_url="https://testserver") as c:
        r = c.post("/admin/login", data={"token": "test-admin"}, follow_redirects=False)
        assert r.status_code == 303 and "secure" in r.headers["set-cookie"].lower()


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_serve_on_0000_with_default_secrets_exits_with_one_line(db_url, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFSTUDY_")}
    env.update(PREFSTUDY_DATA_DIR=str(tmp_path), PYTHONPATH=str(ROOT))
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    p = subprocess.run(
        [sys.executable, "-m", "prefstudy", "serve", "--host", "0.0.0.0", "--port", str(port)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("prefstudy serve: error: refusing to listen on 0.0.0.0 with the default secret_key")
    assert "Traceback" not in p.stderr


# ---- run tokens (item 4)


def test_wrong_foreign_and_unknown_run_tokens_get_403_alike(client, app):
    run, _ = setup_one(client)
    rid = run["run_id"]
    answers = []
    for url, token in (
        (f"/api/trainer/runs/{rid}/heartbeat", "not-the-token"),
        (f"/api/trainer/runs/{rid + 999}/heartbeat", run["token"]),  # a run that does not exist
        (f"/api/trainer/runs/{rid + 999}/heartbeat", "not-the-token"),
    ):
        r = client.post(url, json={}, headers={"Authorization": f"Bearer {token}"})
        answers.append((r.status_code, r.json()["detail"]))
    assert len(set(answers)) == 1 and answers[0][0] == 403, answers
    assert client.post(f"/api/trainer/runs/{rid}/heartbeat", json={}).status_code == 401


def test_a_finished_runs_token_no_longer_writes(client, app):
    run, shas = setup_one(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    assert client.post(f"/api/trainer/runs/{rid}/finish", json={"reason": "budget"}, headers=h).status_code == 204
    sha, body = fake_mp4(777)
    batch_pair = {"position": 0, "segment0": "e1:0", "segment1": "e2:0", "clip0": shas[0], "clip1": shas[1]}
    writes = [
        ("put", f"/api/trainer/runs/{rid}/clips/{sha}", {"content": body}),
        ("post", f"/api/trainer/runs/{rid}/sessions", {"json": {"index": 1, "step": 1, "size": 1}}),
        ("post", f"/api/trainer/runs/{rid}/metrics", {"json": {"step": 9, "feedback_used": 0, "success_rate": 1.0}}),
        ("post", f"/api/trainer/runs/{rid}/sessions/0/behaviour", {"json": {"clips": [shas[0]]}}),
        ("post", f"/api/trainer/runs/{rid}/sessions/0/pairs/batch", {"json": {"pairs": [batch_pair]}}),  # hot
    ]
    for method, url, kw in writes:
        r = client.request(method, url, headers=h, **kw)
        assert r.status_code == 409 and "no longer writes" in r.json()["detail"], (url, r.text)
    with app.state.sessionmaker() as s:
        assert s.get(Clip, sha) is None and s.scalar(select(func.count()).select_from(FeedbackSession)) == 1
    # the worker is told to stop, and may repeat its finish (a retry)
    r = client.post(f"/api/trainer/runs/{rid}/heartbeat", json={"phase": "x"}, headers=h)
    assert r.status_code == 200 and r.json()["stop"]
    assert client.post(f"/api/trainer/runs/{rid}/finish", json={"reason": "budget"}, headers=h).status_code == 204
    with app.state.sessionmaker() as s:
        assert s.get(Run, rid).phase == "budget"  # the heartbeat changed nothing


def test_a_superseded_worker_cannot_extend_the_new_owners_lease(client, app):
    """The first worker's heartbeat is authenticated, then (before its write) its lease lapses and a second worker
    claims the run: the write, in its own transaction, finds the token no longer holds the run."""
    from fastapi import HTTPException

    first, _ = setup_one(client)
    rid = first["run_id"]
    with app.state.sessionmaker() as stale:
        run = authenticate_run(session=stale, run_id=rid, token=first["token"])
        with app.state.sessionmaker() as s:
            row = s.get(Run, rid)
            row.lease_expires_at -= timedelta(seconds=60)
            s.commit()
        second = claim(client, "w2")
        assert second["run_id"] == rid
        with app.state.sessionmaker() as s:
            lease = s.get(Run, rid).lease_expires_at
        with pytest.raises(HTTPException) as e:
            heartbeat(session=stale, run=run, progress=Progress(phase="stale"), lease_seconds=3600)
        assert e.value.status_code == 403
    with app.state.sessionmaker() as s:
        row = s.get(Run, rid)
        assert row.worker_id == "w2" and row.lease_expires_at == lease and row.phase != "stale"


def test_a_batch_upload_by_a_superseded_worker_writes_nothing(client, app):
    """The batch upload reads its run as columns (the token checked), then writes: a token superseded in between
    (the lease lapsed, another worker claimed the run) is refused in the write's own transaction, 403, and nothing
    of the chunk is stored."""
    from fastapi import HTTPException

    from server.queries import uploads
    from server.queries.schemas import PairUploadIn
    from server.runs.service import run_columns_for_token

    client.post("/api/admin/studies", json=study_body(queries_per_session=2), headers=ADMIN)
    enter(client, "alice")
    first = claim(client)
    rid, h = first["run_id"], {"Authorization": f"Bearer {first['token']}"}
    assert client.post(f"/api/trainer/runs/{rid}/sessions", json={"index": 0, "step": 1, "size": 2},
                       headers=h).status_code == 201  # fmt: skip
    shas = []
    for seed in (1, 2):
        sha, body = fake_mp4(seed)
        assert client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).status_code == 204
        shas.append(sha)
    pair = PairUploadIn(position=0, segment0="a", segment1="b", clip0=shas[0], clip1=shas[1])
    with app.state.sessionmaker() as stale:
        cols = run_columns_for_token(stale.connection(), rid, first["token"])
        stale.commit()
        with app.state.sessionmaker() as s:
            s.get(Run, rid).lease_expires_at -= timedelta(seconds=60)
            s.commit()
        assert claim(client, "w2")["run_id"] == rid
        with pytest.raises(HTTPException) as e:
            uploads.add_pairs(session=stale, run=cols, index=0, pairs=[pair])
        assert e.value.status_code == 403
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(QueryPair)) == 0
        assert s.get(Run, rid).phase != "waiting for labels"
    wrong = client.post(f"/api/trainer/runs/{rid}/sessions/0/pairs/batch", headers=h,
                        json={"pairs": [pair.model_dump(exclude_none=True)]})  # fmt: skip
    assert wrong.status_code == 403, wrong.text  # the same through HTTP: the first worker's token is refused


# ---- a re-uploaded pair that differs (item 6)


def test_a_reuploaded_pair_that_differs_is_refused(client, app):
    run, shas = setup_one(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    same = {
        "position": 0,
        "segment0": "e1:0",
        "segment1": "e2:0",
        "clip0": shas[0],
        "clip1": shas[1],
        "true_return0": 1.0,
        "true_return1": 5.0,
    }
    url = f"/api/trainer/runs/{rid}/sessions/0/pairs"
    assert client.post(url, json=same, headers=h).status_code == 204  # identical: idempotent
    for change in ({"segment0": "e9:0"}, {"segment1": "e9:1"}, {"clip0": shas[2]}, {"clip1": shas[3]}):
        r = client.post(url, json={**same, **change}, headers=h)
        assert r.status_code == 409 and "another pair at position 0" in r.json()["detail"], change
    with app.state.sessionmaker() as s:
        from server.core.all_models import QueryPair

        pair = s.scalar(select(QueryPair).where(QueryPair.position == 0))
        assert (pair.segment0, pair.clip0) == ("e1:0", shas[0])


# ---- a session's last labels at once (item 5)


@pytest.fixture
def live(app) -> Iterator[str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    server.should_exit = True
    thread.join(10)
    sock.close()


def test_two_last_labels_at_once_complete_the_session_once(app, live):
    """Both labels of a two-pair session are posted at the same moment, over HTTP, each on its own connection. Each
    label's transaction pauses after its insert and after its count, so that both inserts happen before either
    count and both counts before either commit: under READ COMMITTED each
    would see only its own label unless the session's row is locked."""

    @event.listens_for(app.state.engine, "after_cursor_execute")
    def slow_label(conn, cursor, statement, params, context, executemany):
        sql = statement.lstrip().upper()
        if sql.startswith("INSERT INTO LABELS") or (sql.startswith("SELECT COUNT(*)") and "JOIN QUERY_PAIRS" in sql):
            time.sleep(0.5)

    with httpx.Client(base_url=live, timeout=30) as c:
        assert c.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
        enter(c, "alice")  # type: ignore[arg-type]
        run = claim(c)  # type: ignore[arg-type]
        upload_session(c, run)  # type: ignore[arg-type]
        cookies = dict(c.cookies)
        with app.state.sessionmaker() as s:
            from server.core.all_models import QueryPair

            queries = list(s.scalars(select(QueryPair.id).order_by(QueryPair.position)))
        barrier, codes = threading.Barrier(2), []

        def label(q: int) -> None:
            with httpx.Client(base_url=live, cookies=cookies, timeout=30) as p:
                barrier.wait()
                r = p.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 5})
                codes.append(r.status_code)

        threads = [threading.Thread(target=label, args=(q,)) for q in queries]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert codes == [201, 201]
        h = {"Authorization": f"Bearer {run['token']}"}
        got = c.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", headers=h).json()
    assert got["complete"] and len(got["labels"]) == 2
    with app.state.sessionmaker() as s:
        fs = s.scalar(select(FeedbackSession))
        assert fs.status == "labelled" and fs.completed_at is not None
        assert s.scalar(select(func.count()).select_from(Label)) == 2


# ---- durability (item 7)


def test_a_clip_whose_file_is_missing_can_be_uploaded_again(client, app, settings):
    run, shas = setup_one(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    path = clip_path(settings.clip_dir, shas[0])
    body = path.read_bytes()
    path.unlink()
    assert client.put(f"/api/trainer/runs/{rid}/clips/{shas[0]}", content=body, headers=h).status_code == 204
    assert path.read_bytes() == body
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Clip).where(Clip.sha256 == shas[0])) == 1


def test_a_clip_directory_that_cannot_be_made_is_507(client, app, settings):
    run, _ = setup_one(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    sha, body = fake_mp4(4711)
    clip_path(settings.clip_dir, sha).parent.parent.mkdir(parents=True, exist_ok=True)
    clip_path(settings.clip_dir, sha).parent.write_bytes(b"")  # a file where the shard directory would go
    r = client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h)
    assert r.status_code == 507 and "nothing was stored" in r.json()["detail"]
    with app.state.sessionmaker() as s:
        assert s.get(Clip, sha) is None


def test_the_clip_directory_is_fsynced_after_the_rename(client, settings, monkeypatch):
    import server.queries.service as qs

    run, _ = setup_one(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    sha, body = fake_mp4(4712)
    events: list[str] = []
    real_replace, real_fsync = os.replace, os.fsync

    def replace(src, dst):
        events.append("rename")
        real_replace(src, dst)

    def fsync(fd):
        events.append("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file")
        real_fsync(fd)

    monkeypatch.setattr(qs.os, "replace", replace)
    monkeypatch.setattr(qs.os, "fsync", fsync)
    assert client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).status_code == 204
    assert "rename" in events and events.index("fsync-file") < events.index("rename")
    assert "fsync-dir" in events[events.index("rename") :], events


def test_sqlite_commits_are_durable(tmp_path):
    """make_engine's own default is WAL with synchronous=FULL (2): an acknowledged commit survives a power loss. The
    server passes PREFSTUDY_SQLITE_SYNCHRONOUS (default NORMAL: survives a killed process, not a power loss; see
    docs/operations.md and tests/server/test_hot_path.py)."""
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2
    engine.dispose()


def test_the_sqlite_writer_lock_is_released_after_commit_returns(tmp_path):
    from server.core.db import begin_write

    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    lock = engine_writer_locks[engine]
    seen: list[bool] = []
    real_release = lock.release
    holder: dict[str, sqlite3.Connection] = {}

    def release() -> None:
        seen.append(holder["dbapi"].in_transaction)
        real_release()

    lock.release = release  # type: ignore[method-assign]
    with Session(engine) as s:
        begin_write(s)
        holder["dbapi"] = s.connection().connection.dbapi_connection  # type: ignore[assignment]
        s.connection().exec_driver_sql("CREATE TABLE t (x INTEGER)")
        s.commit()
        begin_write(s)
        s.connection().exec_driver_sql("INSERT INTO t VALUES (1)")
        s.rollback()
    assert seen == [False, False]  # no transaction open when the lock is released
    engine.dispose()
