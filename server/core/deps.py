"""Every ``Annotated`` dependency a handler takes, and the functions behind them: the request's database session and
the app's settings; who is calling (admin, worker, the run's worker, a participant); and what the caller's
credentials lead to (the participant's study). Handlers import these; services never do."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials
from sqlalchemy.orm import Session, sessionmaker

from server.admin.auth import ADMIN_COOKIE, cookie_is_valid, token_matches
from server.core.params import PathId
from server.core.routing import in_trainer_thread
from server.core.security import COOKIE_NAME, ParticipantCookie, bearer, check_bearer, participant_session_from_cookie
from server.core.settings import Settings
from server.participants.models import Participant
from server.participants.ratelimit import check_entry_rate
from server.participants.service import authenticate as authenticate_participant
from server.runs.models import Run
from server.runs.service import authenticate_run
from server.studies.models import Study

# ---- the request's session and the app's settings


async def get_session(request: Request) -> AsyncIterator[Session]:
    """One session per request, closed as soon as the endpoint returns (``scope="function"``), in the event loop.

    Closing must not wait for a worker thread: with SQLite a session that still holds the write lock would
    otherwise wait for a thread while every thread waits for that lock.
    """
    factory: sessionmaker[Session] = request.app.state.sessionmaker
    session = factory()
    try:
        yield session
    finally:
        session.close()


SessionDep = Annotated[Session, Depends(get_session, scope="function")]


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


# ---- admins and workers


# Pure dependencies are async: FastAPI runs a sync dependency in the thread pool, one hop per dependency per request.


async def require_admin(creds: BearerDep, settings: SettingsDep) -> None:
    check_bearer(creds, settings.admin_token, "admin")


async def require_worker(creds: BearerDep, settings: SettingsDep) -> None:
    check_bearer(creds, settings.worker_token, "worker")


async def require_admin_browser(request: Request, creds: BearerDep, settings: SettingsDep) -> None:
    """Admin access by bearer token or admin cookie. Nothing offered: 401; a wrong token or a bad cookie: 403.
    A bearer header, when present, decides alone (a script's wrong token is not rescued by a browser cookie)."""
    if creds is not None:  # HTTPBearer hands over only a Bearer header
        if not token_matches(creds.credentials, settings):
            raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong admin token")
        return
    raw = request.cookies.get(ADMIN_COOKIE)
    if not raw:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "admin token required (Authorization: Bearer ..., or log in at /admin/login)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not cookie_is_valid(raw, settings):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "invalid or expired admin session: log in again")


AdminDep = Annotated[None, Depends(require_admin)]
"""The admin API: the admin token as a bearer header."""
AdminBrowserDep = Annotated[None, Depends(require_admin_browser)]
"""The admin area and the researcher's tools: the admin token as a bearer header, or the admin cookie."""
WorkerDep = Annotated[None, Depends(require_worker)]
"""Claiming a run: the worker token."""


def _authenticate_run(session: Session, run_id: int, token: str | None) -> Run:
    try:
        return authenticate_run(session=session, run_id=run_id, token=token)
    finally:
        # the read transaction ends here, giving its connection back: the endpoint may wait for a thread (or for an
        # upload's body), and a connection held meanwhile could leave the pool empty for the threads that run
        session.commit()


async def current_run(run_id: PathId, creds: BearerDep, session: SessionDep) -> Run:
    return await in_trainer_thread(_authenticate_run, session, run_id, creds.credentials if creds else None)


RunDep = Annotated[Run, Depends(current_run)]
"""The run of the path's ``run_id``, for the worker holding its token."""


# ---- participants


def current_participant(request: Request, session: SessionDep, settings: SettingsDep) -> Participant:
    return authenticate_participant(session=session, cookie=request.cookies.get(COOKIE_NAME), settings=settings)


CurrentParticipant = Annotated[Participant, Depends(current_participant)]
"""The participant whose session cookie the request carries; 401 without a valid one."""


async def participant_cookie(request: Request, settings: SettingsDep) -> ParticipantCookie:
    participant_id, nonce = participant_session_from_cookie(request.cookies.get(COOKIE_NAME), settings)
    return ParticipantCookie(participant_id, nonce)


ParticipantCookieDep = Annotated[ParticipantCookie, Depends(participant_cookie)]
"""The hot path's participant: the signed cookie's participant id and session nonce, checked without the database
(401 for a missing, forged or expired cookie). The endpoint checks the nonce in its own first statement
(:func:`server.queries.service.load_participant`), so the request makes one trip to the thread pool."""


def cookie_participant(request: Request, session: SessionDep, settings: SettingsDep) -> Participant | None:
    try:
        return current_participant(request, session, settings)
    except HTTPException:
        return None


CookieParticipant = Annotated[Participant | None, Depends(cookie_participant)]
"""The participant whose session cookie the request carries, or None (no cookie, or an invalid one)."""


async def limit_entry(request: Request, settings: SettingsDep) -> None:
    check_entry_rate(request, settings)


EntryRateLimit = Annotated[None, Depends(limit_entry)]
"""Entering a study or consenting: one token of the client's bucket (429 when it is empty)."""


def current_study(participant: CurrentParticipant, session: SessionDep) -> Study:
    study = session.get(Study, participant.study_id)
    session.commit()  # as in current_participant: no read transaction left open while the endpoint waits
    assert study is not None  # a participant's study is never deleted (foreign key)
    return study


CurrentStudy = Annotated[Study, Depends(current_study)]
"""The study of the current participant."""
