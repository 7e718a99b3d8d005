"""Labels: each one stored in one short write transaction, committed before it is acknowledged, once per query."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import and_, case, literal, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from server.core.cache import studies
from server.core.db import retry_dropped, writes
from server.core.models_base import UTCDateTime, utcnow
from server.core.notify import notifier, session_key
from server.labels.models import Label
from server.labels.schemas import LabelAck, LabelIn
from server.participants.models import Participant
from server.participants.service import require_consent
from server.queries.models import FeedbackSession, QueryPair
from server.queries.service import load_participant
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


def label_values(
    *, participant: Participant, study: Study, pair: QueryPair, data: LabelIn, now: datetime
) -> dict[str, Any]:
    """The columns of a new label other than its query: the one place that says what a label stores."""
    return {
        "participant_id": participant.id,
        "choice": data.choice,
        "y": placement.meant_y(data.choice, pair.swapped),  # as meant: a swapped pair's left is segment 1
        "response_ms": data.response_ms,
        "goal_answer": data.goal_answer,
        "definition_hash": data.definition_hash or study.definition_hash,  # checked by wording.check_label_hash
        "created_at": now,
    }


def _insert_label(
    session: Session, *, run_id: int, participant_id: int, query_id: int, values: dict[str, Any]
) -> int | None:
    """INSERT INTO labels ... SELECT ... FROM query_pairs, participants WHERE the pair is the run's and the
    participant has not finished, ON CONFLICT (query_id) DO NOTHING RETURNING id: ownership, the end of the study
    and exactly-once are all decided by this one statement. Returns the new label's id, or None."""
    table = Label.__table__
    cols = {"query_id": QueryPair.id} | {k: literal(v, table.c[k].type) for k, v in values.items()}
    source = (
        select(*(c.label(k) for k, c in cols.items()))
        .select_from(QueryPair)
        .join(Participant, and_(Participant.id == participant_id, Participant.finished_at.is_(None)))
        .where(QueryPair.id == query_id, QueryPair.run_id == run_id)
    )
    insert = pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert
    stmt = (
        insert(Label)
        .from_select(list(cols), source)
        .on_conflict_do_nothing(index_elements=["query_id"])
        .returning(table.c.id)
    )
    return session.execute(stmt).scalar()


def _count_label(
    session: Session, *, session_id: int, participant: Participant, now: datetime
) -> tuple[int, int, str, int]:
    """The counters a new label moves, atomically: the session's ``labelled`` (and its status: labelled when it
    reaches its size; of two last labels at once the second's UPDATE waits for the first's row and sees its count,
    so exactly one of them completes the session) and the participant's ``labels_given``. Returns the session's
    labelled, size, status and index."""
    fs = FeedbackSession
    done = and_(fs.labelled + 1 >= fs.size, fs.status == "open")
    row = session.execute(
        update(fs)
        .where(fs.id == session_id)
        .values(
            labelled=fs.labelled + 1,
            status=case((done, "labelled"), else_=fs.status),
            completed_at=case((done, literal(now, UTCDateTime())), else_=fs.completed_at),
        )
        .returning(fs.labelled, fs.size, fs.status, fs.index)
        .execution_options(synchronize_session=False)
    ).one()
    given = session.execute(
        update(Participant)
        .where(Participant.id == participant.id)
        .values(labels_given=Participant.labels_given + 1)
        .returning(Participant.labels_given)
        .execution_options(synchronize_session=False)
    ).scalar_one()
    set_committed_value(participant, "labels_given", given)
    return row.labelled, row.size, row.status, row[3]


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

    One read (the participant with their run and the pair, checked against the cookie's nonce), then one write
    transaction of three statements: the insert (:func:`_insert_label`) and the counters (:func:`_count_label`)."""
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
    return _store(session=session, participant=participant, study=study, pair=pair, run_id=state.run.id, data=data)


@writes
def _store(
    *, session: Session, participant: Participant, study: Study, pair: QueryPair, run_id: int, data: LabelIn
) -> LabelAck:
    now = utcnow()
    values = label_values(participant=participant, study=study, pair=pair, data=data, now=now)
    try:
        label_id = _insert_label(session, run_id=run_id, participant_id=participant.id, query_id=pair.id, values=values)
    except IntegrityError:  # the pair (or participant) was deleted meanwhile: its foreign key fails
        session.rollback()
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {data.query_id} for this participant") from None
    if label_id is None:
        return _duplicate(session, query_id=pair.id, choice=data.choice)
    labelled, size, fs_status, fs_index = _count_label(
        session, session_id=pair.session_id, participant=participant, now=now
    )
    controls.after_label(session=session, study=study, participant=participant, pair=pair, labelled=labelled)
    session.commit()
    if fs_status == "labelled" and labelled >= size:
        notifier.wake(session_key(pair.run_id, fs_index))  # the worker's long-poll for this session answers now
    return LabelAck(label_id=label_id, query_id=pair.id, choice=data.choice, duplicate=False, created_at=now)
