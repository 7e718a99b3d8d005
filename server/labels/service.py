from __future__ import annotations

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import writes
from server.core.models_base import utcnow
from server.labels.models import CHOICES, Label
from server.labels.schemas import LabelAck, LabelIn
from server.participants.models import Participant
from server.participants.service import require_consent
from server.queries.models import FeedbackSession, QueryPair
from server.runs.models import Run
from server.studies.models import Study


def _ack(label: Label, duplicate: bool) -> LabelAck:
    return LabelAck(
        label_id=label.id,
        query_id=label.query_id,
        choice=label.choice,
        duplicate=duplicate,
        created_at=label.created_at,
    )


@writes
def submit(*, session: Session, participant: Participant, study: Study, data: LabelIn) -> LabelAck:
    """Store one label, committed before it is acknowledged; once per query."""
    require_consent(participant)
    if participant.finished_at is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the study has ended for this participant")
    pair = session.get(QueryPair, data.query_id)
    run_id = session.scalar(select(Run.id).where(Run.participant_id == participant.id))
    if pair is None or run_id is None or pair.run_id != run_id:
        # someone else's query looks exactly like a query that does not exist
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {data.query_id} for this participant")
    if data.choice not in study.allowed_answers:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"choice {data.choice!r} is not allowed in this study ({', '.join(study.allowed_answers)})",
        )
    # the session's row is locked (PostgreSQL; SQLite's writer lock serializes anyway) before the label is added:
    # of two last labels sent at once, the second waits here and then counts the first's, so one of them completes
    # the session (under READ COMMITTED each would otherwise count only its own and the session never completes)
    fs = session.get(FeedbackSession, pair.session_id, with_for_update=True, populate_existing=True)
    assert fs is not None
    existing = session.scalar(select(Label).where(Label.query_id == pair.id))
    if existing is not None:
        if existing.choice != data.choice:
            raise HTTPException(status.HTTP_409_CONFLICT, f"query {pair.id} is already labelled {existing.choice!r}")
        return _ack(existing, duplicate=True)
    label = Label(
        query_id=pair.id,
        participant_id=participant.id,
        choice=data.choice,
        y=CHOICES[data.choice],
        response_ms=data.response_ms,
        goal_answer=data.goal_answer,
        created_at=utcnow(),
    )
    session.add(label)
    try:
        session.flush()
    except IntegrityError:  # the same query labelled concurrently: the first one stands
        session.rollback()
        existing = session.scalar(select(Label).where(Label.query_id == pair.id))
        assert existing is not None
        if existing.choice != data.choice:
            raise HTTPException(
                status.HTTP_409_CONFLICT, f"query {pair.id} is already labelled {existing.choice!r}"
            ) from None
        return _ack(existing, duplicate=True)
    n = (
        session.scalar(
            select(func.count())
            .select_from(Label)
            .join(QueryPair, QueryPair.id == Label.query_id)
            .where(QueryPair.session_id == fs.id)
        )
        or 0
    )
    if n >= fs.size and fs.status == "open":
        fs.status, fs.completed_at = "labelled", utcnow()
    session.commit()
    return _ack(label, duplicate=False)
