"""Tokens and the participant cookie: making and checking them, with no request plumbing (that is
:mod:`server.core.deps`)."""

from __future__ import annotations

import hashlib
import hmac
import secrets

from fastapi import HTTPException, Response, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from itsdangerous import BadSignature, URLSafeSerializer

from server.core.settings import Settings

COOKIE_NAME = "prefstudy_participant"
COOKIE_MAX_AGE = 60 * 60 * 24 * 30
"""Seconds a participant's session cookie lasts."""
bearer = HTTPBearer(auto_error=False)


def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def check_bearer(creds: HTTPAuthorizationCredentials | None, expected: str, what: str) -> None:
    """401 without a bearer token, 403 for a wrong one."""
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            f"{what} token required (Authorization: Bearer ...)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(creds.credentials.encode(), expected.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"wrong {what} token")


def cookie_serializer(settings: Settings) -> URLSafeSerializer:
    return URLSafeSerializer(settings.secret_key, salt="participant")


def participant_cookie(settings: Settings, participant_id: int) -> str:
    return cookie_serializer(settings).dumps({"p": participant_id})


def set_participant_cookie(response: Response, settings: Settings, participant_id: int) -> None:
    """The participant's session cookie (set on entering a study, by the API or the study page)."""
    response.set_cookie(
        COOKIE_NAME,
        participant_cookie(settings, participant_id),
        httponly=True,
        samesite="lax",
        secure=settings.cookie_secure,
        max_age=COOKIE_MAX_AGE,
        path="/",
    )


def participant_id_from_cookie(raw: str | None, settings: Settings) -> int:
    """The participant id a session cookie holds; 401 without one or for an invalid one."""
    if not raw:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "no participant session: open the study link first")
    try:
        return int(cookie_serializer(settings).loads(raw)["p"])
    except (BadSignature, KeyError, TypeError, ValueError):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid participant session cookie") from None
