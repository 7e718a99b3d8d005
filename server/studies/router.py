from __future__ import annotations

from fastapi import APIRouter, status

from server.core.deps import AdminDep, CurrentParticipant, CurrentStudy, SessionDep
from server.core.responses import E404_STUDY, EADMIN, EPARTICIPANT
from server.core.routing import OneHopRoute
from server.participants.service import require_consent
from server.studies import outcomes, service, wording
from server.studies.models import Study
from server.studies.schemas import (
    ComprehensionAnswerIn,
    ComprehensionOut,
    PageTimeIn,
    StudyAdmin,
    StudyCreate,
    StudyPublic,
    StudyUpdateOut,
)

router = APIRouter(route_class=OneHopRoute, tags=["studies"])


@router.get("/api/studies/{slug}", response_model=StudyPublic, responses=E404_STUDY)
def get_study(slug: str, session: SessionDep) -> Study:
    return service.get_study(session=session, slug=slug)


@router.post(
    "/api/admin/studies",
    response_model=StudyAdmin,
    status_code=status.HTTP_201_CREATED,
    responses={**EADMIN, 409: {"description": "slug taken"}, 422: {"description": "invalid study"}},
)
def create_study(data: StudyCreate, session: SessionDep, _: AdminDep) -> Study:
    return service.create_study(session=session, data=data)


@router.put(
    "/api/admin/studies/{slug}",
    response_model=StudyUpdateOut,
    responses={
        **EADMIN,
        404: {"description": "no such study"},
        409: {"description": "the study has participants and the change is not only wording"},
        422: {"description": "invalid study"},
    },
)
def update_study(slug: str, data: StudyCreate, session: SessionDep, _: AdminDep) -> StudyUpdateOut:
    """Change a study's definition: once participants have entered, only its wording, as a new version (the
    labels given so far keep the hash of the version they were given under)."""
    study = service.get_study(session=session, slug=slug)
    study, new = wording.update_study(session=session, study=study, data=data, new=service.study_values(data))
    return StudyUpdateOut(
        slug=study.slug,
        definition_version=study.definition_version,
        definition_hash=study.definition_hash,
        new_version=new,
    )


@router.get("/api/admin/studies", response_model=list[StudyAdmin], responses=EADMIN)
def list_studies(session: SessionDep, _: AdminDep) -> list[Study]:
    return service.list_studies(session=session)


@router.post(
    "/api/me/comprehension",
    response_model=ComprehensionOut,
    tags=["participants"],
    responses={
        **EPARTICIPANT,
        409: {"description": "no comprehension check, or every condition is full"},
        503: {"description": "too many runs are waiting for a worker: try again later (nothing is recorded)"},
    },
)
def comprehension(
    data: ComprehensionAnswerIn, participant: CurrentParticipant, study: CurrentStudy, session: SessionDep
) -> ComprehensionOut:
    """Answer the study's comprehension check (once). A right answer assigns the participant's condition and creates
    their run; a wrong one screens them out (no run, no slot) and sends them back with the screened-out code."""
    require_consent(participant)
    passed = outcomes.comprehension(session=session, participant=participant, study=study, answer=data.answer)
    return ComprehensionOut(
        passed=passed, redirect_url=None if passed else outcomes.redirect_url(study, "screened_out")
    )


@router.post(
    "/api/me/page-time",
    status_code=status.HTTP_204_NO_CONTENT,
    tags=["participants"],
    responses={**EPARTICIPANT, 404: {"description": "no such session"}},
)
def page_time(data: PageTimeIn, participant: CurrentParticipant, session: SessionDep) -> None:
    """How long the study page has been visible during a feedback session (the export's ``page_ms``)."""
    require_consent(participant)
    outcomes.page_time(session=session, participant=participant, index=data.session_index, ms=data.ms)
