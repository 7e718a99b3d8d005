"""Admin authentication for browsers as well as scripts: ``Authorization: Bearer <admin token>``, or the HttpOnly
admin cookie that the login form sets.

The cookie holds a fingerprint of the admin token, signed with ``settings.secret_key`` and stamped with its time:
changing either the admin token or the secret key logs every browser out, and a cookie expires after
:data:`COOKIE_MAX_AGE` seconds. It is ``SameSite=Strict`` (no cross-site request carries it), and the admin area
changes nothing through it except the session itself (login, logout), so it needs no CSRF token.
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Response, status
from itsdangerous import BadSignature, URLSafeTimedSerializer

from server.core.security import BearerDep, SettingsDep
from server.core.settings import Settings

ADMIN_COOKIE = "prefstudy_admin"
COOKIE_MAX_AGE = 12 * 60 * 60
"""Seconds an admin login lasts."""


def _serializer(settings: Settings) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(settings.secret_key, salt="admin")


def _fingerprint(token: str) -> str:
    return hashlib.sha256(b"prefstudy-admin:" + token.encode()).hexdigest()[:32]


def token_matches(token: str, settings: Settings) -> bool:
    return hmac.compare_digest(token.encode(), settings.admin_token.encode())


def set_admin_cookie(response: Response, settings: Settings) -> None:
    value = _serializer(settings).dumps({"a": _fingerprint(settings.admin_token)})
    response.set_cookie(
        ADMIN_COOKIE,
        value,
        max_age=COOKIE_MAX_AGE,
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,
        path="/",
    )


def clear_admin_cookie(response: Response, settings: Settings) -> None:
    response.delete_cookie(ADMIN_COOKIE, httponly=True, samesite="strict", secure=settings.cookie_secure, path="/")


def cookie_is_valid(raw: str, settings: Settings) -> bool:
    try:
        data = _serializer(settings).loads(raw, max_age=COOKIE_MAX_AGE)
    except BadSignature:  # includes SignatureExpired
        return False
    fp = data.get("a") if isinstance(data, dict) else None
    return isinstance(fp, str) and hmac.compare_digest(fp, _fingerprint(settings.admin_token))


def require_admin_browser(request: Request, creds: BearerDep, settings: SettingsDep) -> None:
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


AdminBrowserDep = Annotated[None, Depends(require_admin_browser)]
