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
lock."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any, TypeVar

from anyio import CapacityLimiter, to_thread
from anyio.lowlevel import RunVar
from fastapi.routing import APIRoute

from server.core.db import TRAINER_THREADS, background_writes

R = TypeVar("R")
TRAINER_PREFIX = "/api/trainer/"
_trainer_limiter: RunVar[CapacityLimiter] = RunVar("prefstudy_trainer_limiter")


def trainer_limiter() -> CapacityLimiter:
    """The event loop's limiter of workers' requests."""
    try:
        return _trainer_limiter.get()
    except LookupError:
        limiter = CapacityLimiter(TRAINER_THREADS)
        _trainer_limiter.set(limiter)
        return limiter


def _as_background(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    with background_writes():
        return fn(*args, **kwargs)


async def in_trainer_thread(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    """Run ``fn`` on one of the workers' threads; its SQLite writes queue behind participants'
    (:class:`server.core.db.WriterLock`)."""
    return await to_thread.run_sync(functools.partial(_as_background, fn, *args, **kwargs), limiter=trainer_limiter())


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
