"""A label's write is one statement on both databases (server/labels/service.py ``_write``): PostgreSQL's
data-modifying CTEs, SQLite's insert into the view ``label_writes`` whose trigger does the same (migration 0009).
Both give the same answers and leave the same rows, written out by hand here; on SQLite the statement is the only
call into SQLite while the writer lock is held."""

from __future__ import annotations

from datetime import timedelta

import pytest
from alembic import command
from alembic.config import Config
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, select

from server.core.cache import studies
from server.core.db import WRITE_STATEMENT, engine_writer_locks
from server.core.models_base import utcnow
from server.labels import service as labels
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import FeedbackSession, QueryPair
from tests.server.conftest import ADMIN, ROOT, study_body
from tests.server.test_api import claim, enter, upload_session
from tests.server.test_migration_0005 import upgrade


def one_session(client: TestClient, app, size: int) -> dict:
    """A study, alice with consent and a claimed run, and its session 0 of ``size`` uploaded pairs: their ids."""
    r = client.post("/api/admin/studies", json=study_body(queries_per_session=size, feedback_budget=2 * size),
                    headers=ADMIN)  # fmt: skip
    assert r.status_code == 201, r.text
    enter(client, "alice")
    run = claim(client)
    upload_session(client, run, size=size)
    with app.state.sessionmaker() as s:
        fs = s.scalars(select(FeedbackSession).where(FeedbackSession.run_id == run["run_id"])).one()
        pairs = s.scalars(select(QueryPair.id).where(QueryPair.session_id == fs.id).order_by(QueryPair.position))
        pid = s.scalar(select(Participant.id).where(Participant.external_id == "alice"))
        return {"rid": run["run_id"], "sid": fs.id, "pid": pid, "pairs": list(pairs)}


def write(app, ids: dict, qid: int, *, choice: str = "left", now=None, rid: int | None = None):
    """``_write`` of one label as the server runs it (SQLite: the one statement under the writer lock)."""
    now = now or utcnow()
    values = {"participant_id": ids["pid"], "choice": choice, "y": {"left": 0.0, "right": 1.0}[choice],
              "response_ms": 700, "goal_answer": None, "definition_hash": None, "created_at": now}  # fmt: skip
    params = labels._params(participant_id=ids["pid"], query_id=qid, session_id=ids["sid"],
                            run_id=ids["rid"] if rid is None else rid, values=values, now=now)  # fmt: skip
    with app.state.engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            conn = conn.execution_options(write=WRITE_STATEMENT)
        out = labels._write(conn, values, params)
        conn.commit()
    return out


def state(app, ids: dict) -> dict:
    """What a label moves: the labels (query: choice, y, time), the pairs' flags, the session, the participant."""
    with app.state.sessionmaker() as s:
        fs = s.get(FeedbackSession, ids["sid"])
        p = s.get(Participant, ids["pid"])
        assert fs is not None and p is not None
        return {
            "labels": {lb.query_id: (lb.choice, lb.y, lb.created_at) for lb in s.scalars(select(Label))},
            "flags": [s.get(QueryPair, q).labelled for q in ids["pairs"]],  # type: ignore[union-attr]
            "session": (fs.labelled, fs.status, fs.completed_at),
            "given": p.labels_given,
        }


def test_the_write_stores_each_label_once_and_moves_its_counters(client: TestClient, app):
    ids = one_session(client, app, size=3)
    q0, q1, q2 = ids["pairs"]
    t0 = utcnow()
    first = write(app, ids, q0, now=t0)
    assert first is not None
    (label_id, labelled, size, status, index), given = first
    assert (labelled, size, status, index, given) == (1, 3, "open", 0, 1)
    after_first = state(app, ids)
    assert after_first == {
        "labels": {q0: ("left", 0.0, t0)},
        "flags": [True, False, False],
        "session": (1, "open", None),
        "given": 1,
    }
    with app.state.sessionmaker() as s:
        assert s.scalar(select(Label.id).where(Label.query_id == q0)) == label_id

    # the same query again, another choice and time: nothing stored, nothing moved
    assert write(app, ids, q0, choice="right", now=t0 + timedelta(seconds=1)) is None
    assert state(app, ids) == after_first
    # a pair asked for under another run: not the participant's
    assert write(app, ids, q1, rid=ids["rid"] + 999) is None
    assert state(app, ids) == after_first
    # the participant finished meanwhile: the study has ended for them
    with app.state.sessionmaker() as s:
        s.get(Participant, ids["pid"]).finished_at = utcnow()  # type: ignore[union-attr]
        s.commit()
    assert write(app, ids, q1) is None
    assert state(app, ids) == after_first
    with app.state.sessionmaker() as s:
        s.get(Participant, ids["pid"]).finished_at = None  # type: ignore[union-attr]
        s.commit()

    t1, t2 = t0 + timedelta(seconds=2), t0 + timedelta(seconds=3)
    second = write(app, ids, q1, choice="right", now=t1)
    assert second is not None and second[0][1:] == (2, 3, "open", 0) and second[1] == 2
    last = write(app, ids, q2, now=t2)
    assert last is not None and last[0][1:] == (3, 3, "labelled", 0) and last[1] == 3  # the last one completes it
    assert state(app, ids) == {
        "labels": {q0: ("left", 0.0, t0), q1: ("right", 1.0, t1), q2: ("left", 0.0, t2)},
        "flags": [True, True, True],
        "session": (3, "labelled", t2),
        "given": 3,
    }
    assert len({first[0][0], second[0][0], last[0][0]}) == 3


def test_a_plain_insert_into_labels_moves_nothing(client: TestClient, app):
    """Only the view's insert moves the counters (an import, a test's row, the ORM)."""
    ids = one_session(client, app, size=2)
    t = utcnow()
    with app.state.sessionmaker() as s:
        s.add(Label(query_id=ids["pairs"][0], participant_id=ids["pid"], choice="left", y=0.0, response_ms=5,
                    created_at=t))  # fmt: skip
        s.commit()
    assert state(app, ids) == {
        "labels": {ids["pairs"][0]: ("left", 0.0, t)},
        "flags": [False, False],
        "session": (0, "open", None),
        "given": 0,
    }


def test_a_label_is_one_call_into_sqlite_under_its_writer_lock(client: TestClient, app, db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite's writer lock")
    ids = one_session(client, app, size=2)
    engine = app.state.engine
    lock = engine_writer_locks[engine]
    held: list[bool] = []
    under_lock: list[str] = []
    acquire, release = lock.acquire, lock.release

    def acquired(background: bool = False) -> None:
        acquire(background)
        held.append(True)

    def released() -> None:
        held.clear()
        release()

    def before(_conn, _cursor, statement, _params, _context, _many) -> None:
        if held:
            under_lock.append(" ".join(statement.split())[:40])

    def post(qid: int) -> list[str]:
        under_lock.clear()
        lock.acquire, lock.release = acquired, released  # type: ignore[method-assign]
        event.listen(engine, "before_cursor_execute", before)
        try:
            r = client.post("/api/me/labels", json={"query_id": qid, "choice": "left", "response_ms": 900})
        finally:
            event.remove(engine, "before_cursor_execute", before)
            lock.acquire, lock.release = acquire, release  # type: ignore[method-assign]
        assert r.status_code == 201, r.text
        assert not held  # released
        return list(under_lock)

    with app.state.sessionmaker() as s:
        study_id = s.scalar(select(Participant.study_id).where(Participant.id == ids["pid"]))
    studies.forget(study_id)  # the full path (the ORM's session): its write transaction holds the one statement
    assert post(ids["pairs"][0]) == ["BEGIN IMMEDIATE", "INSERT INTO label_writes (query_id, run_"]
    with app.state.sessionmaker() as s:
        studies.get(s, study_id)  # the columns path (the usual label): the statement alone, no BEGIN or COMMIT
    assert post(ids["pairs"][1]) == ["INSERT INTO label_writes (query_id, run_"]
    assert state(app, ids)["session"][:2] == (2, "labelled") and state(app, ids)["given"] == 2


def test_migration_0009_makes_the_view_and_its_trigger_on_sqlite_only(empty_url):
    upgrade(empty_url, "head")
    engine = create_engine(empty_url)
    sqlite = engine.dialect.name == "sqlite"

    def objects() -> set[str]:
        with engine.connect() as c:
            if sqlite:
                return set(
                    c.exec_driver_sql("SELECT name FROM sqlite_master WHERE name LIKE 'label_writes%'").scalars()
                )
            return set(c.exec_driver_sql("SELECT viewname FROM pg_views WHERE viewname = 'label_writes'").scalars())

    assert objects() == ({"label_writes", "label_writes_store"} if sqlite else set())
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", empty_url)
    command.downgrade(cfg, "0008")
    assert objects() == set()
    engine.dispose()
