"""The study service's app factory: settings, the database engine, the routers, the middlewares and the error
handlers wired together."""

from __future__ import annotations

import gc
import sys
from contextlib import asynccontextmanager

from anyio import to_thread
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from sqlalchemy.orm import sessionmaker

from server.admin.router import router as admin_router
from server.core.db import REQUEST_THREADS, BackgroundCheckpoints, make_engine
from server.core.errors import add_error_handlers
from server.core.middleware import BodyLimit, SameOriginWrites, ServerTiming
from server.core.notify import bridged
from server.core.routing import HotRoutes, OneHopRoute
from server.core.settings import Settings, get_settings
from server.core.templates import STATIC_DIR
from server.labels.ratelimit import LabelRateLimit
from server.labels.router import router as labels_router
from server.pages.router import router as pages_router
from server.participants.ratelimit import ClientRateLimit
from server.participants.router import router as participants_router
from server.queries.router import router as queries_router
from server.runs.router import router as runs_router
from server.studies.router import router as studies_router


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    engine = make_engine(settings.resolved_database_url, sqlite_synchronous=settings.sqlite_synchronous)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.clip_dir.mkdir(parents=True, exist_ok=True)
        # every server process (`--workers N` runs this lifespan in each): the event loop and the request threads
        # take the GIL from each other sooner than Python's default 5 ms (docs/benchmarks.md, "Fourth pass")
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(settings.gil_switch_interval_ms / 1000)
        # what the process holds once started (modules, the ORM's mappers, the schemas: about 150,000 objects) is
        # left out of the garbage collector's full passes, each of which would otherwise stop every request for
        # about 70 ms (docs/benchmarks.md, "Fifth pass"); the garbage there is now is collected first. A program
        # that froze objects of its own before (a pre-fork server) keeps them frozen: only a freeze made here is
        # undone at shutdown (gc cannot unfreeze part of the frozen set)
        freeze = settings.gc_freeze_at_start
        unfreeze = freeze and gc.get_freeze_count() == 0
        if freeze:
            gc.collect()
            gc.freeze()
        try:
            # request threads sized for the database (its connection pool), not anyio's default of 40
            to_thread.current_default_thread_limiter().total_tokens = REQUEST_THREADS
            with (
                bridged(engine) as bridge,  # PostgreSQL: wake-ups to and from the other server processes
                BackgroundCheckpoints(engine, settings.sqlite_checkpoint_interval_s) as checkpoints,  # SQLite
            ):
                app.state.wake_bridge, app.state.checkpoints = bridge, checkpoints
                yield
            engine.dispose()
        finally:
            sys.setswitchinterval(switch_interval)  # an app served inside another program (tests) leaves it as it was
            if unfreeze:
                gc.unfreeze()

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
    app.state.entry_limit = ClientRateLimit()
    for r in (studies_router, participants_router, queries_router, labels_router, runs_router, admin_router):
        app.include_router(r)
    app.include_router(pages_router)
    app.router.routes.insert(0, HotRoutes(queries_router, labels_router))  # GET next, POST label, batch upload
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    # the last added is the outermost: a cross-site write is refused before its size is looked at
    app.add_middleware(BodyLimit, settings=settings)
    app.add_middleware(SameOriginWrites, settings=settings)
    app.add_middleware(ServerTiming)
    add_error_handlers(app)
    app.router.route_class = OneHopRoute  # the routes added here (the health check)

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, str]:
        with engine.connect() as c:
            c.exec_driver_sql("SELECT 1")
        return {"status": "ok"}

    return app
