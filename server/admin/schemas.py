from __future__ import annotations

from pydantic import BaseModel


class QueryTruth(BaseModel):
    query_id: int
    true_return0: float | None
    true_return1: float | None
    segment_length: int | None = None


class BehaviourTruth(BaseModel):
    session_index: int | None
    success: list[float | None]
