"""Admin authentication for browsers as well as scripts: ``Authorization: Bearer <admin token>``, or the HttpOnly
admin cookie that the login form sets.

The cookie holds a fingerprint of the admin token, signed with ``settings.secret_key`` and stamped with its time:
changing either the admin token or the secret key logs every browser out, and a cookie expires after
:data:`COOKIE_MAX_AGE` seconds. It is ``SameSite=Strict`` (no cross-site request carries it), and the admin area
changes nothing through it except the session itself (login, logout), so it needs no CSRF token. The dependency that
checks either (``AdminBrowserDep``) is in :mod:`server.core.deps`.
"""

from __future__ import annotations

import hashlib
import hmac

from fastapi import Response
from itsdangerous import BadSignature, URLSafeTimedSerializer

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
