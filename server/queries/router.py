from __future__ import annotations

import re
import time
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker
from starlette.types import ASGIApp, Receive, Scope, Send

from server.core.db import autocommit_reads
from server.core.deps import (
    CurrentParticipant,
    CurrentStudy,
    ParticipantCookieDep,
    RunDep,
    SessionDep,
    SettingsDep,
)
from server.core.notify import notifier, run_key, session_key, woken
from server.core.params import PathId
from server.core.responses import ERUN
from server.core.routing import (
    OneHopRoute,
    answered_by,
    bearer_token,
    in_request_thread,
    in_trainer_thread,
    in_upload_thread,
    json_body,
    path_id,
    read_body,
    replay,
    request_cookie,
    request_header,
    send_json,
)
from server.core.security import COOKIE_NAME, ParticipantCookie, clip_signature_ok, participant_session_from_cookie
from server.core.settings import Settings
from server.participants.schemas import DecisionRequest
from server.participants.service import require_consent
from server.queries import service, uploads
from server.queries.schemas import (
    SEGMENT_ID,
    BehaviourIn,
    NextView,
    PairIn,
    PairsIn,
    PairsOut,
    SessionIn,
    SessionLabels,
    SessionOut,
    TrainedIn,
)
from server.runs.models import RunColumns
from server.runs.service import run_columns_for_token

router = APIRouter(route_class=OneHopRoute)
CLIP_CACHE_CONTROL = "private, max-age=31536000, immutable"
"""Clips are named by their content: cached by the participant's browser (not shared caches) and never revalidated."""
SHA_RE = re.compile(r"^[0-9a-f]{64}$")
LONG_POLL_RECHECK_S = 5.0
"""A long-poll is woken by this process's label and decision requests (:mod:`server.core.notify`); it looks at the
database again this often anyway, for changes another server process made."""


# ---- trainer side


@router.put(
    "/api/trainer/runs/{run_id}/clips/{sha}",
    status_code=status.HTTP_204_NO_CONTENT,
    tags=["trainer"],
    responses={
        **ERUN,
        413: {"description": "clip too large"},
        415: {"description": "not an mp4"},
        422: {"description": "bytes do not match the sha256"},
    },
)
async def put_clip(sha: str, request: Request, run: RunDep, session: SessionDep, settings: SettingsDep) -> None:
    """Upload one mp4 (raw body) under its sha256. Idempotent. (Its size is bounded by the body limit,
    :mod:`server.core.middleware`.)"""
    if not SHA_RE.match(sha):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "clip name must be a lowercase hex sha256")
    body = await request.body()
    await in_trainer_thread(
        service.store_clip, session=session, run=run, clip_dir=settings.clip_dir, sha=sha, body=body
    )


@router.post("/api/trainer/runs/{run_id}/sessions", response_model=SessionOut, tags=["trainer"], responses=ERUN)
def create_session(data: SessionIn, run: RunDep, session: SessionDep, response: Response) -> SessionOut:
    """Open feedback session ``index`` (idempotent: a resumed worker gets the existing one back)."""
    out = service.create_session(session=session, run=run, data=data)
    response.status_code = status.HTTP_201_CREATED if out.created else status.HTTP_200_OK
    return out


@router.post(
    "/api/trainer/runs/{run_id}/sessions/{index}/pairs",
    status_code=status.HTTP_204_NO_CONTENT,
    tags=["trainer"],
    responses={**ERUN, 422: {"description": "position outside the session, or a clip missing"}},
)
def add_pair(index: PathId, data: PairIn, run: RunDep, session: SessionDep) -> None:
    """Add one pair (its two clips already uploaded); the participant can label it at once."""
    uploads.add_pair(session=session, run=run, index=index, data=data)


_pairs_out_json = PairsOut.__pydantic_serializer__.to_json


def _add_pairs_json(factory: sessionmaker[Session], run_id: int, token: str, index: int, data: PairsIn) -> bytes:
    """The batch upload's answer, as :func:`add_pairs` gives it after its run dependency: the token checked (a read
    of the run's columns), then the chunk stored, in one trip to the workers' threads."""
    with factory() as session:
        autocommit_reads(session)
        run = run_columns_for_token(session.connection(), run_id, token)
        session.commit()  # the read ends: the archives are checked before the write begins
        return _pairs_out_json(uploads.add_pairs(session=session, run=run, index=index, pairs=data.pairs))


async def add_pairs_hot(scope: Scope, receive: Receive, send: Send, fastapi: ASGIApp) -> None:
    """POST .../pairs/batch as :func:`add_pairs` answers it, with the request's work (the token, the chunk) in one
    trip to the workers' threads and none of FastAPI's request handling: a worker's upload of 10 pairs took about 9 ms
    of the server's CPU that way, in blocks that every participant's request arriving meanwhile waited behind
    (docs/benchmarks.md, "Ninth pass"). A request the route's FastAPI handling would refuse before the endpoint (no
    bearer token, a path id or body it does not take) goes to it, which answers it."""
    body, messages, complete = await read_body(receive)  # the app's body limit (413) applies, as it does to FastAPI
    params = scope["path_params"]
    run_id, index, token = path_id(params["run_id"]), path_id(params["index"]), bearer_token(scope)
    data = json_body(PairsIn, request_header(scope, b"content-type"), body) if complete else None
    if data is None or run_id is None or index is None or token is None:
        await fastapi(scope, replay(messages, receive), send)
        return
    factory = scope["app"].state.sessionmaker
    out = await in_request_thread(scope, _add_pairs_json, factory, run_id, token, index, data, upload=True)
    await send_json(send, status.HTTP_200_OK, out)


@router.post(
    "/api/trainer/runs/{run_id}/sessions/{index}/pairs/batch",
    response_model=PairsOut,
    tags=["trainer"],
    responses={
        **ERUN,
        409: {"description": "a place holds another pair, or other segments"},
        413: {"description": "larger than the batch limit, or a pair's segments larger than theirs"},
        422: {"description": "a position outside the session or named twice, a clip missing, bad segments"},
    },
)
@answered_by(add_pairs_hot)
def add_pairs(index: PathId, data: PairsIn, run: RunDep, session: SessionDep) -> PairsOut:
    """Add a chunk of pairs, each with its segment arrays (``segments``: base64 of the archive that PUT
    .../pairs/{position}/segments takes) or without, in one request: one token check and one write transaction
    instead of two requests per pair. All or nothing (the error names the pair refused); idempotent on positions,
    as the one-pair endpoints are; the archives are checked before the write begins. Answered by
    :func:`add_pairs_hot` (a plain ASGI handler); this endpoint documents the route and answers what it hands
    over."""
    return uploads.add_pairs(session=session, run=RunColumns.of(run), index=index, pairs=data.pairs)


@router.put(
    "/api/trainer/runs/{run_id}/sessions/{index}/pairs/{position}/segments",
    tags=["trainer"],
    responses={
        **ERUN,
        201: {"description": "stored"},
        204: {"description": "already stored (a repeat of the upload)"},
        409: {"description": "the place holds other segments"},
        413: {"description": "larger than the segment upload limit"},
        422: {"description": "not the segments of this run (format, dtypes, shapes), or position outside the session"},
    },
)
async def put_segments(
    index: PathId,
    position: PathId,
    request: Request,
    run: RunDep,
    session: SessionDep,
    segment0: Annotated[str, Query(min_length=1, max_length=64, pattern=SEGMENT_ID)],
    segment1: Annotated[str, Query(min_length=1, max_length=64, pattern=SEGMENT_ID)],
) -> Response:
    """Upload the arrays of the two segments of the pair at ``position`` (raw body: ``np.savez_compressed`` of
    ``obs0 act0 reward0 obs1 act1 reward1``, float32, T steps each: :mod:`server.queries.segments`), before the pair
    itself. Checked by the archive's headers and stored as sent; idempotent (a repeat answers 204). The true rewards
    are privileged: no participant-facing response carries them."""
    body = await request.body()
    created = await in_upload_thread(
        uploads.store_segments,
        session=session,
        run=run,
        index=index,
        position=position,
        segment0=segment0,
        segment1=segment1,
        body=body,
    )
    return Response(status_code=status.HTTP_201_CREATED if created else status.HTTP_204_NO_CONTENT)


@router.post(
    "/api/trainer/runs/{run_id}/sessions/{index}/trained",
    status_code=status.HTTP_204_NO_CONTENT,
    tags=["trainer"],
    responses={**ERUN, 409: {"description": "the session was asked at another step"}},
)
def session_trained(index: PathId, data: TrainedIn, run: RunDep, session: SessionDep) -> None:
    """Record that the worker has learned from the session (idempotent: a resumed worker may report it again)."""
    service.session_trained(session=session, run=run, index=index, data=data)


@router.post(
    "/api/trainer/runs/{run_id}/sessions/{index}/behaviour",
    status_code=status.HTTP_204_NO_CONTENT,
    tags=["trainer"],
    responses=ERUN,
)
def add_behaviour(index: PathId, data: BehaviourIn, run: RunDep, session: SessionDep) -> None:
    """Clips of the agent's recent behaviour, shown at the end of the session."""
    service.add_behaviour(session=session, run=run, index=index, data=data)


@router.get(
    "/api/trainer/runs/{run_id}/sessions/{index}/labels", response_model=SessionLabels, tags=["trainer"], responses=ERUN
)
async def session_labels(
    run_id: PathId,
    index: PathId,
    request: Request,
    settings: SettingsDep,
    wait: Annotated[float, Query(allow_inf_nan=False)] = 0.0,
) -> SessionLabels:
    """The session's labels; with ``wait`` > 0 the request is held (long poll) until the session is complete or
    ``wait`` seconds (at most the server's long-poll limit) have passed. The held request is woken by the session's
    last label or the participant's decision (in this process; others' changes are seen within
    :data:`LONG_POLL_RECHECK_S`), not by asking the database over and over."""
    factory = request.app.state.sessionmaker
    creds = request.headers.get("authorization", "")
    token = creds[7:] if creds.lower().startswith("bearer ") else None
    deadline = time.monotonic() + min(max(wait, 0.0), settings.long_poll_seconds)

    def check() -> SessionLabels:
        with factory() as s:
            return service.session_labels(session=s, run_id=run_id, token=token, index=index)

    with notifier.listening((session_key(run_id, index), run_key(run_id))) as event:
        while True:
            event.clear()  # before looking: a wake-up from now on is not lost
            out = await in_trainer_thread(check)
            left = deadline - time.monotonic()
            if out.complete or left <= 0:
                return out
            await woken(event, min(left, LONG_POLL_RECHECK_S))


# ---- participant side


_next_json = NextView.__pydantic_serializer__.to_json


def _next_view_json(
    engine: Engine, factory: sessionmaker[Session], cookie: ParticipantCookie, settings: Settings
) -> bytes:
    """GET next's answer: a pair to label from columns when it is one (the usual answer), else the full path's."""
    view = service.next_query_from_columns(engine, cookie, settings)
    if view is not None:
        return _next_json(view)
    with factory() as session:
        return _next_json(service.next_for_cookie(session=session, cookie=cookie, settings=settings))


async def next_view_hot(scope: Scope, receive: Receive, send: Send, fastapi: ASGIApp) -> None:
    """GET /api/me/next as :func:`next_view` answers it (the cookie: 401; consent: 403), with the whole request's
    work in one trip to the thread pool."""
    app = scope["app"]
    settings = app.state.settings
    cookie = ParticipantCookie(*participant_session_from_cookie(request_cookie(scope, COOKIE_NAME), settings))
    body = await in_request_thread(scope, _next_view_json, app.state.engine, app.state.sessionmaker, cookie, settings)
    await send_json(send, 200, body)


@router.get(
    "/api/me/next",
    response_model=NextView,
    tags=["participants"],
    responses={401: {"description": "no participant session"}, 403: {"description": "no consent"}},
)
@answered_by(next_view_hot)
def next_view(cookie: ParticipantCookieDep, session: SessionDep, settings: SettingsDep) -> NextView:
    """The next pair to label, the end-of-session choice, the waiting state with the run's progress, or the end.
    Clips come with signed URLs (``left_url``, ``right_url``, ``behaviour_urls``) served without a database lookup.
    (Answered by :func:`next_view_hot`, a plain ASGI handler; this endpoint documents the route.)"""
    return service.next_for_cookie(session=session, cookie=cookie, settings=settings)


@router.post(
    "/api/me/decision",
    response_model=NextView,
    tags=["participants"],
    responses={
        401: {"description": "no participant session"},
        403: {"description": "no consent"},
        409: {"description": "no finished session to decide on"},
        422: {"description": "decision must be continue, complete or stop"},
    },
)
def decide(
    data: DecisionRequest,
    participant: CurrentParticipant,
    study: CurrentStudy,
    session: SessionDep,
    settings: SettingsDep,
) -> NextView:
    """At the end of a session: continue training, or training is complete, or I need to stop."""
    require_consent(participant)
    service.decide(session=session, participant=participant, decision=data.decision)
    view = service.next_for(session=session, participant=participant, study=study)
    return service.sign_clips(view, settings=settings, participant_id=participant.id)


@router.get(
    "/api/clips/{sha}.mp4",
    tags=["participants"],
    response_class=FileResponse,
    responses={401: {"description": "no participant session"}, 404: {"description": "no such clip for you"}},
)
async def get_clip(
    sha: str,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    p: Annotated[str, Query(max_length=12, description="signed URL: the participant")] = "",
    e: Annotated[str, Query(max_length=12, description="signed URL: expiry (Unix time)")] = "",
    s: Annotated[str, Query(max_length=64, description="signed URL: signature")] = "",
) -> Response:
    """A clip of one of the participant's own queries (or their agent's behaviour clips); 404 for anything else.

    A signed URL (``?p=..&e=..&s=..`` from GET /api/me/next) is served on its signature alone, in the event loop,
    without the database, until it expires. Without one (or after it expired) the participant's cookie and their
    ownership of the clip are checked in the database.

    A clip's name is its content hash, so it never changes: its ETag is the hash, it may be cached for a year
    (``immutable``: a browser does not even revalidate it), and a conditional GET with that ETag gets a 304 without
    the bytes (after the same authorisation, so a 304 reveals nothing a 404 would hide)."""
    if not (p and clip_signature_ok(settings, sha, p, e, s, time.time())):
        cookie = ParticipantCookie(*participant_session_from_cookie(request.cookies.get(COOKIE_NAME), settings))
        owned = SHA_RE.match(sha) is not None and await run_in_threadpool(
            service.clip_owned_by, session=session, participant_id=cookie.participant_id, nonce=cookie.nonce, sha=sha
        )
        if not owned:
            raise HTTPException(status.HTTP_404_NOT_FOUND, "no such clip")
    etag = f'"{sha}"'
    headers = {"Cache-Control": CLIP_CACHE_CONTROL, "ETag": etag}
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return FileResponse(service.clip_path(settings.clip_dir, sha), media_type="video/mp4", headers=headers)
