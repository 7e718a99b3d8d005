"""The participant hot path's mechanisms, on SQLite and PostgreSQL: signed clip URLs (served on the signature, the
cookie path still refusing anyone else's clip), the counters that replace COUNTs (exactly once, duplicates not
counted), and long-polls that are woken by the last label instead of asking the database every 0.2 s."""

from __future__ import annotations

import threading
import time

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, func, select, text

from server.core.all_models import FeedbackSession, Label, Participant
from server.core.security import CLIP_URL_WINDOW_S, clip_signature, clip_url_expiry
from server.queries import router as queries_router
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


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


def test_a_long_poll_is_answered_by_the_last_label(client: TestClient, app, monkeypatch):
    monkeypatch.setattr(queries_router, "LONG_POLL_RECHECK_S", 3600.0)  # only the wake-up can answer it in time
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


def test_a_long_poll_is_answered_when_the_participant_ends_the_study(client: TestClient, app, monkeypatch):
    monkeypatch.setattr(queries_router, "LONG_POLL_RECHECK_S", 3600.0)  # only the wake-up can answer it in time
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
