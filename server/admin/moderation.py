"""What the researcher does to runs and participants: cancel a run (its worker stops at its next heartbeat) and end
a participant's sessions (their cookies stop working). Each as an admin API call and as a form of the run page."""

from __future__ import annotations

from fastapi import APIRouter, status
from fastapi.responses import RedirectResponse

from server.admin import service
from server.admin.pages import AdminPageRoute
from server.core.deps import AdminBrowserDep, AdminDep, SessionDep
from server.core.params import PathId
from server.core.responses import EADMIN
from server.core.routing import OneHopRoute

router = APIRouter(route_class=OneHopRoute, tags=["admin"])
forms = APIRouter(route_class=AdminPageRoute, tags=["admin pages"], include_in_schema=False)


@router.post(
    "/api/admin/runs/{run_id}/cancel",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={**EADMIN, 404: {"description": "no such run"}},
)
def cancel_run(run_id: PathId, session: SessionDep, _: AdminDep) -> None:
    """End a pending or running run (the worker's next heartbeat answers ``stop``) and the participant's part in the
    study. A finished run stays as it was."""
    service.cancel_run(session=session, run_id=run_id)


@router.post(
    "/api/admin/participants/{participant_id}/revoke",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={**EADMIN, 404: {"description": "no such participant"}},
)
def revoke_participant(participant_id: PathId, session: SessionDep, _: AdminDep) -> None:
    """End the participant's sessions: every cookie issued to them so far stops working."""
    service.revoke_participant(session=session, participant_id=participant_id)


@forms.post("/admin/runs/{run_id}/cancel")
def cancel_run_form(run_id: PathId, session: SessionDep, _: AdminBrowserDep) -> RedirectResponse:
    service.cancel_run(session=session, run_id=run_id)
    return RedirectResponse(f"/admin/runs/{run_id}", status.HTTP_303_SEE_OTHER)


@forms.post("/admin/runs/{run_id}/revoke")
def revoke_participant_form(run_id: PathId, session: SessionDep, _: AdminBrowserDep) -> RedirectResponse:
    """The run page's button: end the sessions of the run's participant."""
    run = service.get_run(session=session, run_id=run_id)
    service.revoke_participant(session=session, participant_id=run.participant_id)
    return RedirectResponse(f"/admin/runs/{run_id}", status.HTTP_303_SEE_OTHER)
