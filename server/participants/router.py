from __future__ import annotations

from fastapi import APIRouter, Response

from server.core.deps import (
    CookieParticipant,
    CurrentParticipant,
    CurrentStudy,
    EntryRateLimit,
    SessionDep,
    SettingsDep,
)
from server.core.responses import EPARTICIPANT
from server.core.routing import OneHopRoute
from server.core.security import set_participant_cookie
from server.participants import service
from server.participants.schemas import ConsentRequest, EnterRequest, FinishRequest, ParticipantState
from server.queries.service import wake_run_of
from server.studies.service import get_study

router = APIRouter(route_class=OneHopRoute, tags=["participants"])


@router.post(
    "/api/studies/{slug}/enter",
    response_model=ParticipantState,
    responses={
        403: {"description": "an unsigned pid link where one is required, or re-entry without proof"},
        404: {"description": "no such study"},
        422: {"description": "no participant id"},
        429: {"description": "too many entries from this client"},
    },
)
def enter(
    slug: str,
    data: EnterRequest,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
    current: CookieParticipant,
    _: EntryRateLimit,
) -> ParticipantState:
    """Arrive at a study (with PROLIFIC_PID, STUDY_ID, SESSION_ID, or pid and the signed link's sig); sets the
    participant's session cookie. Idempotent. An existing participant other than the cookie's is entered only with
    the SESSION_ID (and STUDY_ID) of their first entry, or a signed link."""
    study = get_study(session=session, slug=slug)
    p = service.enter(session=session, study=study, data=data, current=current, settings=settings)
    set_participant_cookie(response, settings, p.id, p.session_nonce)
    return service.state(session=session, participant=p, study=study)


@router.get("/api/me", response_model=ParticipantState, responses=EPARTICIPANT)
def me(participant: CurrentParticipant, study: CurrentStudy, session: SessionDep) -> ParticipantState:
    return service.state(session=session, participant=participant, study=study)


@router.post(
    "/api/me/consent",
    response_model=ParticipantState,
    responses={
        **EPARTICIPANT,
        409: {"description": "wrong consent version, or already declined/consented"},
        429: {"description": "too many entries from this client"},
        503: {"description": "the study has max_pending_runs runs waiting for a worker: try again later"},
    },
)
def consent(
    data: ConsentRequest,
    participant: CurrentParticipant,
    study: CurrentStudy,
    session: SessionDep,
    _: EntryRateLimit,
) -> ParticipantState:
    """Agree (creates the participant's run, once) or decline (no run)."""
    p = service.consent(
        session=session, participant=participant, study=study, agree=data.agree, version=data.consent_version
    )
    return service.state(session=session, participant=p, study=study)


@router.post("/api/me/finish", response_model=ParticipantState, responses=EPARTICIPANT)
def finish(
    data: FinishRequest, participant: CurrentParticipant, study: CurrentStudy, session: SessionDep
) -> ParticipantState:
    """End the study now: 'complete' (the agent is done) or 'stop' (I need to stop). The run stops."""
    service.finish(session=session, participant=participant, reason=data.reason)
    wake_run_of(session=session, participant_id=participant.id)  # the worker's long-poll answers at once
    return service.state(session=session, participant=participant, study=study)
