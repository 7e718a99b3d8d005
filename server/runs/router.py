from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.core.deps import AdminDep, RunDep, SessionDep, SettingsDep, WorkerDep
from server.core.responses import EADMIN, ERUN
from server.core.routing import OneHopRoute
from server.runs import service
from server.runs.models import Run
from server.runs.schemas import ClaimRequest, ClaimResponse, FinishIn, HeartbeatResponse, MetricIn, Progress, RunAdmin

router = APIRouter(route_class=OneHopRoute, tags=["trainer"])


@router.post(
    "/api/trainer/claim",
    response_model=ClaimResponse,
    responses={
        204: {"description": "no run to claim"},
        401: {"description": "no worker token"},
        403: {"description": "wrong worker token"},
    },
)
def claim(data: ClaimRequest, session: SessionDep, settings: SettingsDep, _: WorkerDep) -> ClaimResponse | Response:
    got = service.claim(session=session, worker_id=data.worker_id, lease_seconds=settings.lease_seconds)
    return got if got is not None else Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/api/trainer/runs/{run_id}/heartbeat", response_model=HeartbeatResponse, responses=ERUN)
def heartbeat(progress: Progress, run: RunDep, session: SessionDep, settings: SettingsDep) -> HeartbeatResponse:
    stop = service.heartbeat(session=session, run=run, progress=progress, lease_seconds=settings.lease_seconds)
    return HeartbeatResponse(status=run.status, stop=stop, lease_seconds=settings.lease_seconds)


@router.post("/api/trainer/runs/{run_id}/metrics", status_code=status.HTTP_204_NO_CONTENT, responses=ERUN)
def metrics(data: MetricIn, run: RunDep, session: SessionDep) -> None:
    service.add_metric(session=session, run=run, data=data)


@router.post("/api/trainer/runs/{run_id}/finish", status_code=status.HTTP_204_NO_CONTENT, responses=ERUN)
def finish(data: FinishIn, run: RunDep, session: SessionDep) -> None:
    service.finish(session=session, run=run, data=data)


@router.get("/api/admin/runs", response_model=list[RunAdmin], responses=EADMIN)
def list_runs(session: SessionDep, _: AdminDep) -> list[Run]:
    return service.list_runs(session=session)
