from __future__ import annotations

from fastapi import APIRouter, status

from server.core.deps import AdminDep, SessionDep
from server.core.responses import E404_STUDY, EADMIN
from server.studies import service
from server.studies.models import Study
from server.studies.schemas import StudyAdmin, StudyCreate, StudyPublic

router = APIRouter(tags=["studies"])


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


@router.get("/api/admin/studies", response_model=list[StudyAdmin], responses=EADMIN)
def list_studies(session: SessionDep, _: AdminDep) -> list[Study]:
    return service.list_studies(session=session)
