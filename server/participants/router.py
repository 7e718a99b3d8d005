from __future__ import annotations

from fastapi import APIRouter, Response

from server.core.deps import CurrentParticipant, CurrentStudy, SessionDep, SettingsDep
from server.core.responses import EPARTICIPANT
from server.core.security import set_participant_cookie
from server.participants import service
from server.participants.schemas import ConsentRequest, EnterRequest, FinishRequest, ParticipantState
from server.studies.service import get_study

router = APIRouter(tags=["participants"])


@router.post(
    "/api/studies/{slug}/enter",
    response_model=ParticipantState,
    responses={404: {"description": "no such study"}, 422: {"description": "no participant id"}},
)
def enter(
    slug: str, data: EnterRequest, response: Response, session: SessionDep, settings: SettingsDep
) -> ParticipantState:
    """Arrive at a study (with PROLIFIC_PID or pid); sets the participant's session cookie. Idempotent."""
    study = get_study(session=session, slug=slug)
    p = service.enter(session=session, study=study, data=data)
    set_participant_cookie(response, settings, p.id)
    return service.state(session=session, participant=p, study=study)


@router.get("/api/me", response_model=ParticipantState, responses=EPARTICIPANT)
def me(participant: CurrentParticipant, study: CurrentStudy, session: SessionDep) -> ParticipantState:
    return service.state(session=session, participant=participant, study=study)


@router.post(
    "/api/me/consent",
    response_model=ParticipantState,
    responses={**EPARTICIPANT, 409: {"description": "wrong consent version, or already declined/consented"}},
)
def consent(
    data: ConsentRequest, participant: CurrentParticipant, study: CurrentStudy, session: SessionDep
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
    return service.state(session=session, participant=participant, study=study)
