"""A batch upload is planned before its write transaction (server/queries/uploads.py ``_store_pairs``): the write
transaction, in which SQLite's one writer is held, is the run's token check and the chunk's inserts; and an upload
that lands between the plan's read and the write is caught, so the answer is what the uploads one after the other
would give. Both databases (the ``client`` fixture)."""

from __future__ import annotations

import re
from datetime import timedelta

import pytest
from sqlalchemy import event, select
from sqlalchemy.orm import Session

from server.core.all_models import PairSegments, QueryPair, Study
from server.core.models_base import utcnow
from server.queries import uploads
from server.queries.schemas import PairUploadIn
from server.runs.models import Run, RunColumns
from server.runs.service import run_columns_for_token
from server.studies import placement
from tests.server.test_pairs_batch import item, setup_run, stored
from tests.server.test_release import ACT, OBS, T, arrays, npz


class WriteTransactions:
    """The statements of each write transaction on ``engine`` (those begun by ``begin_write``), first word and table."""

    def __init__(self, engine) -> None:
        self.done: list[list[str]] = []
        self._open: dict[int, list[str]] = {}
        event.listen(engine, "begin", self._begin)
        event.listen(engine, "before_cursor_execute", self._statement)
        event.listen(engine, "commit", self._end)
        event.listen(engine, "rollback", self._end)

    def _begin(self, conn) -> None:
        if conn.get_execution_options().get("write"):
            self._open[id(conn)] = []

    def _statement(self, conn, cursor, statement, params, context, many) -> None:
        if id(conn) in self._open and not statement.startswith("BEGIN"):
            words = statement.split()
            table = words[words.index("FROM") + 1] if words[0] == "SELECT" else words[2 if words[0] != "UPDATE" else 1]
            self._open[id(conn)].append(f"{words[0]} {table}" + (" (executemany)" if many else ""))

    def _end(self, conn) -> None:
        if id(conn) in self._open:
            self.done.append(self._open.pop(id(conn)))


def test_the_write_transaction_is_the_token_check_and_the_inserts(client, app):
    base, h, shas = setup_run(client, size=5)
    archives = [npz(arrays(k)) for k in range(2)]
    seen = WriteTransactions(app.state.engine)
    first = {"pairs": [item(0, shas, archives[0]), item(1, shas, archives[1])]}
    assert client.post(f"{base}/sessions/0/pairs/batch", json=first, headers=h).json() == {"created": [0, 1]}
    second = {"pairs": [item(2, shas, archives[0]), item(3, shas, archives[1])]}
    assert client.post(f"{base}/sessions/0/pairs/batch", json=second, headers=h).json() == {"created": [2, 3]}
    held = ["SELECT runs", "INSERT pair_segments", "INSERT query_pairs"]
    # the first chunk moves the run's phase to waiting for labels; the second finds it there (under the lock);
    # each INSERT is one statement of the chunk's rows, not an executemany
    assert seen.done == [[*held, "UPDATE runs"], held]
    assert len(stored(app)[0]) == 4
    # the rows as the ORM reads them: the defaults and the creation time written by the statement of many rows
    with app.state.sessionmaker() as s:
        pairs = s.scalars(select(QueryPair).order_by(QueryPair.position)).all()
        segs = s.scalars(select(PairSegments).order_by(PairSegments.position)).all()
        run = s.get(Run, pairs[0].run_id)
        assert run is not None and run.phase == uploads.WAITING
        assert [(p.labelled, p.true_return0, p.true_return1) for p in pairs] == [(False, 1.5, -2.0)] * 4
        assert [p.swapped for p in pairs] == [placement.swapped(s.get(Study, run.study_id), run=run, session_index=0,
                                                                position=k) for k in range(4)]  # fmt: skip
        assert [(g.length, g.obs_dim, g.act_dim, g.size) for g in segs] == [(T, OBS, ACT, len(archives[0])),
            (T, OBS, ACT, len(archives[1]))] * 2  # fmt: skip
        now = utcnow()
        for row in (*pairs, *segs):
            assert row.created_at.tzinfo is not None and timedelta(0) <= now - row.created_at < timedelta(minutes=1)
        assert pairs[0].created_at == segs[0].created_at and pairs[2].created_at == segs[2].created_at
    # stored as the ORM stores the column (on SQLite, text: one format for every row), against a pair it wrote
    one = {k: v for k, v in item(4, shas).items() if k != "segments"}
    assert client.post(f"{base}/sessions/0/pairs", json=one, headers=h).status_code == 204  # stored
    with app.state.sessionmaker() as s:
        sql = "SELECT created_at FROM query_pairs UNION ALL SELECT created_at FROM pair_segments"
        raw = [r[0] for r in s.connection().exec_driver_sql(sql)]
    assert len(raw) == 9 and len({(type(v), re.sub(r"\d", "0", str(v))) for v in raw}) == 1, raw


def interleave(monkeypatch, app, action):
    """Run ``action(session)`` (its own session, committed) between a batch's plan and its write transaction, once."""
    write = uploads._write_pairs
    plans = []

    def write_after(**kw):
        if kw["plan"] is not None and not plans:
            plans.append(kw["plan"])
            with app.state.sessionmaker() as other:
                action(other)
                other.commit()
        return write(**kw)

    monkeypatch.setattr(uploads, "_write_pairs", write_after)
    return plans


def run_of(session: Session, base: str, h: dict[str, str]) -> RunColumns:
    run_id = int(base.rsplit("/", 1)[1])
    run = run_columns_for_token(session.connection(), run_id, h["Authorization"].removeprefix("Bearer "))
    session.commit()
    return run


def test_a_retry_that_lands_between_the_plan_and_the_write_is_answered_as_a_repeat(client, app, monkeypatch):
    base, h, shas = setup_run(client)
    archives = [npz(arrays(k)) for k in range(2)]
    batch = {"pairs": [item(0, shas, archives[0]), item(1, shas, archives[1])]}
    answers = []

    def same_chunk(other: Session) -> None:  # the same chunk sent again (its first answer was lost), faster
        pairs = [PairUploadIn(**p) for p in batch["pairs"]]
        answers.append(uploads.add_pairs(session=other, run=run_of(other, base, h), index=0, pairs=pairs))

    plans = interleave(monkeypatch, app, same_chunk)
    r = client.post(f"{base}/sessions/0/pairs/batch", json=batch, headers=h)
    assert plans and answers[0].created == [0, 1]
    assert r.status_code == 200 and r.json() == {"created": []}, r.text  # planned again under the lock: a repeat
    pairs, segs = stored(app)
    assert [p[0] for p in pairs] == [0, 1] and [(s[0], s[3]) for s in segs] == [(0, archives[0]), (1, archives[1])]


def test_a_place_that_takes_other_segments_between_the_plan_and_the_write_refuses_the_batch(client, app, monkeypatch):
    base, h, shas = setup_run(client)
    other_archive = npz(arrays(9))

    def other_segments(other: Session) -> None:  # a segment upload of other ids at the place of the chunk's 2nd pair
        run = other.get(Run, int(base.rsplit("/", 1)[1]))
        assert uploads.store_segments(session=other, run=run, index=0, position=1, segment0="x:t0", segment1="x:t5",
                                      body=other_archive)  # fmt: skip

    plans = interleave(monkeypatch, app, other_segments)
    batch = {"pairs": [item(0, shas, npz(arrays(0))), item(1, shas)]}  # the second pair carries no segments
    r = client.post(f"{base}/sessions/0/pairs/batch", json=batch, headers=h)
    assert plans and plans[0].depends == [1]
    assert r.status_code == 409, r.text
    assert "segments uploaded at position 1" in r.json()["detail"] and "x:t0, x:t5" in r.json()["detail"]
    # nothing of the batch was stored: no pair names segments other than the place's
    assert stored(app) == ([], [(1, "x:t0", "x:t5", other_archive)])


@pytest.mark.parametrize("with_segments", [True, False])
def test_another_pair_that_lands_between_the_plan_and_the_write_refuses_the_batch(
    client, app, monkeypatch, with_segments
):
    base, h, shas = setup_run(client)
    archive = npz(arrays(0)) if with_segments else None

    def another_pair(other: Session) -> None:
        pair = PairUploadIn(**item(0, shas, archive, seed=7))
        uploads.add_pairs(session=other, run=run_of(other, base, h), index=0, pairs=[pair])

    interleave(monkeypatch, app, another_pair)
    r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": [item(0, shas, archive)]}, headers=h)
    # planned again under the lock after the insert met the other pair's row: the rule its arrays or its pair breaks
    said = "holds a pair of segments e7:t0, e7:t5" if with_segments else "holds another pair at position 0"
    assert r.status_code == 409 and said in r.json()["detail"], r.text
    assert [p[1] for p in stored(app)[0]] == ["e7:t0"]
