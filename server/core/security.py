"""Tokens and the participant cookie: making and checking them, with no request plumbing (that is
:mod:`server.core.deps`)."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import NamedTuple

from fastapi import HTTPException, Response, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer

from server.core.settings import Settings

COOKIE_NAME = "prefstudy_participant"


class ParticipantCookie(NamedTuple):
    """What a valid participant cookie says: who, and the session nonce the participant's row must still hold."""

    participant_id: int
    nonce: str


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


def cookie_serializer(settings: Settings) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(settings.secret_key, salt="participant")


def participant_cookie(settings: Settings, participant_id: int, nonce: str) -> str:
    """Signed: the participant's id and session nonce, and (by the timed serializer) when it was issued."""
    return cookie_serializer(settings).dumps({"p": participant_id, "n": nonce})


def set_participant_cookie(response: Response, settings: Settings, participant_id: int, nonce: str) -> None:
    """The participant's session cookie (set on entering a study, by the API or the study page)."""
    response.set_cookie(
        COOKIE_NAME,
        participant_cookie(settings, participant_id, nonce),
        httponly=True,
        samesite="lax",
        secure=settings.cookie_secure,
        max_age=settings.participant_session_seconds,
        path="/",
    )


def participant_session_from_cookie(raw: str | None, settings: Settings) -> tuple[int, str]:
    """The participant id and session nonce a session cookie holds; 401 without one, for an invalid one, and for
    one issued more than ``participant_session_seconds`` ago (whatever the browser's own expiry says)."""
    if not raw:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "no participant session: open the study link first")
    try:
        data = cookie_serializer(settings).loads(raw, max_age=settings.participant_session_seconds)
        return int(data["p"]), str(data["n"])
    except SignatureExpired:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "participant session expired: open the study link again"
        ) from None
    except (BadSignature, KeyError, TypeError, ValueError):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid participant session cookie") from None


def nonce_matches(recorded: str | None, given: str) -> bool:
    """Whether a cookie's session nonce is the participant's ``recorded`` one (compared in constant time); never when
    none is recorded (the session was ended)."""
    return recorded is not None and recorded != "" and hmac.compare_digest(recorded.encode(), given.encode())


def link_signature(settings: Settings, slug: str, pid: str) -> str:
    """The ``sig`` of a signed participant link (``prefstudy study link``): an HMAC of the study and the id."""
    msg = f"prefstudy-link\0{slug}\0{pid}".encode()
    return hmac.new(settings.secret_key.encode(), msg, hashlib.sha256).hexdigest()[:32]


def link_signature_ok(settings: Settings, slug: str, pid: str, sig: str | None) -> bool:
    return bool(sig) and hmac.compare_digest(link_signature(settings, slug, pid).encode(), (sig or "").encode())


# ---- signed clip URLs: a clip is served on its URL's signature, without a database round trip

CLIP_URL_WINDOW_S = 3600
"""A signed clip URL expires at the end of the next full window of this many seconds after it was made (so 1 to 2
windows later). The expiry is rounded to the window so that a clip's URL stays the same for a window: the browser's
cache, keyed by URL, keeps serving it without a download."""


def clip_url_expiry(now: float) -> int:
    return (int(now) // CLIP_URL_WINDOW_S + 2) * CLIP_URL_WINDOW_S


def clip_signature(settings: Settings, sha: str, participant_id: int, expires: int) -> str:
    """The HMAC that lets participant ``participant_id`` fetch clip ``sha`` until ``expires`` (Unix time)."""
    msg = f"prefstudy-clip\0{sha}\0{participant_id}\0{expires}".encode()
    return hmac.new(settings.secret_key.encode(), msg, hashlib.sha256).hexdigest()[:32]


def signed_clip_url(settings: Settings, sha: str, participant_id: int, now: float) -> str:
    """``/api/clips/<sha>.mp4?p=..&e=..&s=..``: the clip for this participant, servable without a database lookup
    until its expiry (after it, the same path asks for the participant's cookie and checks ownership again)."""
    e = clip_url_expiry(now)
    return f"/api/clips/{sha}.mp4?p={participant_id}&e={e}&s={clip_signature(settings, sha, participant_id, e)}"


def clip_signature_ok(settings: Settings, sha: str, p: str, e: str, s: str, now: float) -> bool:
    """Whether a clip URL's ``p``, ``e`` and ``s`` are a signature for ``sha`` that has not expired."""
    if not (p.isdigit() and e.isdigit()) or int(e) < now or len(p) > 12 or len(e) > 12:
        return False
    return hmac.compare_digest(clip_signature(settings, sha, int(p), int(e)).encode(), s.encode())
