"""Wake-ups inside one server process: a request that waits for something (a worker's long-poll for its session's
labels) listens on keys, and the request that makes it happen (the session's last label, the participant's decision
or the end of their study) wakes those keys' listeners at once, instead of the waiter asking the database every
fraction of a second.

Listeners are asyncio events of the event loop; ``wake`` may be called from any thread (request work runs in the
thread pool). On PostgreSQL a wake-up also travels to the other server processes on the same database
(``prefstudy serve --workers N``, or servers on several hosts) as a ``NOTIFY`` (:class:`PostgresBridge`). A waiter
also looks again every few seconds, so a wake-up missed (a bridge reconnecting, a process killed between its commit
and its wake-up) is seen that late at worst."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import uuid
from collections import defaultdict
from collections.abc import Hashable, Iterator

from sqlalchemy import Engine, text

log = logging.getLogger(__name__)
CHANNEL = "prefstudy_wake"
"""The PostgreSQL notification channel of wake-ups."""


class Notifier:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._listeners: dict[Hashable, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = defaultdict(set)
        self._bridges: set[PostgresBridge] = set()

    @contextlib.contextmanager
    def listening(self, keys: tuple[Hashable, ...]) -> Iterator[asyncio.Event]:
        """An event set whenever one of ``keys`` is woken while the block runs. Listen first, then look at the
        database, then wait: a wake-up between the look and the wait is not lost (clear the event before looking)."""
        event = asyncio.Event()
        entry = (asyncio.get_running_loop(), event)
        with self._lock:
            for key in keys:
                self._listeners[key].add(entry)
        try:
            yield event
        finally:
            with self._lock:
                for key in keys:
                    listeners = self._listeners.get(key)
                    if listeners is not None:
                        listeners.discard(entry)
                        if not listeners:
                            del self._listeners[key]

    def wake(self, key: Hashable) -> None:
        """Set the event of every listener of ``key`` (from any thread, outside the event loop: on PostgreSQL this
        sends the wake-up to the other server processes too, one round trip)."""
        self.wake_here(key)
        with self._lock:
            bridges = list(self._bridges)
        for bridge in bridges:
            bridge.publish(key)

    def wake_here(self, key: Hashable) -> None:
        """Set the event of every listener of ``key`` in this process."""
        with self._lock:
            entries = list(self._listeners.get(key, ()))
        for loop, event in entries:
            with contextlib.suppress(RuntimeError):  # that loop has closed (a test's client went away)
                loop.call_soon_threadsafe(event.set)

    def add_bridge(self, bridge: PostgresBridge) -> None:
        with self._lock:
            self._bridges.add(bridge)

    def remove_bridge(self, bridge: PostgresBridge) -> None:
        with self._lock:
            self._bridges.discard(bridge)

    def listeners(self) -> int:
        """How many (key, listener) pairs are registered."""
        with self._lock:
            return sum(len(v) for v in self._listeners.values())


async def woken(event: asyncio.Event, timeout: float) -> bool:
    """Wait for ``event`` at most ``timeout`` seconds; whether it was set."""
    try:
        await asyncio.wait_for(event.wait(), max(0.0, timeout))
        return True
    except TimeoutError:
        return False


notifier = Notifier()
"""The process's notifier."""


class PostgresBridge:
    """Wake-ups between the server processes of one PostgreSQL database: :meth:`publish` sends a key as
    ``NOTIFY prefstudy_wake, '<json>'`` (through the engine's pool, in autocommit: one round trip, and only for the
    rare wake-ups: a session's last label, a decision, the end of a study), and a thread of its own, on a connection
    of its own, ``LISTEN``s and wakes this process's listeners of each key another process sent. It reconnects after
    a lost connection; wake-ups sent meanwhile are missed and the long-polls' recheck covers them."""

    RECONNECT_S = 1.0

    def __init__(self, engine: Engine, target: Notifier) -> None:
        self.engine = engine
        self.target = target
        self.sender = uuid.uuid4().hex[:16]
        """This bridge's id in its payloads: its own notifications are not delivered twice."""
        self.listening = threading.Event()
        """Set while the LISTEN connection is up (tests wait for it)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        url = engine.url.set(drivername="postgresql")
        self._conninfo = url.render_as_string(hide_password=False)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._listen, name="prefstudy-listen", daemon=True)
        self._thread.start()
        self.target.add_bridge(self)

    def stop(self) -> None:
        self.target.remove_bridge(self)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def publish(self, key: Hashable) -> None:
        payload = json.dumps({"s": self.sender, "k": list(key) if isinstance(key, tuple) else key})
        try:
            with self.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
                c.execute(text("SELECT pg_notify(:channel, :payload)"), {"channel": CHANNEL, "payload": payload})
        except Exception:  # the wake-up is a hastener: the recheck still finds the change
            log.warning("could not send a wake-up to the other server processes", exc_info=True)

    def deliver(self, payload: str) -> None:
        """Wake this process's listeners of the key in a notification (not one of its own)."""
        try:
            msg = json.loads(payload)
            if msg["s"] == self.sender:
                return
            key = msg["k"]
            self.target.wake_here(tuple(key) if isinstance(key, list) else key)
        except (ValueError, KeyError, TypeError):
            log.warning("ignored a malformed wake-up %r", payload[:200])

    def _listen(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(self._conninfo, autocommit=True) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.listening.set()
                    while not self._stop.is_set():
                        for n in conn.notifies(timeout=0.5):
                            self.deliver(n.payload)
            except Exception:
                log.warning("the wake-up listener lost its connection; reconnecting", exc_info=True)
            finally:
                self.listening.clear()
            self._stop.wait(self.RECONNECT_S)


@contextlib.contextmanager
def bridged(engine: Engine) -> Iterator[PostgresBridge | None]:
    """While the block runs (the app's lifespan), this process's wake-ups and those of the other server processes
    on the same PostgreSQL database reach each other; nothing on SQLite (one process)."""
    if engine.dialect.name != "postgresql":
        yield None
        return
    bridge = PostgresBridge(engine, notifier)
    bridge.start()
    try:
        yield bridge
    finally:
        bridge.stop()


def session_key(run_id: int, index: int) -> tuple[str, int, int]:
    """Woken when feedback session ``index`` of a run is completely labelled: its worker's long-poll returns."""
    return ("session", run_id, index)


def run_key(run_id: int) -> tuple[str, int]:
    """Woken when a run's participant decides at the end of a session or ends the study: its long-polls return."""
    return ("run", run_id)
