"""The participant hot path's SQL statements, counted (SQLAlchemy's before_cursor_execute event) and held to a budget
written here, on SQLite and PostgreSQL, with 10 and with 10,000 labels in the tables: a request's cost must not grow
with the tables (no COUNT over a participant's labels, no scan of a session's pairs per label).

Each statement is a round trip on PostgreSQL (counted here with psycopg's BEGIN and COMMIT) and a step under SQLite's
writer lock: a new one in GET next, POST label or GET clip is a decision to take knowingly (raise the budget here,
say why)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from sqlalchemy import bindparam, event, text

from server.core.cache import studies
from server.core.models_base import UTCDateTime, utcnow
from tests.server.conftest import ADMIN, study_body, upload_clips
from tests.server.test_api import claim, enter, upload_session

BUDGET = {
    # database: {request: statements}
    "sqlite": {"next": 3, "label": 3, "clip_signed": 0, "clip_cookie": 3},
    "postgresql": {"next": 2, "label": 2, "clip_signed": 0, "clip_cookie": 2},
}
"""Statements on SQLite, where its BEGINs (a read's, and a write's BEGIN IMMEDIATE) are among them; round trips on
PostgreSQL, where psycopg's own BEGIN and COMMIT count as well (:func:`counting`), so the budget is the wait for the
database a request makes.

- next: the participant with their run and current session in one statement; the first two unlabelled pairs
  (PostgreSQL: each its own transaction, no BEGIN or COMMIT: server.core.db.autocommit_reads).
- label: the participant, run and pair in one read; the write, one statement committed by itself: INSERT ...
  SELECT ... ON CONFLICT DO NOTHING, the pair's labelled flag (migration 0008), the session's counter, the
  participant's counter (PostgreSQL: data-modifying CTEs; SQLite: an insert into the view ``label_writes``, whose
  trigger runs the four, migration 0009, with no BEGIN IMMEDIATE or COMMIT).
- clip with its signed URL: none. Clip by cookie only: the participant; ownership (one EXISTS)."""


@contextmanager
def counting(app) -> Iterator[list[str]]:
    """The SQL statements the app's engine sends while the block runs; on PostgreSQL also the BEGIN that psycopg
    sends before a statement outside a transaction (unless in autocommit) and the COMMIT or ROLLBACK of an open
    transaction: every round trip."""
    seen: list[str] = []
    engine = app.state.engine
    pg = engine.dialect.name == "postgresql"

    def open_transaction(conn) -> bool:
        from psycopg.pq import TransactionStatus

        return conn.connection.dbapi_connection.info.transaction_status != TransactionStatus.IDLE

    def before(conn, _cursor, statement, _params, _context, _many) -> None:
        if pg and not conn.connection.dbapi_connection.autocommit and not open_transaction(conn):
            seen.append("BEGIN (psycopg's)")
        seen.append(statement)

    def commit(conn) -> None:
        if pg and open_transaction(conn):
            seen.append("COMMIT")

    def rollback(conn) -> None:
        if pg and open_transaction(conn):
            seen.append("ROLLBACK")

    hooks = [("before_cursor_execute", before), ("commit", commit), ("rollback", rollback)]
    for name, fn in hooks:
        event.listen(engine, name, fn)
    try:
        yield seen
    finally:
        for name, fn in hooks:
            event.remove(engine, name, fn)


def fill(app, labels: int) -> None:
    """``labels`` labels in the tables, of another study's participants (100 each, in one labelled session), and as
    many again of a tenth of that number for the measured participant's own run (an earlier session): both the
    tables and the participant's own history grow."""
    engine = app.state.engine
    now = bindparam("now", utcnow(), type_=UTCDateTime())
    pg = engine.dialect.name == "postgresql"

    def nums(n: int) -> str:
        if pg:
            return f"(SELECT g AS n FROM generate_series(0, {n - 1}) AS g)"
        return f"(WITH RECURSIVE s(n) AS (SELECT 0 UNION ALL SELECT n + 1 FROM s WHERE n < {n - 1}) SELECT n FROM s)"

    per = min(100, labels)
    people = max(1, labels // per)
    with engine.begin() as c:
        alice_run = c.execute(text("SELECT id FROM runs")).scalar_one()
        alice = c.execute(text("SELECT participant_id FROM runs")).scalar_one()
        c.execute(text("INSERT INTO clips (sha256, size, created_at) VALUES (:sha, 1, :now)").bindparams(now),
                  {"sha": "f" * 64})  # fmt: skip
        c.execute(
            text(
                "INSERT INTO studies (slug, title, env_id, algo, feedback_budget, queries_per_session, feedback_every,"
                " segment_length, steps, allowed_answers, consent_text, consent_version, task_text, trainer_options,"
                " created_at) VALUES ('filler', 'f', 'e', 'pebble', 100, 100, 1, 1, 1, '[\"left\"]', 'c', '1', 't',"
                " '{}', :now)"
            ).bindparams(now)
        )
        sid = c.execute(text("SELECT id FROM studies WHERE slug = 'filler'")).scalar_one()
        c.execute(
            text(
                "INSERT INTO participants (study_id, external_id, consent_at, finished_at, session_nonce, "
                f"labels_given, created_at) SELECT :sid, 'f' || n, :now, :now, 'x', {per}, :now FROM {nums(people)} q"
            ).bindparams(now),
            {"sid": sid},
        )
        c.execute(
            text(
                "INSERT INTO runs (study_id, participant_id, status, phase, step, feedback_used, progress, claims, "
                f"session_count, created_at, updated_at) SELECT :sid, id, 'finished', 'done', 0, {per}, '{{}}', 1, 1, "
                ":now, :now FROM participants WHERE study_id = :sid"
            ).bindparams(now),
            {"sid": sid},
        )
        c.execute(
            text(
                'INSERT INTO feedback_sessions (run_id, "index", step, size, status, labelled, created_at) '
                f"SELECT id, 0, 0, {per}, 'decided', {per}, :now FROM runs WHERE study_id = :sid OR id = :alice_run"
            ).bindparams(now),
            {"sid": sid, "alice_run": alice_run},
        )
        c.execute(
            text(
                "INSERT INTO query_pairs (session_id, run_id, position, segment0, segment1, clip0, clip1, labelled, "
                f"created_at) SELECT fs.id, fs.run_id, q.n, 'a', 'b', :sha, :sha, {'true' if pg else '1'}, :now "
                "FROM feedback_sessions fs "
                f"CROSS JOIN {nums(per)} q"
            ).bindparams(now),
            {"sha": "f" * 64},
        )
        c.execute(
            text(
                "INSERT INTO labels (query_id, participant_id, choice, y, response_ms, created_at) "
                "SELECT qp.id, r.participant_id, 'left', 0.0, 500, :now FROM query_pairs qp JOIN runs r "
                "ON r.id = qp.run_id"
            ).bindparams(now)
        )
        c.execute(text("UPDATE runs SET session_count = 1 WHERE id = :r"), {"r": alice_run})
        c.execute(text("UPDATE participants SET labels_given = :n WHERE id = :p"), {"n": per, "p": alice})
        assert c.execute(text("SELECT count(*) FROM labels")).scalar_one() >= labels


@pytest.mark.parametrize("labels", [10, 10_000])
def test_hot_path_statements_stay_within_budget_whatever_the_tables_hold(client, app, db_url, labels, monkeypatch):
    monkeypatch.setattr(studies, "ttl_s", 3600.0)  # the study is read once per process, not per request
    db = "sqlite" if db_url.startswith("sqlite") else "postgresql"
    budget = BUDGET[db]
    assert client.post("/api/admin/studies", json=study_body(feedback_budget=100_000), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    fill(app, labels)
    upload_session(client, run, index=1, size=3)

    nxt = client.get("/api/me/next").json()  # warms the study cache
    assert nxt["state"] == "query" and nxt["labels_given"] == min(100, labels)
    with counting(app) as seen:
        r = client.get("/api/me/next")
    assert r.status_code == 200 and r.json()["query"]["position"] == 0
    assert len(seen) <= budget["next"], seen
    q = r.json()["query"]

    with counting(app) as seen:
        r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 700})
    assert r.status_code == 201, r.text
    assert len(seen) <= budget["label"], seen
    assert client.get("/api/me/next").json()["labels_given"] == min(100, labels) + 1

    with counting(app) as seen:
        r = client.get(q["left_url"])
    assert r.status_code == 200 and r.headers["etag"] == f'"{q["left_clip"]}"'
    assert len(seen) <= budget["clip_signed"], seen

    with counting(app) as seen:
        r = client.get(f"/api/clips/{q['right_clip']}.mp4")
    assert r.status_code == 200
    assert len(seen) <= budget["clip_cookie"], seen

    with counting(app) as seen:  # the hot path never counts rows
        client.get("/api/me/next")
        client.post("/api/me/labels", json={"query_id": q["query_id"] + 1, "choice": "right", "response_ms": 700})
    assert not [s for s in seen if "count(" in s.lower()], seen


BATCH_BUDGET = {"sqlite": 11, "postgresql": 11}
"""Statements (PostgreSQL: round trips) of one batch upload of pairs with their segments, whatever its size: the
run token's check (the run's columns; SQLite: with its read's BEGIN; PostgreSQL: in autocommit, no BEGIN or COMMIT),
the write's BEGIN, the token held again (the run's row locked), the session, the clips (one IN), the places' pairs
and segments (two INs), the segments' and the pairs' inserts (one executemany each however many rows), the run's
phase (changed only where it differs), COMMIT (SQLite's is not a cursor statement). The one-pair endpoints cost
about ten per pair."""


@pytest.mark.parametrize("pairs", [1, 10])
def test_a_batch_upload_costs_the_same_statements_for_one_pair_as_for_ten(client, app, db_url, pairs, monkeypatch):
    """The batch upload's statements do not grow with its pairs (the one-pair endpoints: several per pair)."""
    monkeypatch.setattr(studies, "ttl_s", 3600.0)  # the study is read once per process, not per request
    import base64

    from tests.server.test_release import arrays, npz

    db = "sqlite" if db_url.startswith("sqlite") else "postgresql"
    assert client.post("/api/admin/studies", json=study_body(queries_per_session=11), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    base = f"/api/trainer/runs/{run['run_id']}"
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 11}, headers=h).status_code == 201
    shas = upload_clips(client, base, h, (300, 301))
    segments = base64.b64encode(npz(arrays(1))).decode()
    batch = [{"position": k, "segment0": f"e{k}:t0", "segment1": f"e{k}:t5", "clip0": shas[0], "clip1": shas[1],
              "segments": segments} for k in range(pairs + 1)]  # fmt: skip
    warm = {"pairs": [{**batch.pop(), "position": 10}]}  # the study read into the process's cache
    assert client.post(f"{base}/sessions/0/pairs/batch", json=warm, headers=h).status_code == 200
    with counting(app) as seen:
        r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": batch}, headers=h)
    assert r.status_code == 200 and r.json()["created"] == list(range(pairs)), r.text
    assert len(seen) <= BATCH_BUDGET[db], seen


LABELS_LOOK_BUDGET = {"sqlite": 2, "postgresql": 1}
"""Statements (PostgreSQL: round trips) of one look of a worker's long-poll at its session's labels, whatever the
labels so far: the run's token hash, the participant's end, the session and its labels in one statement (SQLite: with
its read's BEGIN; PostgreSQL: in autocommit, no BEGIN or COMMIT). Every held long-poll looks when it arrives, when it
is woken and every few seconds (server/queries/router.py: LONG_POLL_RECHECK_S)."""


def test_a_workers_look_at_its_labels_is_one_statement_and_answers_as_before(client, app, db_url, monkeypatch):
    """The long-poll's look (GET .../sessions/{index}/labels): the run token's checks as every trainer route's (401
    without one; 403 with the same answer for a wrong token and an unknown run), 404 for a session the run does not
    have, the labels in position order with their pairs' segments, complete once the last pair is labelled, the
    participant's decision; one statement per look."""
    monkeypatch.setattr(studies, "ttl_s", 3600.0)
    db = "sqlite" if db_url.startswith("sqlite") else "postgresql"
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    upload_session(client, run, size=3)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    url = f"/api/trainer/runs/{rid}/sessions/0/labels"

    def look(path: str = url, headers: dict | None = None) -> tuple[int, dict, int]:
        with counting(app) as seen:
            r = client.get(path, headers=h if headers is None else headers)
        return r.status_code, r.json(), len(seen)

    assert look() == (200, {"index": 0, "complete": False, "participant_finished": False, "decision": None,
                            "labels": []}, LABELS_LOOK_BUDGET[db])  # fmt: skip
    wrong = client.post(f"/api/trainer/runs/{rid}/heartbeat", json={}, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 403
    assert look(headers={"Authorization": "Bearer nope"})[:2] == (403, wrong.json())
    assert look(f"/api/trainer/runs/{rid + 999}/sessions/0/labels")[:2] == (403, wrong.json())
    status_code, body, _ = look(headers={})
    assert status_code == 401 and body["detail"] == "run token required (Authorization: Bearer ...)"
    assert look(f"/api/trainer/runs/{rid}/sessions/1/labels")[:2] == (404, {"detail": f"run {rid} has no session 1"})

    answered = []
    for choice, ms in (("right", 812), ("left", 640)):  # positions 0 and 1 (study_body: no randomised placement)
        q = client.get("/api/me/next").json()["query"]
        r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": choice, "response_ms": ms})
        assert r.status_code == 201, r.text
        answered.append(q["query_id"])
    status_code, body, statements = look()
    assert status_code == 200 and not body["complete"] and statements <= LABELS_LOOK_BUDGET[db]
    assert body["labels"] == [
        {"position": 0, "segment0": "e1:0", "segment1": "e2:0", "query_id": answered[0], "choice": "right", "y": 1.0,
         "response_ms": 812},
        {"position": 1, "segment0": "e1:1", "segment1": "e2:1", "query_id": answered[1], "choice": "left", "y": 0.0,
         "response_ms": 640},
    ]  # fmt: skip
    q = client.get("/api/me/next").json()["query"]
    client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
    status_code, body, _ = look()
    assert body["complete"] and [lab["position"] for lab in body["labels"]] == [0, 1, 2] and body["decision"] is None
    assert client.post("/api/me/decision", json={"decision": "stop"}).status_code == 200
    status_code, body, statements = look()
    assert (status_code, body["complete"], body["participant_finished"], body["decision"]) == (200, True, True, "stop")
    assert statements <= LABELS_LOOK_BUDGET[db]


GROWING = ("labels", "query_pairs", "participants", "runs", "feedback_sessions", "pair_segments", "control_pairs")


def test_the_hot_paths_statements_search_the_growing_tables_never_scan_them(client, app, db_url, monkeypatch):
    """SQLite's plan (EXPLAIN QUERY PLAN) of every statement of GET next, POST label and a worker's long-poll look,
    with 10,000 labels in the tables: each growing table is searched by an index, never scanned. A statement count
    cannot see this: the look's one statement once materialised a join with a scan of every label (90 ms a look
    at 200,000 labels). PostgreSQL's plans are in docs/benchmarks.md (`bench/server_load.py --explain`)."""
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite's planner; PostgreSQL's plans depend on its statistics (bench/server_load.py --explain)")
    monkeypatch.setattr(studies, "ttl_s", 3600.0)
    assert client.post("/api/admin/studies", json=study_body(feedback_budget=100_000), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    fill(app, 10_000)
    upload_session(client, run, index=1, size=3)
    seen: list[tuple[str, object]] = []

    def grab(_conn, _cursor, statement, params, _context, many) -> None:
        if not many and statement.lstrip().upper().startswith(("SELECT", "INSERT", "UPDATE", "WITH", "DELETE")):
            seen.append((statement, params))

    engine = app.state.engine
    event.listen(engine, "before_cursor_execute", grab)
    try:
        q = client.get("/api/me/next").json()["query"]
        r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 700})
        assert r.status_code == 201, r.text
        look = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/1/labels",
                          headers={"Authorization": f"Bearer {run['token']}"})  # fmt: skip
        assert look.status_code == 200 and len(look.json()["labels"]) == 1
    finally:
        event.remove(engine, "before_cursor_execute", grab)
    assert len(seen) >= 4
    scans = []
    with engine.connect() as c:
        for statement, params in seen:
            plan = [row[3] for row in c.exec_driver_sql("EXPLAIN QUERY PLAN " + statement, params)]
            scans += [(line, statement) for line in plan if line.startswith("SCAN ") and line.split()[1] in GROWING]
    assert not scans, scans
