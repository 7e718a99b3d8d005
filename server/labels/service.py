"""Labels: each one stored in one short write transaction, committed before it is acknowledged, once per query."""

from __future__ import annotations

import functools
from collections.abc import Callable
from datetime import datetime
from typing import Any, cast

from fastapi import HTTPException, status
from sqlalchemy import Connection, Engine, Table, and_, bindparam, case, exists, select, true, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from server.core.cache import studies
from server.core.db import WRITE_STATEMENT, autocommit_reads, in_autocommit, retry_dropped, writes
from server.core.models_base import UTCDateTime, utcnow
from server.core.notify import notifier, session_key
from server.core.security import nonce_matches
from server.labels.models import Label
from server.labels.schemas import LabelAck, LabelIn
from server.participants.models import Participant
from server.participants.service import require_consent
from server.queries.models import FeedbackSession, QueryPair
from server.queries.service import current_run_id, load_participant
from server.studies import controls, outcomes, placement, wording
from server.studies.models import Study


def _ack(label: Label, duplicate: bool) -> LabelAck:
    return LabelAck(
        label_id=label.id,
        query_id=label.query_id,
        choice=label.choice,
        duplicate=duplicate,
        created_at=label.created_at,
    )


def label_values(*, participant_id: int, study: Study, swapped: bool, data: LabelIn, now: datetime) -> dict[str, Any]:
    """The columns of a new label other than its query (of a pair shown ``swapped`` or not): the one place that says
    what a label stores."""
    return {
        "participant_id": participant_id,
        "choice": data.choice,
        "y": placement.meant_y(data.choice, swapped),  # as meant: a swapped pair's left is segment 1
        "response_ms": data.response_ms,
        "goal_answer": data.goal_answer,
        "definition_hash": data.definition_hash or study.definition_hash,  # checked by wording.check_label_hash
        "created_at": now,
    }


# ---- the write's statement: built once per set of label columns (bind parameters for the values), so a label costs
# SQLAlchemy a compiled-cache lookup, not building and compiling the statement again


@functools.cache
def _postgresql_write(columns: tuple[str, ...]) -> Any:
    """PostgreSQL's label write (:func:`_write`), as data-modifying CTEs: INSERT INTO labels ... SELECT ... ON
    CONFLICT (query_id) DO NOTHING RETURNING id; then, only when it stored a row, UPDATE query_pairs SET labelled
    (the pair leaves GET next's index of unlabelled pairs, migration 0008), the session's counter UPDATE ...
    RETURNING and the participant's."""
    lt, qp, pt, ft = (cast(Table, m.__table__) for m in (Label, QueryPair, Participant, FeedbackSession))
    cols = {"query_id": qp.c.id} | {k: bindparam(f"v_{k}", type_=lt.c[k].type) for k in columns}
    source = (
        select(*(c.label(k) for k, c in cols.items()))
        .select_from(qp)
        .join(pt, and_(pt.c.id == bindparam("b_pid"), pt.c.finished_at.is_(None)))
        .where(qp.c.id == bindparam("b_qid"), qp.c.run_id == bindparam("b_rid"))
    )
    insert = (
        pg_insert(lt).from_select(list(cols), source).on_conflict_do_nothing(index_elements=["query_id"])
    ).returning(lt.c.id)
    done = and_(ft.c.labelled + 1 >= ft.c.size, ft.c.status == "open")
    session_counter = (
        update(ft)
        .where(ft.c.id == bindparam("b_sid"))
        .values(
            labelled=ft.c.labelled + 1,
            status=case((done, "labelled"), else_=ft.c.status),
            completed_at=case((done, bindparam("b_now", type_=UTCDateTime())), else_=ft.c.completed_at),
        )
        .returning(ft.c.labelled, ft.c.size, ft.c.status, ft.c.index)
    )
    participant_counter = (
        update(pt)
        .where(pt.c.id == bindparam("b_pid"))
        .values(labels_given=pt.c.labels_given + 1)
        .returning(pt.c.labels_given)
    )
    ins = insert.cte("new_label")
    stored = exists(select(ins.c.id))
    pair_flag = update(qp).where(qp.c.id == bindparam("b_qid"), stored).values(labelled=True)
    flag_cte = pair_flag.returning(qp.c.id).cte("pair_flag")
    fs_cte = session_counter.where(stored).cte("session_counter")
    p_cte = participant_counter.where(stored).cte("participant_counter")
    return (
        select(ins.c.id, fs_cte.c.labelled, fs_cte.c.size, fs_cte.c.status, fs_cte.c.index, p_cte.c.labels_given)
        .select_from(ins)
        .outerjoin(flag_cte, true())  # the flag's row answers nothing: it can never hide a stored label
        .join(fs_cte, true())
        .join(p_cte, true())
    )


def _params(
    *, participant_id: int, query_id: int, session_id: int, run_id: int, values: dict[str, Any], now: datetime
) -> dict:
    return {f"v_{k}": v for k, v in values.items()} | {
        "b_pid": participant_id,
        "b_qid": query_id,
        "b_rid": run_id,
        "b_sid": session_id,
        "b_now": now,
    }


def _store_label(
    session: Session, *, participant: Participant, pair: QueryPair, run_id: int, values: dict[str, Any], now: datetime
) -> tuple[int, int, int, str, int] | None:
    """The label's write (:func:`_write`) on the session's connection: in its write transaction, or on PostgreSQL on
    its own outside a transaction block (:func:`server.core.db.autocommit_reads`: one round trip, atomic by itself,
    committed when it returns). Returns the label's id and the session's labelled, size, status and index; None when
    nothing was stored."""
    params = _params(participant_id=participant.id, query_id=pair.id, session_id=pair.session_id, run_id=run_id,
                     values=values, now=now)  # fmt: skip
    written = _write(session.connection(), values, params)
    if written is None:
        return None
    set_committed_value(participant, "labels_given", written[1])
    return written[0]


def _write(conn: Connection, values: dict[str, Any], params: dict) -> tuple[Stored, int] | None:
    """A label's write, one statement on either database: the insert (ownership, the end of the study and
    exactly-once are all decided by it: the pair must be the run's, the participant unfinished, the query
    unlabelled), then, only if it stored a row, the pair's ``labelled`` flag (GET next's index of unlabelled pairs)
    and the counters a new label moves, atomically: the session's ``labelled`` (and its status: labelled when it
    reaches its size; of two last labels at once the second's UPDATE waits for the first's row and sees its count,
    so exactly one of them completes the session) and the participant's ``labels_given``. PostgreSQL: data-modifying
    CTEs (:func:`_postgresql_write`); SQLite: an insert into the view ``label_writes``, whose trigger does the same
    (migration 0009). Returns the stored label (None: nothing stored) and the participant's new ``labels_given``."""
    if conn.dialect.name == "postgresql":
        row = conn.execute(_postgresql_write(tuple(values)), params).first()
        if row is None:
            return None
        return (row[0], row[1], row[2], row[3], row[4]), row[5]
    raw = conn.connection.dbapi_connection
    assert raw is not None
    before = raw.total_changes  # this connection's rows changed so far, the trigger's included
    row = conn.exec_driver_sql(_SQLITE_WRITE, _sqlite_params(conn.dialect, params)).one()
    if raw.total_changes == before:  # the trigger's insert stored nothing, so nothing moved
        return None
    return (row[0], row[1], row[2], row[3], row[4]), row[5]


_SQLITE_WRITE = """INSERT INTO label_writes (query_id, run_id, session_id, participant_id, choice, y, response_ms,
goal_answer, definition_hash, created_at) VALUES (:b_qid, :b_rid, :b_sid, :b_pid, :v_choice, :v_y, :v_response_ms,
:v_goal_answer, :v_definition_hash, :v_created_at)
RETURNING (SELECT id FROM labels WHERE query_id = :b_qid), (SELECT labelled FROM feedback_sessions WHERE id = :b_sid),
(SELECT size FROM feedback_sessions WHERE id = :b_sid), (SELECT status FROM feedback_sessions WHERE id = :b_sid),
(SELECT "index" FROM feedback_sessions WHERE id = :b_sid), (SELECT labels_given FROM participants WHERE id = :b_pid)"""
"""SQLite's label write (:func:`_write`): one call into SQLite, whose answer is read after the trigger's writes
(the RETURNING clause's subqueries see them): the stored label's id (or the one already there: a duplicate, told
apart by the connection's count of changed rows) and the counters as the write left them."""


@functools.cache
def _sqlite_processors(dialect: Any) -> dict[str, Callable[[Any], Any]]:
    """The label columns' conversions of a value for SQLite's driver, as SQLAlchemy applies them (a datetime as the
    ORM stores it): :data:`_SQLITE_WRITE` is the driver's SQL, which SQLAlchemy passes through unconverted."""
    table = cast(Table, Label.__table__)
    found = {c.name: c.type.dialect_impl(dialect).bind_processor(dialect) for c in table.c}
    return {f"v_{k}": f for k, f in found.items() if f is not None}


def _sqlite_params(dialect: Any, params: dict) -> dict:
    processors = _sqlite_processors(dialect)
    return {k: (processors[k](v) if k in processors else v) for k, v in params.items()}


def _duplicate(session: Session, *, query_id: int, choice: str) -> LabelAck:
    """The answer to a label whose insert stored nothing: the query's existing label (the same choice: a duplicate;
    another: 409), or, with no label there, 409: the participant finished between the read and the insert (the
    insert's join found no unfinished participant)."""
    existing = session.scalar(select(Label).where(Label.query_id == query_id))
    if existing is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the study has ended for this participant")
    if existing.choice != choice:
        raise HTTPException(status.HTTP_409_CONFLICT, f"query {query_id} is already labelled {existing.choice!r}")
    return _ack(existing, duplicate=True)


def _control_answer(*, session: Session, participant: Participant, data: LabelIn) -> LabelAck:
    """The answer to a control pair (issue 17): its view looks like any pair's, so it comes here; it is stored on
    the control pair (server/studies/controls.py), never as a label. 404 as for any id that is not the
    participant's."""
    session.commit()  # end the read: the control's answer is its own write transaction
    study = session.get(Study, participant.study_id)
    assert study is not None
    ack = controls.answer(
        session=session,
        participant=participant,
        study=study,
        control_id=data.query_id,
        choice=data.choice,
        ms=data.response_ms,
    )
    return LabelAck(
        label_id=ack.control_id,
        query_id=ack.public_id,
        choice=ack.choice,
        duplicate=ack.duplicate,
        created_at=ack.answered_at,
    )


@retry_dropped
def submit(*, session: Session, participant_id: int, nonce: str, data: LabelIn) -> LabelAck:
    """Store one label, committed before it is acknowledged; once per query.

    One read (the participant with their run and the pair, checked against the cookie's nonce), then the write: one
    statement, the insert, the pair's flag and the counters (:func:`_write`), in a write transaction. On PostgreSQL
    without controls the read and the write each run on their own: two round trips in all, no BEGIN or COMMIT."""
    autocommit_reads(session)
    state = load_participant(session=session, participant_id=participant_id, nonce=nonce, query_id=data.query_id)
    participant, pair = state.participant, state.pair
    require_consent(participant)
    if participant.finished_at is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the study has ended for this participant")
    if pair is None and state.run is not None and studies.get(session, participant.study_id).controls:
        return _control_answer(session=session, participant=participant, data=data)  # issue 17: a control pair
    if pair is None or state.run is None:
        # someone else's query looks exactly like a query that does not exist
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {data.query_id} for this participant")
    study = studies.get(session, participant.study_id)
    outcomes.require_comprehension(participant=participant, study=study)  # issue 17: the check comes first
    wording.check_label_hash(session=session, study=study, given=data.definition_hash)  # issue 17
    if data.choice not in study.allowed_answers:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"choice {data.choice!r} is not allowed in this study ({', '.join(study.allowed_answers)})",
        )
    if not study.controls and in_autocommit(session):
        return _store_at_once(session=session, participant=participant, study=study, pair=pair, run_id=state.run.id,
                              data=data)  # fmt: skip
    return _store(session=session, participant=participant, study=study, pair=pair, run_id=state.run.id, data=data)


def _store_at_once(
    *, session: Session, participant: Participant, study: Study, pair: QueryPair, run_id: int, data: LabelIn
) -> LabelAck:
    """:func:`_store` on PostgreSQL for a study without controls (nothing else written with the label)."""
    now = utcnow()
    values = label_values(participant_id=participant.id, study=study, swapped=pair.swapped, data=data, now=now)
    stored = _written(session, participant=participant, pair=pair, run_id=run_id, values=values, now=now,
                      query_id=data.query_id)  # fmt: skip
    if stored is None:
        ack = _duplicate(session, query_id=pair.id, choice=data.choice)
        session.commit()
        return ack
    session.commit()  # nothing to send: the statement committed itself
    return _acknowledged(pair.run_id, pair.id, data, stored, now)


@writes
def _store(
    *, session: Session, participant: Participant, study: Study, pair: QueryPair, run_id: int, data: LabelIn
) -> LabelAck:
    now = utcnow()
    values = label_values(participant_id=participant.id, study=study, swapped=pair.swapped, data=data, now=now)
    stored = _written(session, participant=participant, pair=pair, run_id=run_id, values=values, now=now,
                      query_id=data.query_id)  # fmt: skip
    if stored is None:
        return _duplicate(session, query_id=pair.id, choice=data.choice)
    controls.after_label(session=session, study=study, participant=participant, pair=pair, labelled=stored[1])
    session.commit()
    return _acknowledged(pair.run_id, pair.id, data, stored, now)


Stored = tuple[int, int, int, str, int]
"""A stored label: its id, the session's labelled count, its size, its status and its index."""


def _written(session: Session, *, query_id: int, **kw: Any) -> Stored | None:
    """The label's write (:func:`_store_label`); a foreign key that fails (the pair or the participant was deleted
    meanwhile) is a 404 and nothing is written."""
    try:
        return _store_label(session, **kw)
    except IntegrityError:
        session.rollback()
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {query_id} for this participant") from None


def _acknowledged(run_id: int, query_id: int, data: LabelIn, stored: Stored, now: datetime) -> LabelAck:
    """The answer to a stored (committed) label; the session's last label wakes the worker's long-poll at once."""
    label_id, labelled, size, fs_status, fs_index = stored
    if fs_status == "labelled" and labelled >= size:
        notifier.wake(session_key(run_id, fs_index))
    return LabelAck(label_id=label_id, query_id=query_id, choice=data.choice, duplicate=False, created_at=now)


# ---- a new label of a study without controls, in columns


@functools.cache
def _label_state_statement() -> Any:
    """:func:`submit_from_columns`'s read: the participant's columns it checks, their current run and the pair asked
    for when it is that run's (as :func:`server.queries.service.load_participant` with a pair, in columns)."""
    pt, qp = (cast(Table, m.__table__) for m in (Participant, QueryPair))
    run_id = current_run_id(pt.c.id)
    return (
        select(
            pt.c.session_nonce,
            pt.c.consent_at,
            pt.c.finished_at,
            pt.c.study_id,
            pt.c.comprehension_passed,
            run_id.label("run_id"),
            qp.c.session_id,
            qp.c.swapped,
        )
        .select_from(pt)
        .outerjoin(qp, and_(qp.c.id == bindparam("qid"), qp.c.run_id == run_id))
        .where(pt.c.id == bindparam("pid"))
    )


def submit_from_columns(engine: Engine, *, participant_id: int, nonce: str, data: LabelIn) -> LabelAck | None:
    """POST /api/me/labels when it stores a new label of a study without controls (the usual request): one read of
    columns and the write's one statement (:func:`_write`; in autocommit on PostgreSQL, and on SQLite as the one
    statement under the writer lock, :data:`server.core.db.WRITE_STATEMENT`) on a plain connection, no ORM session
    or entities. None whenever anything else is to be answered (the cookie refused, no consent, the end, a pair not the
    participant's, a control pair's study, the comprehension check unanswered, an older definition hash or a choice
    not allowed, a study not in the process's cache, nothing stored because the label is a duplicate or the
    participant just finished, a foreign key that failed, a dropped connection): nothing was stored then, and
    :func:`submit` answers, exactly as it answers every request. The checks are :func:`submit`'s, in its order."""
    try:
        with engine.connect() as conn:
            pg = conn.dialect.name == "postgresql"
            if pg:
                conn = conn.execution_options(isolation_level="AUTOCOMMIT")  # the read and the write each on its own
            row = conn.execute(_label_state_statement(), {"pid": participant_id, "qid": data.query_id}).first()
            if row is None or not nonce_matches(row[0], nonce):
                return None
            _, consent_at, finished_at, study_id, comprehension_passed, run_id, session_id, swapped = row
            if consent_at is None or finished_at is not None or run_id is None or session_id is None:
                return None
            study = studies.cached(engine, study_id)
            if study is None or study.controls or (study.comprehension and comprehension_passed is None):
                return None
            given = data.definition_hash
            if (given is not None and given != study.definition_hash) or data.choice not in study.allowed_answers:
                return None
            now = utcnow()
            values = label_values(participant_id=participant_id, study=study, swapped=swapped, data=data, now=now)
            params = _params(participant_id=participant_id, query_id=data.query_id, session_id=session_id,
                             run_id=run_id, values=values, now=now)  # fmt: skip
            if pg:
                written = _write(conn, values, params)
            else:
                conn.rollback()  # end the read: the write is one statement of its own, on SQLite's writer lock
                conn = conn.execution_options(write=WRITE_STATEMENT)
                try:
                    written = _write(conn, values, params)
                except BaseException:
                    conn.rollback()  # the writer lock is released with it
                    raise
                conn.commit()  # the statement committed itself: this releases the writer lock
            if written is None:
                return None
    except IntegrityError:
        return None  # rolled back: the full path meets the same failure and answers it (404)
    except DBAPIError as e:
        if not e.connection_invalidated:
            raise
        return None  # the connection was dropped: the full path tries again on a fresh one, as retry_dropped does
    return _acknowledged(run_id, data.query_id, data, written[0], now)
