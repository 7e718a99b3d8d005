from __future__ import annotations

from fastapi import APIRouter, Depends, Response, status
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker
from starlette.types import ASGIApp, Receive, Scope, Send

from server.core.deps import ParticipantCookieDep, SessionDep
from server.core.routing import (
    OneHopRoute,
    answered_by,
    in_request_thread,
    json_body,
    read_body,
    replay,
    request_cookie,
    request_header,
    send_json,
)
from server.core.security import COOKIE_NAME, participant_session_from_cookie
from server.labels import service
from server.labels.ratelimit import rate_limit, take_label_token
from server.labels.schemas import LabelAck, LabelIn

router = APIRouter(route_class=OneHopRoute, tags=["labels"])
_ack_json = LabelAck.__pydantic_serializer__.to_json


def _submit_json(
    engine: Engine, factory: sessionmaker[Session], participant_id: int, nonce: str, data: LabelIn
) -> tuple[int, bytes]:
    """POST label's answer: a new label stored from columns when it is one (the usual request), else the full path's."""
    ack = service.submit_from_columns(engine, participant_id=participant_id, nonce=nonce, data=data)
    if ack is not None:
        return status.HTTP_201_CREATED, _ack_json(ack)
    with factory() as session:
        ack = service.submit(session=session, participant_id=participant_id, nonce=nonce, data=data)
    return (status.HTTP_200_OK if ack.duplicate else status.HTTP_201_CREATED), _ack_json(ack)


async def submit_label_hot(scope: Scope, receive: Receive, send: Send, fastapi: ASGIApp) -> None:
    """POST /api/me/labels as :func:`submit_label` answers it, in the order FastAPI checks it (the cookie: 401, the
    rate limit: 429, then the label), with the whole request's work in one trip to the thread pool. A body that is
    not a valid label (not JSON, a field missing or out of range, ...) goes to FastAPI's own handling, which refuses
    it with its own answer."""
    body, messages, complete = await read_body(receive)  # the app's body limit (413) applies, as it does to FastAPI
    data = json_body(LabelIn, request_header(scope, b"content-type"), body) if complete else None
    if data is None:
        await fastapi(scope, replay(messages, receive), send)
        return
    app = scope["app"]
    settings = app.state.settings
    participant_id, nonce = participant_session_from_cookie(request_cookie(scope, COOKIE_NAME), settings)
    take_label_token(app.state.label_limit, participant_id, settings)
    code, out = await in_request_thread(
        scope, _submit_json, app.state.engine, app.state.sessionmaker, participant_id, nonce, data
    )
    await send_json(send, code, out)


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
@answered_by(submit_label_hot)
def submit_label(data: LabelIn, cookie: ParticipantCookieDep, session: SessionDep, response: Response) -> LabelAck:
    """Store a label (committed before the answer). Answered by :func:`submit_label_hot` (a plain ASGI handler: the
    request's work in one trip to the thread pool); this endpoint documents the route and refuses the bodies that
    are not a label."""
    ack = service.submit(session=session, participant_id=cookie.participant_id, nonce=cookie.nonce, data=data)
    if ack.duplicate:
        response.status_code = status.HTTP_200_OK
    return ack
