"""The route class of every router: a plain (sync) endpoint is run as an async one that does its work in the thread
pool, so that a request makes one trip to the thread pool.

FastAPI runs a sync endpoint in the pool, and then, because the endpoint was sync, validates its response model in
the pool as well: a second trip, taken while the request's database session (closed only after serialization) still
holds its connection. Under load that is a deadlock: every pool thread waits for a connection, and every connection
is held by a request waiting for a thread to serialize its answer. Wrapped, the endpoint's result is serialized in
the event loop, and the session closes right after.

Workers' requests (``/api/trainer/...``: uploads, heartbeats, long-polls' looks) run on threads of their own, at most
:data:`TRAINER_THREADS` at once: a burst of uploads (50 workers topping up their sessions at once) queues there, and
never takes the threads that answer participants; on SQLite their writes queue behind participants' on the writer
lock. Uploads of segment arrays run one at a time (:data:`UPLOAD_THREADS`).

The participants' two hot routes (GET next, POST label) and the workers' batch upload of pairs are answered by plain
ASGI handlers (:func:`answered_by`): no FastAPI dependency solving, request object or response validation, the whole
request's work (database, view, JSON) in one trip to the thread pool (the upload's on the workers' threads). Their
FastAPI endpoints stay as they were: they document the routes (OpenAPI, ``/docs``) and answer whatever the hot
handler hands back (a body, token or path id it does not take), so every refusal there is FastAPI's own."""

from __future__ import annotations

import functools
import inspect
import json
import re
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from anyio import CapacityLimiter, to_thread
from anyio.lowlevel import RunVar
from fastapi import APIRouter
from fastapi.routing import APIRoute
from fastapi.security.utils import get_authorization_scheme_param
from pydantic import BaseModel, ValidationError
from starlette._utils import get_route_path
from starlette.datastructures import URLPath
from starlette.requests import cookie_parser
from starlette.routing import BaseRoute, Match, NoMatchFound
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.core.db import TRAINER_THREADS, background_writes, take_lock_wait
from server.core.params import INT_MAX

R = TypeVar("R")
TRAINER_PREFIX = "/api/trainer/"
_trainer_limiter: RunVar[CapacityLimiter] = RunVar("prefstudy_trainer_limiter")
_upload_limiter: RunVar[CapacityLimiter] = RunVar("prefstudy_upload_limiter")

UPLOAD_THREADS = 1
"""Workers' uploads of segment arrays (the batch of pairs, one pair's segments) that run at once, on the workers'
threads: each is milliseconds of the GIL in a row (decoding, the archives' checks), and two or more of them at once
stretch every participant's request far more than twice one does (a thread that gave up the GIL for the database
waits for it behind each busy thread: docs/benchmarks.md, "Twelfth pass"). The others queue, and a burst of uploads
(50 workers topping up their sessions at once) is answered one after the other."""


def _loop_limiter(var: RunVar[CapacityLimiter], size: int) -> CapacityLimiter:
    """The event loop's limiter kept in ``var``, made with ``size`` tokens on first use."""
    try:
        return var.get()
    except LookupError:
        limiter = CapacityLimiter(size)
        var.set(limiter)
        return limiter


def trainer_limiter() -> CapacityLimiter:
    """The event loop's limiter of workers' requests."""
    return _loop_limiter(_trainer_limiter, TRAINER_THREADS)


def upload_limiter() -> CapacityLimiter:
    """The event loop's limiter of workers' uploads of segment arrays (:data:`UPLOAD_THREADS`)."""
    return _loop_limiter(_upload_limiter, UPLOAD_THREADS)


def _as_background(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    with background_writes():
        return fn(*args, **kwargs)


async def in_trainer_thread(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    """Run ``fn`` on one of the workers' threads; its SQLite writes queue behind participants'
    (:class:`server.core.db.WriterLock`)."""
    return await to_thread.run_sync(functools.partial(_as_background, fn, *args, **kwargs), limiter=trainer_limiter())


async def in_upload_thread(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    """:func:`in_trainer_thread` for an upload of segment arrays: one at a time (:data:`UPLOAD_THREADS`)."""
    async with upload_limiter():
        return await in_trainer_thread(fn, *args, **kwargs)


def one_thread_hop(endpoint: Callable[..., Any], trainer: bool = False) -> Callable[..., Any]:
    """``endpoint`` if it is async (or a generator, which FastAPI streams), else an async function with its signature
    that runs it in the thread pool (on the workers' threads when ``trainer``)."""
    if (
        inspect.iscoroutinefunction(endpoint)
        or inspect.isgeneratorfunction(endpoint)
        or inspect.isasyncgenfunction(endpoint)
    ):
        return endpoint

    if trainer:

        @functools.wraps(endpoint)
        async def in_trainer(*args: Any, **kwargs: Any) -> Any:
            return await in_trainer_thread(endpoint, *args, **kwargs)

        return in_trainer

    @functools.wraps(endpoint)
    async def in_thread(*args: Any, **kwargs: Any) -> Any:
        return await to_thread.run_sync(functools.partial(endpoint, *args, **kwargs))

    return in_thread


class OneHopRoute(APIRoute):
    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, one_thread_hop(endpoint, trainer=path.startswith(TRAINER_PREFIX)), **kwargs)


# ---- the hot routes

HotHandler = Callable[[Scope, Receive, Send, ASGIApp], Awaitable[None]]
"""A route's plain ASGI handler: ``(scope, receive, send, fastapi)``, where ``fastapi`` is the route's FastAPI
handling, to hand a request over to (with :func:`replay` when the handler read the body)."""
HOT_HANDLER = "prefstudy_hot_handler"
_DECLINED = "prefstudy.hot_declined"
_HANDLER = "prefstudy.hot_handler"


def answered_by(hot: HotHandler) -> Callable[[Callable[..., R]], Callable[..., R]]:
    """Mark a FastAPI endpoint as answered by the plain ASGI handler ``hot`` (:class:`HotRoutes`); the endpoint
    documents the route and answers what ``hot`` hands over. The app's middlewares and exception handlers apply to
    both: an ``HTTPException`` raised by ``hot`` is answered as FastAPI answers one."""

    def mark(endpoint: Callable[..., R]) -> Callable[..., R]:
        setattr(endpoint, HOT_HANDLER, hot)
        return endpoint

    return mark


class HotRoutes(BaseRoute):
    """The app's first route: the requests of the routes marked :func:`answered_by` in ``routers``, by method and
    exact path, go straight to their handlers, past FastAPI's routing (which matches an included router's routes
    twice per request) and its request handling. Any other request is not matched here (one dictionary look-up).
    (FastAPI's own OpenTelemetry spans, where an operator configures them, see these two without their route's name
    and body.)"""

    def __init__(self, *routers: APIRouter) -> None:
        self.handlers: dict[tuple[str, str], HotHandler] = {}
        self.templated: list[tuple[str, re.Pattern[str], HotHandler]] = []
        """Routes with path parameters (the workers' batch upload): method, the route's own path pattern, handler."""
        for router in routers:
            for route in router.routes:
                hot = getattr(route.endpoint, HOT_HANDLER, None) if isinstance(route, APIRoute) else None
                if not isinstance(route, APIRoute) or hot is None:
                    continue
                for method in route.methods or ():
                    if route.param_convertors:
                        self.templated.append((method, route.path_regex, hot))
                    else:
                        self.handlers[method, route.path] = hot

    def _find(self, scope: Scope) -> tuple[HotHandler, dict[str, str]] | None:
        if scope["type"] != "http" or scope.get(_DECLINED):
            return None
        method, path = scope["method"], get_route_path(scope)
        hot = self.handlers.get((method, path))
        if hot is not None:
            return hot, {}
        if path.startswith(TRAINER_PREFIX):
            for wanted, pattern, handler in self.templated:
                found = pattern.match(path) if method == wanted else None
                if found is not None:
                    return handler, found.groupdict()
        return None

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        found = self._find(scope)
        if found is None:
            return Match.NONE, {}
        return Match.FULL, {"path_params": found[1], _HANDLER: found[0]}

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        await scope[_HANDLER](scope, receive, send, self.fastapi)

    def url_path_for(self, name: str, /, **path_params: Any) -> URLPath:
        """No name of its own (the hot routes' endpoints keep theirs): ``app.url_path_for`` goes on to the next."""
        raise NoMatchFound(name, path_params)

    @staticmethod
    async def fastapi(scope: Scope, receive: Receive, send: Send) -> None:
        """The request as FastAPI routes and handles it (dependencies, validation, the endpoint)."""
        scope[_DECLINED] = True
        await scope["app"].router(scope, receive, send)


# ---- what hot handlers share


def request_cookie(scope: Scope, name: str) -> str | None:
    """A cookie of the request, as Starlette's ``Request.cookies`` reads it: every Cookie header in order (an HTTP/2
    client may split its cookies over several), a later value of a name replacing an earlier one."""
    found = None
    for key, value in scope["headers"]:
        if key == b"cookie":
            found = cookie_parser(value.decode("latin-1")).get(name, found)
    return found


def request_header(scope: Scope, name: bytes) -> str | None:
    """The first value of a request header (``name`` in lower case), as Starlette's ``Headers.get``."""
    for key, value in scope["headers"]:
        if key == name:
            return value.decode("latin-1")
    return None


M = TypeVar("M", bound=BaseModel)


def json_body(model: type[M], content_type: str | None, body: bytes) -> M | None:
    """The body as FastAPI would take it (JSON, by its content type), when it is a valid ``model``; else None (the
    route's FastAPI handling then refuses it with its own answer)."""
    if content_type is None or content_type.partition(";")[0].strip().lower() != "application/json":
        return None
    try:
        return model.model_validate(json.loads(body))
    except (ValueError, RecursionError, ValidationError):
        # not JSON (JSONDecodeError, UnicodeDecodeError are ValueErrors), nested deeper than the parser goes, or not
        # the model: FastAPI's own handling answers it (400 or 422)
        return None


def path_id(value: str) -> int | None:
    """A path parameter as :data:`server.core.params.PathId` takes it, when it is written as plain digits (else
    None: FastAPI's handling answers it)."""
    if not (value.isascii() and value.isdigit()) or (len(value) > 1 and value[0] == "0"):
        return None
    number = int(value)
    return number if number <= INT_MAX else None


def bearer_token(scope: Scope) -> str | None:
    """The request's bearer token as FastAPI's ``HTTPBearer`` reads it, or None where it would find none."""
    scheme, token = get_authorization_scheme_param(request_header(scope, b"authorization"))
    return token if scheme.lower() == "bearer" and token else None


async def read_body(receive: Receive) -> tuple[bytes, list[Message], bool]:
    """The request's body, the messages it came in, and whether it is complete (False: the client disconnected)."""
    messages: list[Message] = []
    chunks: list[bytes] = []
    while True:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request":
            return b"".join(chunks), messages, False
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks), messages, True


def replay(messages: list[Message], receive: Receive) -> Receive:
    """A ``receive`` that gives ``messages`` again, then what ``receive`` gives: the request as it came, for the
    route's FastAPI handling after a hot handler read its body."""
    pending = list(messages)

    async def again() -> Message:
        return pending.pop(0) if pending else await receive()

    return again


PHASES = "prefstudy.phases"
"""The scope key of a hot request's phases (seconds, by name), which :class:`server.core.middleware.ServerTiming`
adds to its Server-Timing header (in ms)."""


async def in_request_thread(
    scope: Scope, fn: Callable[..., R], /, *args: Any, trainer: bool = False, upload: bool = False
) -> R:
    """``fn(*args)`` in the thread pool, as ``to_thread.run_sync`` runs it, with where the time went in the request's
    Server-Timing: ``wait`` (from the hand-off until a thread runs it: the pool's queue, a thread's wake-up, the
    GIL), ``work`` (the call), ``cpu`` (the thread's CPU time in the call; ``work`` minus ``cpu`` is the time it
    waited for the database or the GIL), ``lock`` (the part of ``work`` it queued for this process's SQLite writer
    lock behind another write: 0 when it did not, and on PostgreSQL) and ``back`` (from its end until the event
    loop takes the result up). With ``trainer``, on the workers' threads, as :func:`in_trainer_thread` runs it;
    with ``upload`` as well, one upload at a time, as :func:`in_upload_thread` runs it (``wait`` includes its queue)."""
    marks: list[float] = []

    def timed() -> R:
        marks.append(time.perf_counter())
        cpu = time.thread_time()
        take_lock_wait()  # anything an earlier call on this thread left
        try:
            return fn(*args)
        finally:
            marks.append(time.thread_time() - cpu)
            marks.append(take_lock_wait())
            marks.append(time.perf_counter())

    start = time.perf_counter()
    try:
        if upload:
            async with upload_limiter():
                return await to_thread.run_sync(_as_background, timed, limiter=trainer_limiter())
        if trainer:
            return await to_thread.run_sync(_as_background, timed, limiter=trainer_limiter())
        return await to_thread.run_sync(timed)
    finally:
        if len(marks) == 4:
            began, cpu, lock, ended = marks
            scope[PHASES] = {
                "wait": began - start,
                "work": ended - began,
                "cpu": cpu,
                "lock": lock,
                "back": time.perf_counter() - ended,
            }


async def send_json(send: Send, status_code: int, body: bytes) -> None:
    """A JSON answer with the headers FastAPI gives one (``Response(content, media_type="application/json")``)."""
    await send(
        {
            "type": "http.response.start",
            "status": status_code,
            "headers": [(b"content-length", str(len(body)).encode()), (b"content-type", b"application/json")],
        }
    )
    await send({"type": "http.response.body", "body": body})
