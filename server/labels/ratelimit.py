"""The label rate limit: a participant posts labels no faster than a person labels (``label_rate_per_s``, bursts of
``label_burst``); faster posts are a 429 with Retry-After, and nothing is stored."""

from __future__ import annotations

import math
import threading
import time

from fastapi import HTTPException, Request, status

from server.core.deps import ParticipantCookieDep, SettingsDep
from server.core.settings import Settings


class LabelRateLimit:
    """A token bucket per participant (in this server process): ``burst`` labels at once, ``rate`` per second."""

    def __init__(self) -> None:
        self._buckets: dict[int, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, participant_id: int, rate: float, burst: int) -> float:
        """0 if a label may be posted now, else the seconds until one may."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(participant_id, (float(burst), now))
            tokens = min(float(burst), tokens + (now - last) * rate)
            if tokens >= 1.0:
                self._buckets[participant_id] = (tokens - 1.0, now)
                return 0.0
            self._buckets[participant_id] = (tokens, now)
            return (1.0 - tokens) / rate if rate > 0 else 60.0


def take_label_token(limiter: LabelRateLimit, participant_id: int, settings: Settings) -> None:
    """Take one token of the participant's bucket, or refuse with a 429 (Retry-After: when one is back)."""
    wait = limiter.allow(participant_id, settings.label_rate_per_s, settings.label_burst)
    if wait > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, "too many labels at once; slow down",
                            headers={"Retry-After": str(max(1, math.ceil(wait)))})  # fmt: skip


async def rate_limit(request: Request, cookie: ParticipantCookieDep, settings: SettingsDep) -> None:
    """The dependency of the label endpoint: takes one token from the participant's bucket (the app's
    ``state.label_limit``), or refuses with a 429. Pure (no database: the signed cookie names the participant), so it
    runs in the event loop. The buckets are per server process: with ``prefstudy serve --workers N`` a participant
    may post up to N times the rate (each of their requests lands on any one process)."""
    take_label_token(request.app.state.label_limit, cookie.participant_id, settings)
