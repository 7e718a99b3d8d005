"""Admin-scoped endpoints. The oracle labeller reads true returns here; no participant route ever carries them. The
researcher's tools (exports, run curves) and the admin area's HTML pages are included from their own modules."""

from __future__ import annotations

from fastapi import APIRouter

from server.admin import moderation, pages, researcher, service
from server.admin.schemas import BehaviourTruth, QueryTruth, StudyLink
from server.core.deps import AdminDep, SessionDep, SettingsDep
from server.core.params import PathId
from server.core.responses import EADMIN
from server.core.routing import OneHopRoute

router = APIRouter(route_class=OneHopRoute, tags=["admin"])


@router.get(
    "/api/admin/queries/{query_id}/truth",
    response_model=QueryTruth,
    responses={**EADMIN, 404: {"description": "no such query"}},
)
def query_truth(query_id: PathId, session: SessionDep, _: AdminDep) -> QueryTruth:
    """The true returns of the pair a participant's view showed as ``query_id``, as stored and as shown; for a
    control pair (issue 17: its view looks like any pair's) also its kind and expected answer. For simulated
    participants; never shown to participants."""
    return service.query_truth(session=session, query_id=query_id)


@router.get(
    "/api/admin/studies/{slug}/participants/{pid}/behaviour",
    response_model=BehaviourTruth,
    responses={**EADMIN, 404: {"description": "no such participant"}},
)
def behaviour_truth(slug: str, pid: str, session: SessionDep, _: AdminDep) -> BehaviourTruth:
    """Whether the recent-behaviour clips of the participant's latest session reached the goal (for simulated
    participants' stopping rules; never shown to participants)."""
    return service.behaviour_truth(session=session, slug=slug, pid=pid)


@router.get(
    "/api/admin/studies/{slug}/links/{pid}",
    response_model=StudyLink,
    responses={**EADMIN, 404: {"description": "no such study"}, 422: {"description": "not a participant id"}},
)
def study_link(slug: str, pid: str, session: SessionDep, settings: SettingsDep, _: AdminDep) -> StudyLink:
    """A signed link for participant ``pid`` of study ``slug`` (for scripts that recruit, and simulated
    participants); the same signature ``prefstudy study link`` prints."""
    return service.study_link(session=session, settings=settings, slug=slug, pid=pid)


router.include_router(researcher.router)
router.include_router(moderation.router)
router.include_router(moderation.forms)
router.include_router(pages.router)
