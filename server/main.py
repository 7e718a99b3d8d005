"""The study service: app factory with routers, lifespan and the database wiring."""

from __future__ import annotations

import logging
import math
import re
from contextlib import asynccontextmanager
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, HTTPException, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DataError
from sqlalchemy.orm import sessionmaker
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.admin.router import router as admin_router
from server.core.db import make_engine
from server.core.settings import Settings, get_settings
from server.labels.router import LabelRateLimit
from server.labels.router import router as labels_router
from server.participants.router import router as participants_router
from server.queries.router import router as queries_router
from server.runs.router import router as runs_router
from server.studies.router import router as studies_router
from server.web.router import STATIC_DIR
from server.web.router import router as web_router

log = logging.getLogger(__name__)
CLIP_UPLOAD = re.compile(r"^/api/trainer/runs/[^/]+/clips/[^/]+$")
MAX_BODY_BYTES = 1_000_000
"""Largest accepted request body other than a clip upload (JSON, forms); the largest a client sends is a few KB."""


class BodyLimit:
    """Refuse a request body over the limit (``max_clip_bytes`` for a clip upload, :data:`MAX_BODY_BYTES` for anything
    else) with a 413 before an endpoint sees it: at once by its Content-Length, or as soon as a body sent without
    one (chunked) grows past the limit, so that nothing is parsed or stored."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        clip = scope["method"] == "PUT" and CLIP_UPLOAD.match(scope["path"]) is not None
        limit = self.settings.max_clip_bytes if clip else MAX_BODY_BYTES
        detail = f"{'clip' if clip else 'request body'} larger than {limit} bytes"
        declared = Headers(scope=scope).get("content-length", "")
        if declared.isdigit() and int(declared) > limit:
            await JSONResponse({"detail": detail}, status.HTTP_413_CONTENT_TOO_LARGE)(scope, receive, send)
            return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, detail)
            return message

        await self.app(scope, limited, send)


def finite(value: Any) -> Any:
    """``value`` with NaN and infinities (which Python's JSON parser accepts, and JSON cannot hold) as None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    engine = make_engine(settings.resolved_database_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.clip_dir.mkdir(parents=True, exist_ok=True)
        yield
        engine.dispose()

    app = FastAPI(
        title="prefstudy",
        version="0.1.0",
        lifespan=lifespan,
        description="Preference studies with people in the loop: participants label pairs of clips; "
        "trainer workers claim runs, upload queries and wait for labels.",
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = sessionmaker(engine, expire_on_commit=False)
    app.state.label_limit = LabelRateLimit()
    for r in (studies_router, participants_router, queries_router, labels_router, runs_router, admin_router):
        app.include_router(r)
    app.include_router(web_router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    # inside the middleware below: the endpoint itself reads the body, so a 413 raised while it streams in is
    # answered by the app's exception handling
    app.add_middleware(BodyLimit, settings=settings)

    @app.middleware("http")
    async def same_origin_writes(request: Request, call_next):
        """Refuse state-changing requests a browser sends from another site (cross-site request forgery): the
        participant and admin cookies are SameSite, and this checks Origin / Sec-Fetch-Site as well. Workers and
        scripts send neither header and pass."""
        if request.method in ("POST", "PUT", "PATCH", "DELETE"):
            origin = request.headers.get("origin")
            host = request.headers.get("x-forwarded-host") or request.headers.get("host")
            cross = request.headers.get("sec-fetch-site") == "cross-site"
            if cross or (origin is not None and (origin == "null" or urlsplit(origin).netloc != host)):
                return JSONResponse({"detail": "cross-site request refused"}, status_code=403)
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        """FastAPI's own 422, except that it echoes a NaN or Infinity the client sent as null: as it was, the answer
        could not be written as JSON and became a 500."""
        return JSONResponse(
            {"detail": finite(jsonable_encoder(exc.errors()))}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT
        )

    @app.exception_handler(DataError)
    async def unstorable_value(request: Request, exc: DataError) -> JSONResponse:
        """A value the database refuses (PostgreSQL: a NUL character in a text, a number out of range, a text
        longer than its column): the transaction was rolled back, so the request changed nothing."""
        log.warning("%s %s: value refused by the database: %s", request.method, request.url.path, exc.orig)
        return JSONResponse(
            {"detail": "a value in the request cannot be stored (a NUL character, or a number or text too large)"},
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        )

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, str]:
        with engine.connect() as c:
            c.exec_driver_sql("SELECT 1")
        return {"status": "ok"}

    return app
