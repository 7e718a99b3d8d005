"""Wake-ups inside one server process: a request that waits for something (a worker's long-poll for its session's
labels) listens on keys, and the request that makes it happen (the session's last label, the participant's decision
or the end of their study) wakes those keys' listeners at once, instead of the waiter asking the database every
fraction of a second.

Listeners are asyncio events of the event loop; ``wake`` may be called from any thread (request work runs in the
thread pool). Across server processes a wake-up does not travel: a waiter also looks again every few seconds, so a
change made by another process (or missed by a crash) is seen that late at worst."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import defaultdict
from collections.abc import Hashable, Iterator


class Notifier:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._listeners: dict[Hashable, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = defaultdict(set)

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
        """Set the event of every listener of ``key`` (from any thread)."""
        with self._lock:
            entries = list(self._listeners.get(key, ()))
        for loop, event in entries:
            with contextlib.suppress(RuntimeError):  # that loop has closed (a test's client went away)
                loop.call_soon_threadsafe(event.set)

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


def session_key(run_id: int, index: int) -> tuple[str, int, int]:
    """Woken when feedback session ``index`` of a run is completely labelled: its worker's long-poll returns."""
    return ("session", run_id, index)


def run_key(run_id: int) -> tuple[str, int]:
    """Woken when a run's participant decides at the end of a session or ends the study: its long-polls return."""
    return ("run", run_id)
