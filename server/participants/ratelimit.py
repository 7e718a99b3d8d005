"""The entry rate limit: a client (IP address) enters studies and gives consent no faster than
``entry_rate_per_min`` (bursts of ``entry_burst``); faster requests are a 429 with Retry-After, and change nothing.
Behind a reverse proxy the client is the address the proxy forwards (uvicorn's ``--forwarded-allow-ips``)."""

from __future__ import annotations

import math
import threading
import time

from fastapi import HTTPException, Request, status

from server.core.settings import Settings


class ClientRateLimit:
    """A token bucket per client address (in this server process): ``burst`` requests at once, ``rate`` per
    second."""

    MAX_CLIENTS = 100_000
    """Buckets kept; beyond it the full ones (clients that have been quiet) are dropped."""

    def __init__(self) -> None:
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, client: str, rate: float, burst: int) -> float:
        """0 if the client may go on now, else the seconds until it may."""
        now = time.monotonic()
        with self._lock:
            if len(self._buckets) > self.MAX_CLIENTS:
                self._buckets = {
                    k: (t, last) for k, (t, last) in self._buckets.items() if t + (now - last) * rate < burst
                }
            tokens, last = self._buckets.get(client, (float(burst), now))
            tokens = min(float(burst), tokens + (now - last) * rate)
            if tokens >= 1.0:
                self._buckets[client] = (tokens - 1.0, now)
                return 0.0
            self._buckets[client] = (tokens, now)
            return (1.0 - tokens) / rate if rate > 0 else 60.0


def check_entry_rate(request: Request, settings: Settings) -> None:
    """Takes one token from the bucket of the request's client (the app's ``state.entry_limit``), or refuses with a
    429."""
    limiter: ClientRateLimit = request.app.state.entry_limit
    client = request.client.host if request.client else "unknown"
    wait = limiter.allow(client, settings.entry_rate_per_min / 60.0, settings.entry_burst)
    if wait > 0:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            "too many study entries from this network at once; please wait a minute and try again",
            headers={"Retry-After": str(max(1, math.ceil(wait)))},
        )
