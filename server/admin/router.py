"""Admin-scoped endpoints. The oracle labeller reads true returns here; no participant route ever carries them."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel
from sqlalchemy import select

from server.core.db import SessionDep
from server.core.params import PathId
from server.core.responses import EADMIN
from server.core.security import AdminDep
from server.participants.models import Participant
from server.queries.models import FeedbackSession, QueryPair

router = APIRouter(tags=["admin"])


class QueryTruth(BaseModel):
    query_id: int
    true_return0: float | None
    true_return1: float | None
    segment_length: int | None = None


@router.get(
    "/api/admin/queries/{query_id}/truth",
    response_model=QueryTruth,
    responses={**EADMIN, 404: {"description": "no such query"}},
)
def query_truth(query_id: PathId, session: SessionDep, _: AdminDep) -> QueryTruth:
    pair = session.get(QueryPair, query_id)
    if pair is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {query_id}")
    return QueryTruth(query_id=pair.id, true_return0=pair.true_return0, true_return1=pair.true_return1)


class BehaviourTruth(BaseModel):
    session_index: int | None
    success: list[float | None]


@router.get(
    "/api/admin/studies/{slug}/participants/{pid}/behaviour",
    response_model=BehaviourTruth,
    responses={**EADMIN, 404: {"description": "no such participant"}},
)
def behaviour_truth(slug: str, pid: str, session: SessionDep, _: AdminDep) -> BehaviourTruth:
    """Whether the recent-behaviour clips of the participant's latest session reached the goal (for simulated
    participants' stopping rules; never shown to participants)."""
    from server.queries.models import BehaviourClip
    from server.runs.models import Run
    from server.studies.models import Study

    p = session.scalar(
        select(Participant)
        .join(Study, Study.id == Participant.study_id)
        .where(Study.slug == slug, Participant.external_id == pid)
    )
    if p is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no participant {pid!r} in study {slug!r}")
    fs = session.scalar(
        select(FeedbackSession)
        .join(Run, Run.id == FeedbackSession.run_id)
        .where(Run.participant_id == p.id)
        .order_by(FeedbackSession.index.desc())
        .limit(1)
    )
    if fs is None:
        return BehaviourTruth(session_index=None, success=[])
    clips = session.scalars(
        select(BehaviourClip).where(BehaviourClip.session_id == fs.id).order_by(BehaviourClip.position)
    )
    return BehaviourTruth(session_index=fs.index, success=[c.success for c in clips])


# the researcher tools (exports, run curves) and the admin area's HTML pages
from server.admin import pages, researcher  # noqa: E402

router.include_router(researcher.router)
router.include_router(pages.router)
