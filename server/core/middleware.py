"""The app's middlewares (plain ASGI): the request-body size limit, the one place where request sizes are bounded,
the refusal of cross-site writes, and the Server-Timing header."""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

from fastapi import HTTPException, Request, status
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.core.routing import PHASES
from server.core.settings import Settings, normalise_origin
from server.core.templates import error_page

CLIP_UPLOAD = re.compile(r"^/api/trainer/runs/[^/]+/clips/[^/]+$")
CONSENT_FORM = re.compile(r"^/study/[^/]+/consent$")
SEGMENT_UPLOAD = re.compile(r"^/api/trainer/runs/[^/]+/sessions/[^/]+/pairs/[^/]+/segments$")
PAIRS_BATCH = re.compile(r"^/api/trainer/runs/[^/]+/sessions/[^/]+/pairs/batch$")
MAX_SEGMENT_BYTES = 4_000_000
"""Largest accepted upload of a pair's segment arrays (compressed .npz; 50 steps of Meta-World's are about 30 KB)."""
MAX_BATCH_BYTES = 16_000_000
"""Largest accepted batch of pairs with their segment arrays (JSON, the archives base64-encoded); the worker's client
keeps its batches under :data:`trainer.study.client.BATCH_BYTES`, and a single pair always fits."""
MAX_BODY_BYTES = 1_000_000
"""Largest accepted request body other than a clip upload (JSON, forms); the largest a client sends is a few KB."""
MAX_FORM_BYTES = 16_384
"""Largest accepted consent form (the study page's): two short fields."""
WRITE_METHODS = ("POST", "PUT", "PATCH", "DELETE")


@dataclass(frozen=True)
class Limit:
    size: int
    """Bytes."""
    detail: str
    """What the 413 says."""
    page: bool = False
    """Answered with the participant error page instead of JSON."""


def limit_for(method: str, path: str, settings: Settings) -> Limit:
    """How large the body of a request may be: ``max_clip_bytes`` for a clip upload, :data:`MAX_SEGMENT_BYTES` for a
    pair's segment arrays, :data:`MAX_BATCH_BYTES` for a batch of pairs, :data:`MAX_FORM_BYTES` for the consent form,
    :data:`MAX_BODY_BYTES` for anything else."""
    if method == "PUT" and CLIP_UPLOAD.match(path):
        return Limit(settings.max_clip_bytes, f"clip larger than {settings.max_clip_bytes} bytes")
    if method == "PUT" and SEGMENT_UPLOAD.match(path):
        return Limit(MAX_SEGMENT_BYTES, f"segment arrays larger than {MAX_SEGMENT_BYTES} bytes (compressed)")
    if method == "POST" and PAIRS_BATCH.match(path):
        return Limit(MAX_BATCH_BYTES, f"batch of pairs larger than {MAX_BATCH_BYTES} bytes")
    if method == "POST" and CONSENT_FORM.match(path):
        return Limit(MAX_FORM_BYTES, "the form sent was too large", page=True)
    return Limit(MAX_BODY_BYTES, f"request body larger than {MAX_BODY_BYTES} bytes")


class BodyLimit:
    """Refuse a request body over its :func:`limit_for` with a 413 before an endpoint sees it: at once by its
    Content-Length, or as soon as a body sent without one (chunked) grows past the limit, so that nothing is parsed
    or stored. The second is an ``HTTPException`` raised while the endpoint reads the body, so it must sit outside
    the app's exception handling (any ``add_middleware``)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = limit_for(scope["method"], scope["path"], self.settings)
        declared = Headers(scope=scope).get("content-length", "")
        if declared.isdigit() and int(declared) > limit.size:
            response: Response
            if limit.page:
                response = error_page(Request(scope), status.HTTP_413_CONTENT_TOO_LARGE, limit.detail)
            else:
                response = JSONResponse({"detail": limit.detail}, status.HTTP_413_CONTENT_TOO_LARGE)
            await response(scope, receive, send)
            return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit.size:
                    raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, limit.detail)
            return message

        await self.app(scope, limited, send)


class SameOriginWrites:
    """Refuse state-changing requests a browser sends from another site (cross-site request forgery) with a 403: the
    participant and admin cookies are SameSite, and this checks Sec-Fetch-Site and Origin as well. Workers and
    scripts send neither header and pass."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and scope["method"] in WRITE_METHODS
            and cross_site(Headers(scope=scope), self.settings.public_origin)
        ):
            await JSONResponse({"detail": "cross-site request refused"}, status_code=403)(scope, receive, send)
            return
        await self.app(scope, receive, send)


def cross_site(headers: Headers, public_origin: str = "") -> bool:
    """Whether a browser's write comes from another origin.

    A browser that sends Sec-Fetch-Site (every current one; scripts cannot forge it in a browser) is believed:
    only ``same-origin`` (a page of this server) and ``none`` (the user's own action) pass. This matters because a
    page with ``Referrer-Policy: no-referrer`` makes Chromium post its forms with ``Origin: null``. Without that
    header the Origin decides: it must be ``public_origin`` when one is configured (behind a proxy), else the
    request's Host; ``X-Forwarded-Host`` is never trusted (any client can send it). ``Origin: null`` is refused.
    """
    fetch_site = headers.get("sec-fetch-site")
    if fetch_site is not None:
        return fetch_site not in ("same-origin", "none")
    origin = headers.get("origin")
    if origin is None:
        return False
    if origin == "null":
        return True
    if public_origin:
        try:
            return normalise_origin(origin) != public_origin
        except ValueError:
            return True
    return urlsplit(origin).netloc != headers.get("host")


class ServerTiming:
    """A ``Server-Timing: app;dur=<ms>`` header on every response: how long the app took from receiving the request
    to starting the answer (the browser's developer tools show it; bench/server_load.py separates it from the time
    a request waited before the app saw it); for the hot routes also the phases of their trip to the thread pool
    (:func:`server.core.routing.in_request_thread`)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()

        async def timed(message: Message) -> None:
            if message["type"] == "http.response.start":
                value = b"app;dur=%.1f" % ((time.perf_counter() - start) * 1000)
                for name, s in scope.get(PHASES, {}).items():
                    value += b", %s;dur=%.2f" % (name.encode(), s * 1000)
                message = {**message, "headers": [*message.get("headers", []), (b"server-timing", value)]}
            await send(message)

        await self.app(scope, receive, timed)
