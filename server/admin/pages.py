"""The admin area's HTML pages (templates in web/templates/admin/): studies, participants with consent status, runs
with live status, a run's success-rate curve, and the exports. Every page needs the admin token (bearer) or the
admin cookie from the login form; without it the page answers 401 (nothing offered) or 403 (wrong token, bad
cookie) with the login form as its body."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.routing import APIRoute
from fastapi.templating import Jinja2Templates
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server.admin import exports
from server.admin.auth import (
    ADMIN_COOKIE,
    AdminBrowserDep,
    clear_admin_cookie,
    cookie_is_valid,
    set_admin_cookie,
    token_matches,
)
from server.core.db import SessionDep
from server.core.params import PathId
from server.core.security import SettingsDep
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import FeedbackSession, QueryPair
from server.runs.models import Run, RunMetric
from server.studies.models import Study

ROOT = Path(__file__).resolve().parents[2]
WEB = ROOT / "web"
templates = Jinja2Templates(directory=WEB / "templates")
REFRESH_S = 10
"""Seconds between reloads of the pages with live run status."""
PAGE_HEADERS = {
    "Cache-Control": "no-store",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}


def utc(value: datetime | None) -> str:
    """A timestamp in UTC with its zone, to the second."""
    return "" if value is None else value.isoformat(timespec="seconds")


def number(value: float | None, digits: int = 2) -> str:
    return "" if value is None else f"{value:.{digits}f}"


templates.env.filters["utc"] = utc
templates.env.filters["number"] = number


def render(request: Request, name: str, context: dict[str, Any], status_code: int = 200) -> HTMLResponse:
    return templates.TemplateResponse(request, f"admin/{name}", context, status_code=status_code, headers=PAGE_HEADERS)


def login_page(request: Request, *, status_code: int = 200, error: str | None = None) -> HTMLResponse:
    path = request.url.path
    nxt = request.query_params.get("next") if path.startswith("/admin/log") else path
    return render(request, "login.html", {"error": error, "next": safe_next(nxt)}, status_code)


def safe_next(path: str | None) -> str:
    """Only a path inside the admin area (no scheme, no host, no //)."""
    if not path or not path.startswith("/admin") or "//" in path or "\\" in path:
        return "/admin"
    return path


class AdminPageRoute(APIRoute):
    """An admin page whose 401/403 answer is the login form (with that status), not a JSON body."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                return await handler(request)
            except HTTPException as e:
                if e.status_code in (status.HTTP_401_UNAUTHORIZED, status.HTTP_403_FORBIDDEN):
                    return login_page(request, status_code=e.status_code, error=str(e.detail))
                raise

        return route


router = APIRouter(route_class=AdminPageRoute, tags=["admin pages"], include_in_schema=False)


# ---- session: login, logout, stylesheet (no token needed)


@router.get("/admin/login", response_class=HTMLResponse)
def login_form(request: Request, settings: SettingsDep) -> Response:
    raw = request.cookies.get(ADMIN_COOKIE)
    if raw and cookie_is_valid(raw, settings):
        return RedirectResponse(safe_next(request.query_params.get("next")), status.HTTP_303_SEE_OTHER)
    return login_page(request)


@router.post("/admin/login", response_class=HTMLResponse)
async def login(request: Request, settings: SettingsDep) -> Response:
    """The form posts the admin token; a right one sets the admin cookie and goes on to ``next``."""
    form = parse_qs((await request.body()).decode("utf-8", "replace"))
    token = (form.get("token") or [""])[0].strip()
    nxt = safe_next((form.get("next") or ["/admin"])[0])
    if not token:
        return render(request, "login.html", {"error": "enter the admin token", "next": nxt}, 401)
    if not token_matches(token, settings):
        return render(request, "login.html", {"error": "wrong admin token", "next": nxt}, 403)
    response = RedirectResponse(nxt, status.HTTP_303_SEE_OTHER)
    set_admin_cookie(response, settings)
    return response


@router.post("/admin/logout")
def logout(settings: SettingsDep) -> Response:
    response = RedirectResponse("/admin/login", status.HTTP_303_SEE_OTHER)
    clear_admin_cookie(response, settings)
    return response


@router.get("/admin/static/admin.css")
def stylesheet() -> FileResponse:
    return FileResponse(WEB / "static" / "admin.css", media_type="text/css", headers={"Cache-Control": "max-age=300"})


# ---- pages


def end_read(session: Session) -> None:
    """End the read transaction before rendering: on SQLite every transaction holds the write lock (BEGIN
    IMMEDIATE). The loaded rows stay usable (the sessions do not expire them on commit)."""
    session.commit()


def count_by(session: Session, q: Select) -> dict[int, int]:
    """{key: count} of a ``select(key, count(...))``, grouped by its key."""
    return {k: int(n) for k, n in session.execute(q.group_by(q.selected_columns[0]))}


def labels_by_participant(session: Session, study_id: int | None = None) -> dict[int, int]:
    q = select(Label.participant_id, func.count(Label.id)).group_by(Label.participant_id)
    if study_id is not None:
        q = q.join(Participant, Participant.id == Label.participant_id).where(Participant.study_id == study_id)
    return {pid: int(n) for pid, n in session.execute(q)}


def run_rows(session: Session, study_id: int | None = None) -> list[dict[str, Any]]:
    q = (
        select(Run, Participant, Study)
        .join(Participant, Participant.id == Run.participant_id)
        .join(Study, Study.id == Run.study_id)
        .order_by(Run.id)
    )
    if study_id is not None:
        q = q.where(Run.study_id == study_id)
    labels = labels_by_participant(session, study_id)
    return [
        {
            "run": run,
            "participant": p,
            "study": st,
            "labels": labels.get(p.id, 0),
            "total_steps": (run.progress or {}).get("total_steps") or st.steps,
        }
        for run, p, st in session.execute(q)
    ]


@router.get("/admin", response_class=HTMLResponse)
def studies_page(request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    studies = list(session.scalars(select(Study).order_by(Study.id)))
    people = count_by(session, select(Participant.study_id, func.count(Participant.id)))
    consented = count_by(
        session, select(Participant.study_id, func.count(Participant.id)).where(Participant.consent_at.is_not(None))
    )
    running = count_by(session, select(Run.study_id, func.count(Run.id)).where(Run.status == "running"))
    labels = count_by(
        session,
        select(Participant.study_id, func.count(Label.id)).join(Participant, Participant.id == Label.participant_id),
    )
    rows = [
        {
            "study": s,
            "participants": people.get(s.id, 0),
            "consented": consented.get(s.id, 0),
            "running": running.get(s.id, 0),
            "labels": labels.get(s.id, 0),
        }
        for s in studies
    ]
    end_read(session)
    return render(request, "studies.html", {"rows": rows, "kinds": exports.KINDS})


@router.get("/admin/runs", response_class=HTMLResponse)
def runs_page(request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    runs = run_rows(session)
    end_read(session)
    return render(request, "runs.html", {"runs": runs, "refresh": REFRESH_S})


@router.get("/admin/studies/{slug}", response_class=HTMLResponse)
def study_page(slug: str, request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    study = session.scalar(select(Study).where(Study.slug == slug))
    if study is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no study {slug!r}")
    participants = list(
        session.scalars(select(Participant).where(Participant.study_id == study.id).order_by(Participant.id))
    )
    labels = labels_by_participant(session, study.id)
    runs = run_rows(session, study.id)
    run_of = {r["participant"].id: r["run"] for r in runs}
    counts = exports.counts_table(session=session, study=study)
    end_read(session)
    return render(
        request,
        "study.html",
        {
            "study": study,
            "participants": [
                {"p": p, "status": exports.consent_status(p), "labels": labels.get(p.id, 0), "run": run_of.get(p.id)}
                for p in participants
            ],
            "runs": runs,
            "counts": counts,
            "std_convention": exports.STD_CONVENTION,
            "kinds": exports.KINDS,
            "refresh": REFRESH_S,
        },
    )


@router.get("/admin/runs/{run_id}", response_class=HTMLResponse)
def run_page(run_id: PathId, request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    run = session.get(Run, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id}")
    participant = session.get(Participant, run.participant_id)
    study = session.get(Study, run.study_id)
    metrics = list(session.scalars(select(RunMetric).where(RunMetric.run_id == run.id).order_by(RunMetric.step)))
    n_labels = (
        select(QueryPair.session_id, func.count(Label.id).label("n"))
        .join(Label, Label.query_id == QueryPair.id)
        .where(QueryPair.run_id == run.id)
        .group_by(QueryPair.session_id)
        .subquery()
    )
    sessions = session.execute(
        select(FeedbackSession, func.coalesce(n_labels.c.n, 0))
        .outerjoin(n_labels, n_labels.c.session_id == FeedbackSession.id)
        .where(FeedbackSession.run_id == run.id)
        .order_by(FeedbackSession.index)
    ).all()
    end_read(session)
    return render(
        request,
        "run.html",
        {
            "run": run,
            "participant": participant,
            "study": study,
            "metrics": metrics,
            "sessions": [{"s": s, "labels": int(n)} for s, n in sessions],
            "total_steps": (run.progress or {}).get("total_steps") or (study.steps if study else None),
            "refresh": REFRESH_S,
        },
    )
