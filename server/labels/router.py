from __future__ import annotations

from fastapi import APIRouter, Depends, Response, status

from server.core.deps import ParticipantCookieDep, SessionDep
from server.core.routing import OneHopRoute
from server.labels import service
from server.labels.ratelimit import rate_limit
from server.labels.schemas import LabelAck, LabelIn

router = APIRouter(route_class=OneHopRoute, tags=["labels"])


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
        429: {"description": "labels posted faster than a person labels (see Retry-After); nothing stored"},
    },
    dependencies=[Depends(rate_limit)],
)
def submit_label(data: LabelIn, cookie: ParticipantCookieDep, session: SessionDep, response: Response) -> LabelAck:
    """Store a label (committed before the answer). The handler's one trip to the thread pool does the whole request:
    the participant's row is read and checked there (:func:`server.labels.service.submit`)."""
    ack = service.submit(session=session, participant_id=cookie.participant_id, nonce=cookie.nonce, data=data)
    if ack.duplicate:
        response.status_code = status.HTTP_200_OK
    return ack
