"""The study service: app factory with routers, lifespan and the database wiring."""

from __future__ import annotations

from contextlib import asynccontextmanager
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.orm import sessionmaker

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

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, str]:
        with engine.connect() as c:
            c.exec_driver_sql("SELECT 1")
        return {"status": "ok"}

    return app
