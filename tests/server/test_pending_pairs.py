"""GET next's pending pairs (a session's first two unlabelled pairs) come from the index of unlabelled pairs
(``query_pairs.labelled``, migration 0008), on SQLite and PostgreSQL: the read does the same work however many of
the session's pairs are labelled (the anti-join over the labels it replaced probed every labelled pair first: a
1,000-pair soak session's GET next went from 4.7 to 11 ms on PostgreSQL as 600 were labelled), and the flag follows
the labels exactly, whatever order the pairs are labelled in."""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import event, select, text

from server.core.all_models import Label, QueryPair
from tests.server.conftest import ADMIN, study_body, upload_clips
from tests.server.test_pairs_batch import item
from tests.server.test_release import PIDS, claim, enter

SIZE = 120


def open_session(client, size: int = SIZE) -> None:
    """A participant's run with session 0 of ``size`` pairs uploaded (two clips shared by all of them)."""
    body = study_body(queries_per_session=size, feedback_budget=size)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": size}, headers=h).status_code == 201
    shas = upload_clips(client, base, h, (100, 101))
    for start in range(0, size, 10):
        chunk = {"pairs": [item(pos, shas) for pos in range(start, min(size, start + 10))]}
        r = client.post(f"{base}/sessions/0/pairs/batch", json=chunk, headers=h)
        assert r.status_code in (200, 201), r.text


def label(client, query_id: int, choice: str = "left") -> None:
    r = client.post("/api/me/labels", json={"query_id": query_id, "choice": choice, "response_ms": 600})
    assert r.status_code == 201, r.text
    assert not r.json()["duplicate"]


def pending_read(app, client) -> tuple[str, dict]:
    """The statement (and its parameters) by which GET next reads the session's pending pairs."""
    seen: list[tuple[str, dict]] = []

    def grab(_conn, _cursor, statement, params, _context, _many) -> None:
        if "FROM query_pairs" in statement and "ORDER BY query_pairs.position" in statement:
            seen.append((statement, params))

    event.listen(app.state.engine, "before_cursor_execute", grab)
    try:
        assert client.get("/api/me/next").json()["state"] == "query"
    finally:
        event.remove(app.state.engine, "before_cursor_execute", grab)
    assert len(seen) == 1, seen
    return seen[0]


def work(app, statement: str, params) -> int:
    """The work of one run of the statement: on SQLite, virtual machine instructions (counted by a progress handler
    called at every 10th); on PostgreSQL, rows its plan's scans read (EXPLAIN ANALYZE: rows returned and rows removed
    by a filter, over every loop), with sequential scans off (on a test's small tables a scan would be the cheaper
    plan; the index is what a study's tables need)."""
    with app.state.engine.connect() as c:
        if c.dialect.name == "sqlite":
            steps = [0]
            raw = c.connection.dbapi_connection
            counter: Callable[[], int] = lambda: steps.__setitem__(0, steps[0] + 1) or 0  # noqa: E731
            raw.set_progress_handler(counter, 10)
            try:
                c.exec_driver_sql(statement, params).all()
            finally:
                raw.set_progress_handler(None, 10)
            return steps[0]
        c.exec_driver_sql("SET enable_seqscan = off")
        plan = c.exec_driver_sql("EXPLAIN (ANALYZE, FORMAT JSON) " + statement, params).scalar_one()[0]["Plan"]

    def rows(node: dict) -> int:
        loops = node.get("Actual Loops", 1)
        here = 0
        if "Scan" in node["Node Type"]:
            here = (node["Actual Rows"] + node.get("Rows Removed by Filter", 0)) * loops
        return here + sum(rows(child) for child in node.get("Plans", []))

    return rows(plan)


def test_next_does_the_same_work_however_many_of_the_session_are_labelled(client, app, monkeypatch):
    monkeypatch.setattr(app.state, "settings", app.state.settings.model_copy(update={"label_burst": 1000}))
    open_session(client)
    first = client.get("/api/me/next").json()["query"]
    label(client, first["query_id"])
    early = work(app, *pending_read(app, client))
    for _ in range(100):
        label(client, client.get("/api/me/next").json()["query"]["query_id"])
    statement, params = pending_read(app, client)
    assert client.get("/api/me/next").json()["query"]["position"] == 101
    late = work(app, statement, params)
    # the anti-join it replaced did 15x-70x the early work here (SQLite: 7 -> 108 counts; PostgreSQL: 3 -> 206 rows)
    assert late <= early * 1.25 + 2, (early, late)


def flags(app) -> dict[int, bool]:
    with app.state.sessionmaker() as s:
        return dict(s.execute(select(QueryPair.position, QueryPair.labelled)).all())


def test_pairs_labelled_out_of_order_leave_next_on_the_first_unlabelled_and_the_flags_follow_the_labels(client, app):
    open_session(client, size=6)
    assert flags(app) == dict.fromkeys(range(6), False)
    view = client.get("/api/me/next").json()
    ids = {view["query"]["position"]: view["query"]["query_id"], view["next_query"]["position"]:
           view["next_query"]["query_id"]}  # fmt: skip
    assert sorted(ids) == [0, 1]
    label(client, ids[1])  # the prefetched pair answered first
    view = client.get("/api/me/next").json()
    assert (view["query"]["position"], view["next_query"]["position"]) == (0, 2)
    label(client, ids[0])
    r = client.post("/api/me/labels", json={"query_id": ids[0], "choice": "left", "response_ms": 600})
    assert r.status_code == 200 and r.json()["duplicate"]  # a repeat moves nothing
    assert flags(app) == {0: True, 1: True, 2: False, 3: False, 4: False, 5: False}
    view = client.get("/api/me/next").json()
    assert (view["query"]["position"], view["next_query"]["position"]) == (2, 3)
    with app.state.sessionmaker() as s:
        labelled = set(s.scalars(select(QueryPair.position).join(Label, Label.query_id == QueryPair.id)))
        unflagged = s.scalar(text("SELECT count(*) FROM query_pairs WHERE labelled = :f"), {"f": False})
    assert labelled == {0, 1} and unflagged == 4
