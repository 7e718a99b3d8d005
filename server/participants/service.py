from __future__ import annotations

import hmac

from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import writes
from server.core.models_base import utcnow
from server.core.security import link_signature_ok, nonce_matches, participant_session_from_cookie
from server.core.settings import Settings
from server.participants.models import Participant
from server.participants.schemas import EnterRequest, ParticipantState
from server.runs.models import Run
from server.studies import arms
from server.studies.models import Study


def authenticate(*, session: Session, cookie: str | None, settings: Settings) -> Participant:
    """The participant a session cookie names; 401 without a valid, unexpired cookie, for one naming no participant,
    and for one whose session nonce is not the participant's (revoked)."""
    participant_id, nonce = participant_session_from_cookie(cookie, settings)
    participant = session.get(Participant, participant_id)
    # end the read transaction here: on SQLite it holds the write lock (BEGIN IMMEDIATE), and the endpoint may wait
    # for a worker thread before it runs
    session.commit()
    if participant is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session refers to no participant")
    if not nonce_matches(participant.session_nonce, nonce):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session was ended: open the study link again")
    return participant


def _same(recorded: str | None, given: str | None) -> bool:
    return recorded is not None and given is not None and hmac.compare_digest(recorded.encode(), given.encode())


def check_reentry(*, participant: Participant, data: EnterRequest, signed: bool) -> None:
    """A participant who exists already is entered again only with proof beyond their id: Prolific's SESSION_ID
    (and STUDY_ID) as recorded at their first entry, or a signed link. 403 otherwise (nothing changes)."""
    if data.PROLIFIC_PID:
        study_ok = participant.prolific_study_id is None or _same(participant.prolific_study_id, data.STUDY_ID)
        if _same(participant.prolific_session_id, data.SESSION_ID) and study_ok:
            return
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "this Prolific ID has already entered this study from another Prolific session: please continue in the "
            "browser where you started, or open the study from Prolific again",
        )
    if not signed:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "this participant ID is already taking part: please continue in the browser where you started, or open "
            "the personal study link you were given",
        )


@writes
def enter(
    *, session: Session, study: Study, data: EnterRequest, current: Participant | None, settings: Settings
) -> Participant:
    """Find or create the participant of ``study`` with this external id (a returning participant resumes).

    ``current`` is the participant whose valid cookie the browser sent: they re-enter as themselves freely. Anyone
    else re-entering an existing participant needs the proof of :func:`check_reentry`; a ``pid`` entry to a study
    with ``require_signed_links`` needs the link's signature (403 without)."""
    external = data.PROLIFIC_PID or data.pid
    if not external or not external.strip():
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "a participant id is required: PROLIFIC_PID or pid")
    external = external.strip()
    signed = not data.PROLIFIC_PID and link_signature_ok(settings, study.slug, external, data.sig)
    if not data.PROLIFIC_PID and study.require_signed_links and not signed:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "this study link is not valid: it must be the personal link you were given, exactly as it was sent",
        )
    q = select(Participant).where(Participant.study_id == study.id, Participant.external_id == external)
    found = session.scalar(q)
    if found is not None:
        if current is None or current.id != found.id:
            check_reentry(participant=found, data=data, signed=signed)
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
        check_reentry(participant=found, data=data, signed=signed)
        return found
    session.refresh(p)
    return p


def run_of(*, session: Session, participant: Participant) -> Run | None:
    """The participant's current run (within-subject studies: the latest condition's)."""
    return session.scalar(arms.current_run_query(participant.id))


@writes
def consent(*, session: Session, participant: Participant, study: Study, agree: bool, version: str) -> Participant:
    """Record consent and create the participant's run once (in a study with a comprehension check: once it is
    passed); or record a decline (no run)."""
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
    if not study.comprehension or participant.comprehension_passed:
        # a study with a comprehension check assigns the arm and creates the run only once the check is passed
        # (server/studies/outcomes.py::comprehension), so the screened out take no slot and no run
        arms.start(session=session, study=study, participant=participant)
    try:
        session.commit()
    except IntegrityError:  # two consent requests raced: the other one made the run
        session.rollback()
    session.refresh(participant)
    return participant


@writes
def finish(*, session: Session, participant: Participant, reason: str) -> None:
    """The participant ends the study (training complete, or they need to stop): the run stops too. In a
    within-subject study "complete" ends only the current condition's run; the next condition's run starts."""
    run = run_of(session=session, participant=participant)
    next_arm = False
    if run is not None and run.status in ("pending", "running"):
        run.status = "finished"
        run.phase = "ended by participant"
        run.finished_at = utcnow()
        next_arm = reason == "complete" and arms.next_condition(session=session, run=run)
    if participant.finished_at is None and not next_arm:
        participant.finished_at = utcnow()
        participant.finish_reason = reason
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
