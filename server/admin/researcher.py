"""The researcher's tools over HTTP: exports (feedback counts as in the paper's Table 6, labels, consent records) as
CSV or JSON, and a run's success-rate curve as a PNG. Admin token as a bearer header, or the admin area's cookie."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from sqlalchemy.orm import Session

from server.admin import exports, service
from server.admin.plots import success_curve_png
from server.core.deps import AdminBrowserDep, SessionDep
from server.core.params import PathId
from server.core.responses import EADMIN
from server.core.routing import OneHopRoute
from server.studies.models import Study

router = APIRouter(route_class=OneHopRoute, tags=["admin"])


# ---- researcher tools: exports and run curves (bearer token, or the admin area's cookie)

ExportKind = Literal["counts", "labels", "consent", "sessions", "quality"]
ExportFormat = Annotated[Literal["csv", "json"], Query(alias="format", description="csv or json")]
MEDIA = {"csv": "text/csv; charset=utf-8", "json": "application/json"}
EXPORT_DOC = (
    "counts: feedback counts in the shape of the paper's Table 6, one row per (env, algorithm), a column per "
    "participant (external id) with the labels they gave, then mean and the sample standard deviation (ddof=1); "
    "labels: every label with its context; consent: one consent record per participant; sessions: every feedback "
    "session with its labels, the behaviour clips shown at its end (how many reached the goal) and the decision. "
    "Timestamps are ISO 8601 in UTC with the zone. CSV: UTF-8, header row, CRLF line ends."
)


def export_response(*, session: Session, kind: str, fmt: str, study: Study | None) -> Response:
    body = exports.export(session=session, kind=kind, fmt=fmt, study=study)
    service.end_read(session)
    disposition = f'attachment; filename="{exports.filename(kind, fmt, study)}"'
    return Response(
        body.encode("utf-8"),
        media_type=MEDIA[fmt],
        headers={"Content-Disposition": disposition, "Cache-Control": "no-store"},
    )


@router.get(
    "/api/admin/studies/{slug}/export/{kind}",
    response_class=Response,
    description=EXPORT_DOC,
    responses={
        **EADMIN,
        404: {"description": "no such study"},
        200: {"content": {"text/csv": {}, "application/json": {}}},
    },
)
def export_study(
    slug: str, kind: ExportKind, session: SessionDep, _: AdminBrowserDep, fmt: ExportFormat = "csv"
) -> Response:
    study = service.get_study(session=session, slug=slug)
    return export_response(session=session, kind=kind, fmt=fmt, study=study)


@router.get(
    "/api/admin/export/{kind}",
    response_class=Response,
    description=EXPORT_DOC + " Over all studies.",
    responses={**EADMIN, 200: {"content": {"text/csv": {}, "application/json": {}}}},
)
def export_all(kind: ExportKind, session: SessionDep, _: AdminBrowserDep, fmt: ExportFormat = "csv") -> Response:
    return export_response(session=session, kind=kind, fmt=fmt, study=None)


@router.get(
    "/api/admin/runs/{run_id}/success.png",
    response_class=Response,
    responses={**EADMIN, 404: {"description": "no such run"}, 200: {"content": {"image/png": {}}}},
)
def run_success_png(run_id: PathId, session: SessionDep, _: AdminBrowserDep) -> Response:
    """The run's success rate over env steps (and the feedback used), from the evaluations its worker posted."""
    metrics, title = service.run_curve(session=session, run_id=run_id)  # the read ends before the (slow) drawing
    return Response(success_curve_png(metrics, title), media_type="image/png", headers={"Cache-Control": "no-store"})
