"""Database engine and write transactions. SQLite gets WAL and foreign keys; PostgreSQL is selected by the URL. (A
request's session is a dependency: :mod:`server.core.deps`.)"""

from __future__ import annotations

import functools
import threading
import weakref
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import DeclarativeBase, Session

P = ParamSpec("P")
R = TypeVar("R")

REQUEST_THREADS = 12
"""Threads that run requests' database work (anyio's limiter, set by the app at startup; anyio's default is 40). The
database, not the thread count, bounds the throughput: SQLite has one writer at a time and a small PostgreSQL server a
few busy connections per core; more threads only queue inside the database and steal the event loop's CPU."""
TRAINER_THREADS = 4
"""Threads for workers' requests, apart from the participants' (:mod:`server.core.routing`)."""
POOL_SIZE = REQUEST_THREADS + TRAINER_THREADS + 4
"""Connections: one per thread (a request holds at most one, only inside its thread: :mod:`server.core.routing`),
plus a few spare."""
POOL_RECYCLE_S = 1800
"""PostgreSQL connections are replaced after this long (no pre-ping per checkout: a connection the server dropped
fails its first statement, the pool is invalidated, and :func:`retry_dropped` runs the work again once)."""


SQLITE_SYNCHRONOUS = "FULL"
"""SQLite's ``synchronous`` level: FULL, with WAL, makes every committed (so acknowledged) write survive a power
loss, at the cost of one fsync per commit."""


class WriterLock:
    """The lock a process's SQLite writers queue on (an object, so that tests can watch it)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def acquire(self) -> None:
        self._lock.acquire()

    def release(self) -> None:
        self._lock.release()


engine_writer_locks: weakref.WeakKeyDictionary[Engine, WriterLock] = weakref.WeakKeyDictionary()
"""Each SQLite engine's writer lock."""


class Base(DeclarativeBase):
    pass


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": 30}, pool_size=POOL_SIZE, max_overflow=0
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            # FULL, not NORMAL: under WAL, NORMAL does not fsync at COMMIT, so a label acknowledged just before a
            # power loss could vanish; FULL fsyncs the WAL at every commit (docs: README, Operations, Durability)
            cur.execute(f"PRAGMA synchronous={SQLITE_SYNCHRONOUS}")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        # Writers of this process queue on a lock before BEGIN IMMEDIATE: a waiting thread wakes the moment the
        # writer before it ends, where SQLite's own busy handler would poll with sleeps of up to 100 ms.
        writer = WriterLock()
        engine_writer_locks[engine] = writer

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn):
            # readers: a plain (deferred) BEGIN, lock-free under WAL; writers (begin_write) take the write lock up
            # front, waiting for it, instead of failing on a lock upgrade in the middle of the transaction
            if not conn.get_execution_options().get("write"):
                conn.exec_driver_sql("BEGIN")
                return
            writer.acquire()
            try:
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            except BaseException:
                writer.release()
                raise
            conn.info["prefstudy_writer"] = True

        def end_write(conn, sql: str) -> None:
            # the commit/rollback events come before the driver's own: end the transaction here, so that the lock is
            # released only once it is durable (or undone) and SQLite's own lock is free (the driver's commit or
            # rollback that follows finds no open transaction and does nothing)
            if conn.info.pop("prefstudy_writer", False):
                try:
                    dbapi_conn = conn.connection.dbapi_connection
                    if dbapi_conn.in_transaction:
                        dbapi_conn.execute(sql)
                finally:
                    writer.release()

        event.listen(engine, "commit", lambda conn: end_write(conn, "COMMIT"))
        event.listen(engine, "rollback", lambda conn: end_write(conn, "ROLLBACK"))

        return engine
    return create_engine(url, pool_size=POOL_SIZE, max_overflow=0, pool_recycle=POOL_RECYCLE_S)


def retry_dropped(fn: Callable[P, R]) -> Callable[P, R]:
    """Run a service function again, once, when its database connection turned out to be dropped (the PostgreSQL
    server restarted, a proxy closed an idle connection): SQLAlchemy has then invalidated the pool, so the second try
    gets a fresh connection. Only for work that is safe to repeat: reads, and writes that are idempotent (a label's
    insert is: the repeat finds the first one's row)."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except DBAPIError as e:
            if not e.connection_invalidated:
                raise
            session = kwargs.get("session")
            if isinstance(session, Session):
                session.rollback()
            return fn(*args, **kwargs)

    return wrapper


def begin_write(session: Session) -> None:
    """Start the session's next transaction as a write transaction (SQLite: BEGIN IMMEDIATE, after ending an open
    read transaction; loaded objects stay usable, sessions do not expire on commit). On PostgreSQL an open read
    transaction simply goes on as the write transaction: no COMMIT and BEGIN round trips between the two."""
    if session.in_transaction():
        if session.get_bind().dialect.name != "sqlite":
            return
        session.commit()
    session.connection(execution_options={"write": True})


def writes(fn: Callable[P, R]) -> Callable[P, R]:
    """A service function that writes: its transaction starts as a write transaction and never outlives the call
    (committed on return, rolled back on an exception), so no lock is held while a request waits for anything."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        session = kwargs["session"]
        assert isinstance(session, Session)
        begin_write(session)
        try:
            out = fn(*args, **kwargs)
        except BaseException:
            session.rollback()
            raise
        if session.in_transaction():
            session.commit()
        return out

    return wrapper
