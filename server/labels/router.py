from __future__ import annotations

import math
import threading
import time

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status

from server.core.db import SessionDep
from server.core.security import CurrentParticipant, SettingsDep
from server.labels import service
from server.labels.schemas import LabelAck, LabelIn
from server.studies.models import Study

router = APIRouter(tags=["labels"])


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


def rate_limit(request: Request, participant: CurrentParticipant, settings: SettingsDep) -> None:
    limiter: LabelRateLimit = request.app.state.label_limit
    wait = limiter.allow(participant.id, settings.label_rate_per_s, settings.label_burst)
    if wait > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, "too many labels at once; slow down",
                            headers={"Retry-After": str(max(1, math.ceil(wait)))})  # fmt: skip


@router.post(
    "/api/me/labels",
    response_model=LabelAck,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"description": "duplicate of the stored label: nothing new stored"},
        401: {"description": "no participant session"},
        403: {"description": "no consent"},
        404: {"description": "no such query for this participant"},
        409: {"description": "query already labelled differently, or the study ended"},
        422: {"description": "invalid body or a choice the study does not allow"},
        429: {"description": "labels posted faster than a person labels (see Retry-After); nothing stored"},
    },
    dependencies=[Depends(rate_limit)],
)
def submit_label(data: LabelIn, participant: CurrentParticipant, session: SessionDep, response: Response) -> LabelAck:
    study = session.get(Study, participant.study_id)
    assert study is not None
    ack = service.submit(session=session, participant=participant, study=study, data=data)
    if ack.duplicate:
        response.status_code = status.HTTP_200_OK
    return ack
