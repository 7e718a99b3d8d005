"""Database engine and write transactions. SQLite gets WAL and foreign keys; PostgreSQL is selected by the URL. (A
request's session is a dependency: :mod:`server.core.deps`.)"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import functools
import logging
import sqlite3
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from typing import ParamSpec, TypeVar

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import DeclarativeBase, Session

P = ParamSpec("P")
R = TypeVar("R")

log = logging.getLogger(__name__)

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


SQLITE_SYNCHRONOUS = ("NORMAL", "FULL")
"""SQLite's ``synchronous`` levels a server may run with (the setting ``sqlite_synchronous``; the operator's choice,
docs/operations.md "How the server stores data"). In WAL mode both keep every acknowledged commit through a killed or
crashed process (the commit is in the WAL file, which the operating system holds); NORMAL fsyncs only at checkpoints,
so an operating-system crash or power loss can lose the last commits before it, where FULL fsyncs the WAL at every
commit (one fsync under the writer lock per label, the largest item of the label's time in the profile)."""

_background_writes: contextvars.ContextVar[bool] = contextvars.ContextVar("prefstudy_background_writes", default=False)


@contextlib.contextmanager
def background_writes() -> Iterator[None]:
    """Writes made inside this block (the workers' requests: :mod:`server.core.routing`) queue behind participants'
    on SQLite's writer lock (:class:`WriterLock`)."""
    token = _background_writes.set(True)
    try:
        yield
    finally:
        _background_writes.reset(token)


class WriterLock:
    """The lock a process's SQLite writers queue on, with two classes of writer: participants' writes (labels,
    consent, decisions: a person waits for the answer) go before background writes (workers' uploads and heartbeats,
    :func:`background_writes`) that are waiting at the same time, so a burst of uploads does not stand between a
    participant and their label. While a background writer waits, at most :attr:`MAX_PASSES` participants' writes go
    first, so it is never starved. Each class is first come, first served, and a release hands the lock to exactly
    one waiter (no herd of woken threads competing for it and for the GIL)."""

    MAX_PASSES = 8

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._held = False
        self._queues: dict[bool, collections.deque[threading.Lock]] = {
            False: collections.deque(),
            True: collections.deque(),
        }  # by background: each waiter's gate, a lock that its release opens
        self._passes = 0
        """Participants' writes let through while a background writer waited."""

    def acquire(self, background: bool = False) -> None:
        with self._mutex:
            if not self._held:
                self._held = True
                return
            gate = threading.Lock()
            gate.acquire()
            self._queues[background].append(gate)
        began = time.perf_counter()
        gate.acquire()  # opened by release(), which hands the lock over still held
        _lock_waits.seconds = getattr(_lock_waits, "seconds", 0.0) + time.perf_counter() - began

    def release(self) -> None:
        with self._mutex:
            people, background = self._queues[False], self._queues[True]
            if background and (not people or self._passes >= self.MAX_PASSES):
                self._passes = 0
                gate = background.popleft()
            elif people:
                if background:
                    self._passes += 1
                gate = people.popleft()
            else:
                self._held = False
                return
        gate.release()

    def waiting(self, background: bool) -> int:
        """How many writers of that class wait (for tests)."""
        with self._mutex:
            return len(self._queues[background])


_lock_waits = threading.local()
"""Seconds each thread has waited for a writer lock (its ``seconds``) since :func:`take_lock_wait` last asked."""


def take_lock_wait() -> float:
    """The seconds this thread has queued for an SQLite writer lock since the last call (and start again from 0):
    the hot routes' ``lock`` phase in Server-Timing (server/core/routing.py: in_request_thread)."""
    waited = getattr(_lock_waits, "seconds", 0.0)
    _lock_waits.seconds = 0.0
    return waited


WRITE_STATEMENT = "statement"
"""The execution option ``write=WRITE_STATEMENT``: on SQLite, the connection's next transaction is one write
statement, run in SQLite's autocommit mode while the process's writer lock is held (taken at SQLAlchemy's begin,
released at its commit or rollback, which send nothing). One call into SQLite under the lock instead of a BEGIN
IMMEDIATE, the statements and a COMMIT: each call gives up the GIL and, under load, waits for it again while every
other writer waits for the lock (a label's write: :mod:`server.labels.service`). Exactly one statement, or each is
committed apart. PostgreSQL ignores it (a write there is a plain transaction)."""

engine_writer_locks: weakref.WeakKeyDictionary[Engine, WriterLock] = weakref.WeakKeyDictionary()
"""Each SQLite engine's writer lock."""


class Base(DeclarativeBase):
    pass


def make_engine(url: str, *, sqlite_synchronous: str = "FULL") -> Engine:
    """The engine of ``url``. ``sqlite_synchronous``: one of :data:`SQLITE_SYNCHRONOUS` (the server passes its
    setting; FULL for any other caller)."""
    if url.startswith("sqlite"):
        if sqlite_synchronous not in SQLITE_SYNCHRONOUS:
            choices = ", ".join(SQLITE_SYNCHRONOUS)
            raise ValueError(f"sqlite_synchronous must be one of {choices}, not {sqlite_synchronous!r}")
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": 30}, pool_size=POOL_SIZE, max_overflow=0
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            # under WAL, NORMAL does not fsync at COMMIT (a killed process loses nothing; a power loss may lose the
            # last commits), FULL fsyncs the WAL at every commit (docs/operations.md, "How the server stores data")
            cur.execute(f"PRAGMA synchronous={sqlite_synchronous}")
            cur.execute("PRAGMA busy_timeout=30000")
            if engine in _checkpointed:  # a thread of its own checkpoints (:class:`BackgroundCheckpoints`)
                cur.execute("PRAGMA wal_autocheckpoint=0")
            cur.close()

        # Writers of this process queue on a lock before BEGIN IMMEDIATE: a waiting thread wakes the moment the
        # writer before it ends, where SQLite's own busy handler would poll with sleeps of up to 100 ms.
        writer = WriterLock()
        engine_writer_locks[engine] = writer

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn):
            # readers: a plain (deferred) BEGIN, lock-free under WAL; writers (begin_write) take the write lock up
            # front, waiting for it, instead of failing on a lock upgrade in the middle of the transaction; a write
            # of one statement (write=WRITE_STATEMENT) queues on the process's lock and sends no BEGIN: SQLite runs
            # the statement as a transaction of its own, committed when it completes
            mode = conn.get_execution_options().get("write")
            if not mode:
                conn.exec_driver_sql("BEGIN")
                return
            writer.acquire(background=_background_writes.get())
            if mode != WRITE_STATEMENT:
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


_checkpointed: weakref.WeakSet[Engine] = weakref.WeakSet()
"""The SQLite engines whose write-ahead log a :class:`BackgroundCheckpoints` thread checkpoints."""


class BackgroundCheckpoints:
    """SQLite: the write-ahead log copied into the database file by a thread of its own every ``interval_s`` (a
    passive checkpoint: it waits for no reader or writer, and writers go on committing while it copies), in place
    of SQLite's automatic checkpoint. That one runs inside the commit that fills 1,000 pages of log, while the
    committing write still holds this process's writer lock: the label or upload whose commit it was, and every
    write queued behind it, waited for the copy (docs/benchmarks.md, "Tenth pass"). The engine's connections opened
    while it runs make no automatic checkpoints (idle pooled ones are closed when it starts). Stopping runs a last
    checkpoint. A no-op for PostgreSQL, an in-memory database or ``interval_s`` 0."""

    def __init__(self, engine: Engine, interval_s: float) -> None:
        self.engine, self.interval_s = engine, interval_s
        path = engine.url.database if engine.dialect.name == "sqlite" else None
        self.path = path if path and path != ":memory:" and interval_s > 0 else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.checkpoints = 0
        """Checkpoints run so far (for tests)."""

    def __enter__(self) -> BackgroundCheckpoints:
        if self.path is not None:
            _checkpointed.add(self.engine)
            self.engine.dispose()  # idle connections opened before now would still checkpoint in their commits
            self._thread = threading.Thread(target=self._run, name="sqlite-checkpoints", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=30)
            _checkpointed.discard(self.engine)

    def _run(self) -> None:
        assert self.path is not None
        conn = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
        try:
            while not self._stop.wait(self.interval_s):
                self._checkpoint(conn)
            self._checkpoint(conn)
        finally:
            conn.close()

    def _checkpoint(self, conn: sqlite3.Connection) -> None:
        try:
            conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()  # the GIL is released while SQLite copies
            self.checkpoints += 1
        except sqlite3.Error as e:  # the next one tries again; a checkpoint is never needed for durability
            log.warning("SQLite checkpoint failed: %s", e)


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


def autocommit_reads(session: Session) -> None:
    """PostgreSQL: the session's statements until its next commit run outside a transaction block, each one its own
    transaction: no BEGIN and COMMIT round trips around them. A read sees exactly what it would see inside a
    transaction (READ COMMITTED gives each statement of a transaction its own snapshot anyway); a write made this
    way must be one statement (atomic by itself). :func:`begin_write` ends this mode. Does nothing on SQLite (no
    round trips; a read transaction there is one snapshot), nor inside a transaction already begun."""
    if session.get_bind().dialect.name == "postgresql" and not session.in_transaction():
        session.connection(execution_options={"isolation_level": "AUTOCOMMIT"})


def in_autocommit(session: Session) -> bool:
    """Whether the session's current transaction runs in :func:`autocommit_reads` mode."""
    if not session.in_transaction():
        return False
    return session.connection().get_execution_options().get("isolation_level") == "AUTOCOMMIT"


def begin_write(session: Session) -> None:
    """Start the session's next transaction as a write transaction (SQLite: BEGIN IMMEDIATE, after ending an open
    read transaction; loaded objects stay usable, sessions do not expire on commit). On PostgreSQL an open read
    transaction simply goes on as the write transaction: no COMMIT and BEGIN round trips between the two (reads
    made in :func:`autocommit_reads` mode are ended first: a write transaction is a transaction)."""
    if session.in_transaction():
        if session.get_bind().dialect.name != "sqlite" and not in_autocommit(session):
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


INSUFFICIENT_PRIVILEGE = "42501"
"""PostgreSQL's SQLSTATE for "must be a member of the role whose process is being terminated" (among others)."""


def drop_database(admin: Engine, name: str, *, timeout_s: float = 60.0) -> None:
    """PostgreSQL: ``DROP DATABASE IF EXISTS name WITH (FORCE)`` on ``admin`` (an AUTOCOMMIT engine of the server),
    for scratch databases (the tests', the benchmarks'). FORCE ends the leftover connections of the role, but not an
    autovacuum worker that happens to be analysing the database's tables (it runs as the superuser, which a plain
    role may not terminate: "must be a member of the role whose process is being terminated"); that worker is done
    in moments, so the drop is tried again, every 0.5 s, for up to ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            return
        except DBAPIError as e:
            if getattr(e.orig, "sqlstate", None) != INSUFFICIENT_PRIVILEGE or time.monotonic() > deadline:
                raise
            time.sleep(0.5)
