from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.core.db import SessionDep
from server.core.security import CurrentParticipant
from server.labels import service
from server.labels.schemas import LabelAck, LabelIn
from server.studies.models import Study

router = APIRouter(tags=["labels"])


@router.post(
    "/api/me/labels",
    response_model=LabelAck,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"description": "duplicate of the stored label: nothing new stored"},
        401: {"description": "no participant session"},
        403: {"description": "no consent"},
        404: {"description": "no such query for this participant"},
        409: {"description": "query already labelled differently, or the study ended"},
        422: {"description": "invalid body or a choice the study does not allow"},
    },
)
def submit_label(data: LabelIn, participant: CurrentParticipant, session: SessionDep, response: Response) -> LabelAck:
    study = session.get(Study, participant.study_id)
    assert study is not None
    ack = service.submit(session=session, participant=participant, study=study, data=data)
    if ack.duplicate:
        response.status_code = status.HTTP_200_OK
    return ack
