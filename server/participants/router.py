from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Response

from server.core.db import SessionDep
from server.core.params import Input
from server.core.responses import EPARTICIPANT
from server.core.security import COOKIE_NAME, CurrentParticipant, SettingsDep, participant_cookie
from server.participants import service
from server.participants.schemas import ConsentRequest, EnterRequest, ParticipantState
from server.studies.models import Study
from server.studies.service import get_study

router = APIRouter(tags=["participants"])
E401 = EPARTICIPANT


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
    response.set_cookie(
        COOKIE_NAME,
        participant_cookie(settings, p.id),
        httponly=True,
        samesite="lax",
        secure=settings.cookie_secure,
        max_age=60 * 60 * 24 * 30,
        path="/",
    )
    return service.state(session=session, participant=p, study=study)


@router.get("/api/me", response_model=ParticipantState, responses=E401)
def me(participant: CurrentParticipant, session: SessionDep) -> ParticipantState:
    study = session.get(Study, participant.study_id)
    assert study is not None
    return service.state(session=session, participant=participant, study=study)


@router.post(
    "/api/me/consent",
    response_model=ParticipantState,
    responses={**E401, 409: {"description": "wrong consent version, or already declined/consented"}},
)
def consent(data: ConsentRequest, participant: CurrentParticipant, session: SessionDep) -> ParticipantState:
    """Agree (creates the participant's run, once) or decline (no run)."""
    study = session.get(Study, participant.study_id)
    assert study is not None
    p = service.consent(
        session=session, participant=participant, study=study, agree=data.agree, version=data.consent_version
    )
    return service.state(session=session, participant=p, study=study)


class FinishRequest(Input):
    reason: Literal["complete", "stop"]


@router.post("/api/me/finish", response_model=ParticipantState, responses=E401)
def finish(data: FinishRequest, participant: CurrentParticipant, session: SessionDep) -> ParticipantState:
    """End the study now: 'complete' (the agent is done) or 'stop' (I need to stop). The run stops."""
    study = session.get(Study, participant.study_id)
    assert study is not None
    service.finish(session=session, participant=participant, reason=data.reason)
    return service.state(session=session, participant=participant, study=study)
