from __future__ import annotations

from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import writes
from server.core.models_base import utcnow
from server.core.security import participant_id_from_cookie
from server.core.settings import Settings
from server.participants.models import Participant
from server.participants.schemas import EnterRequest, ParticipantState
from server.runs.models import Run
from server.studies.models import Study


def authenticate(*, session: Session, cookie: str | None, settings: Settings) -> Participant:
    """The participant a session cookie names; 401 without a valid cookie or for one naming no participant."""
    participant = session.get(Participant, participant_id_from_cookie(cookie, settings))
    # end the read transaction here: on SQLite it holds the write lock (BEGIN IMMEDIATE), and the endpoint may wait
    # for a worker thread before it runs
    session.commit()
    if participant is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session refers to no participant")
    return participant


@writes
def enter(*, session: Session, study: Study, data: EnterRequest) -> Participant:
    """Find or create the participant of ``study`` with this external id (a returning participant resumes)."""
    external = data.PROLIFIC_PID or data.pid
    if not external or not external.strip():
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "a participant id is required: PROLIFIC_PID or pid")
    external = external.strip()
    q = select(Participant).where(Participant.study_id == study.id, Participant.external_id == external)
    found = session.scalar(q)
    if found is not None:
        return found
    p = Participant(
        study_id=study.id, external_id=external, prolific_study_id=data.STUDY_ID, prolific_session_id=data.SESSION_ID
    )
    session.add(p)
    try:
        session.commit()
    except IntegrityError:  # the same participant entered twice at once: take the row the other request made
        session.rollback()
        found = session.scalar(q)
        assert found is not None
        return found
    session.refresh(p)
    return p


def run_of(*, session: Session, participant: Participant) -> Run | None:
    return session.scalar(select(Run).where(Run.participant_id == participant.id))


@writes
def consent(*, session: Session, participant: Participant, study: Study, agree: bool, version: str) -> Participant:
    """Record consent and create the participant's run once; or record a decline (no run)."""
    if version != study.consent_version:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"consent version {version!r} is not the study's current version {study.consent_version!r}",
        )
    if participant.declined_at is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, "consent was declined; the study cannot be resumed")
    if not agree:
        if participant.consent_at is not None:
            raise HTTPException(status.HTTP_409_CONFLICT, "consent was already given; use finish to stop")
        participant.declined_at = utcnow()
        participant.finished_at = participant.declined_at
        participant.finish_reason = "declined"
        session.commit()
        return participant
    if participant.consent_at is None:
        participant.consent_at = utcnow()
        participant.consent_version = version
    if run_of(session=session, participant=participant) is None:
        session.add(Run(study_id=study.id, participant_id=participant.id))
    try:
        session.commit()
    except IntegrityError:  # two consent requests raced: the other one made the run
        session.rollback()
    session.refresh(participant)
    return participant


@writes
def finish(*, session: Session, participant: Participant, reason: str) -> None:
    """The participant ends the study (training complete, or they need to stop): the run stops too."""
    if participant.finished_at is None:
        participant.finished_at = utcnow()
        participant.finish_reason = reason
    run = run_of(session=session, participant=participant)
    if run is not None and run.status in ("pending", "running"):
        run.status = "finished"
        run.phase = "ended by participant"
        run.finished_at = utcnow()
    session.commit()


def state(*, session: Session, participant: Participant, study: Study) -> ParticipantState:
    return ParticipantState(
        participant_id=participant.id,
        external_id=participant.external_id,
        study=study.slug,
        consented=participant.consent_at is not None,
        declined=participant.declined_at is not None,
        finished=participant.finished_at is not None,
        finish_reason=participant.finish_reason,
        consent_at=participant.consent_at,
        has_run=run_of(session=session, participant=participant) is not None,
    )


def require_consent(participant: Participant) -> None:
    if participant.consent_at is None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "consent is required before anything else")
