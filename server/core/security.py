"""Tokens, the participant cookie and the dependency aliases every router uses."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from itsdangerous import BadSignature, URLSafeSerializer

from server.core.db import SessionDep
from server.core.settings import Settings
from server.participants.models import Participant

COOKIE_NAME = "prefstudy_participant"
bearer = HTTPBearer(auto_error=False)


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _check_bearer(creds: HTTPAuthorizationCredentials | None, expected: str, what: str) -> None:
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            f"{what} token required (Authorization: Bearer ...)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(creds.credentials.encode(), expected.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"wrong {what} token")


def require_admin(creds: BearerDep, settings: SettingsDep) -> None:
    _check_bearer(creds, settings.admin_token, "admin")


def require_worker(creds: BearerDep, settings: SettingsDep) -> None:
    _check_bearer(creds, settings.worker_token, "worker")


AdminDep = Annotated[None, Depends(require_admin)]
WorkerDep = Annotated[None, Depends(require_worker)]


def cookie_serializer(settings: Settings) -> URLSafeSerializer:
    return URLSafeSerializer(settings.secret_key, salt="participant")


def participant_cookie(settings: Settings, participant_id: int) -> str:
    return cookie_serializer(settings).dumps({"p": participant_id})


def current_participant(request: Request, session: SessionDep, settings: SettingsDep) -> Participant:
    raw = request.cookies.get(COOKIE_NAME)
    if not raw:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "no participant session: open the study link first")
    try:
        pid = int(cookie_serializer(settings).loads(raw)["p"])
    except (BadSignature, KeyError, TypeError, ValueError):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid participant session cookie") from None
    participant = session.get(Participant, pid)
    # end the read transaction here: on SQLite it holds the write lock (BEGIN IMMEDIATE), and the endpoint may wait
    # for a worker thread before it runs
    session.commit()
    if participant is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session refers to no participant")
    return participant


CurrentParticipant = Annotated[Participant, Depends(current_participant)]
