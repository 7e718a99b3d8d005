from __future__ import annotations

from pydantic import BaseModel


class QueryTruth(BaseModel):
    query_id: int
    true_return0: float | None
    true_return1: float | None
    segment_length: int | None = None
    swapped: bool = False
    """Shown with segment 1 on the left (randomised placement)."""
    true_return_left: float | None = None
    """The true return of the clip shown on the left (what a simulated participant compares)."""
    true_return_right: float | None = None
    control: str | None = None
    """A control pair shown under this id (issue 17): its kind, ``gold`` or ``repeat`` (never a training label)."""
    expected: str | None = None
    """A control pair: the side, as shown, whose answer agrees with gold or with the earlier answer."""


class BehaviourTruth(BaseModel):
    session_index: int | None
    success: list[float | None]


class StudyLink(BaseModel):
    """A participant's signed study link (what ``prefstudy study link`` prints)."""

    pid: str
    sig: str
    path: str
    """``/study/<slug>?pid=...&sig=...``, relative to the server's public origin."""
