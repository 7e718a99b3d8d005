"""The participant's pages. ``/study/<slug>`` enters (with a study link's ids) and shows the page the participant's
state calls for: consent, the study (labelling, end of session, waiting: one page driven by web/static/study.js over
the JSON API), declined, or completion. Errors are pages in words, never JSON or a blank page."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import jinja2
from fastapi import APIRouter, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates

from server.core.db import SessionDep
from server.core.security import SettingsDep
from server.participants import service as participants
from server.participants.models import Participant
from server.studies.models import Study
from server.studies.service import get_study
from server.web import service

WEB_DIR = Path(__file__).resolve().parents[2] / "web"
STATIC_DIR = WEB_DIR / "static"
MAX_FORM_BYTES = 16_384
_env = jinja2.Environment(loader=jinja2.FileSystemLoader(WEB_DIR / "templates"), autoescape=True)
_env.filters["simple_text"] = service.simple_text
# cache-busting for /static: changes whenever a static file changes
_env.globals["static_v"] = format(int(max((f.stat().st_mtime for f in STATIC_DIR.iterdir()), default=0)), "x")
templates = Jinja2Templates(env=_env)

router = APIRouter(tags=["pages"], include_in_schema=False)


def _page(request: Request, name: str, status_code: int = 200, **context: Any) -> HTMLResponse:
    # never cached: Back or a reload asks the server again, which shows where the participant is now
    return templates.TemplateResponse(
        request, name, context, status_code=status_code, headers={"Cache-Control": "no-store"}
    )


def _error(request: Request, exc: HTTPException, study: Study | None = None) -> HTMLResponse:
    msg = str(exc.detail) or "unknown problem"
    msg = msg[:1].upper() + msg[1:] + ("" if msg.endswith((".", "!", "?")) else ".")
    return _page(request, "error.html", exc.status_code, study=study, code=exc.status_code, message=msg)


def _show(request: Request, session: SessionDep, participant: Participant, study: Study) -> HTMLResponse:
    page = service.page_for(session=session, participant=participant, study=study)
    ctx: dict[str, Any] = {"study": study, "participant": participant}
    if page == "completion":
        ctx.update(service.completion_info(session=session, participant=participant, study=study))
    if page == "study":
        ctx["config"] = {
            "slug": study.slug,
            "page_url": f"/study/{study.slug}",
            "allowed_answers": study.allowed_answers,
            "queries_per_session": study.queries_per_session,
            "feedback_budget": study.feedback_budget,
        }
    return _page(request, f"{page}.html", **ctx)


@router.get("/", response_class=HTMLResponse)
def home(request: Request) -> HTMLResponse:
    return _page(request, "home.html")


@router.get("/study/{slug}", response_class=HTMLResponse)
def study_page(slug: str, request: Request, session: SessionDep, settings: SettingsDep) -> HTMLResponse:
    """Arrive (``?PROLIFIC_PID=..&STUDY_ID=..&SESSION_ID=..`` or ``?pid=..``; the same as POST
    /api/studies/{slug}/enter, and it sets the same cookie) or come back (the cookie), then see where you are."""
    try:
        study = get_study(session=session, slug=slug)
        data = service.arrival(dict(request.query_params))
    except HTTPException as e:
        return _error(request, e)
    if data is None:
        p = service.participant_from_cookie(request=request, session=session, settings=settings, study=study)
        if p is None:
            return _page(request, "ask_id.html", study=study)
        return _show(request, session, p, study)
    try:
        p = participants.enter(session=session, study=study, data=data)
    except HTTPException as e:
        return _error(request, e, study)
    response = _show(request, session, p, study)
    service.set_participant_cookie(response, settings, p.id)
    return response


@router.post("/study/{slug}/consent", response_model=None)
async def consent_form(
    slug: str, request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    """The consent page's form: ``answer`` = agree or decline, ``consent_version`` as shown."""
    raw = b""
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > MAX_FORM_BYTES:
            return _error(request, HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, "the form sent was too large"))
    form = {k: v[0] for k, v in parse_qs(raw.decode("utf-8", "replace")).items()}
    return await run_in_threadpool(_consent, slug, form, request, session, settings)


def _consent(
    slug: str, form: dict[str, str], request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    try:
        study = get_study(session=session, slug=slug)
    except HTTPException as e:
        return _error(request, e)
    p = service.participant_from_cookie(request=request, session=session, settings=settings, study=study)
    if p is None:
        return _page(request, "ask_id.html", status.HTTP_401_UNAUTHORIZED, study=study, expired=True)
    answer = form.get("answer")
    if answer not in ("agree", "decline"):
        return _error(request, HTTPException(422, "choose 'I agree' or 'I do not agree'"), study)
    try:
        participants.consent(
            session=session,
            participant=p,
            study=study,
            agree=answer == "agree",
            version=form.get("consent_version", ""),
        )
    except HTTPException as e:
        return _error(request, e, study)
    target = f"/study/{slug}/task" if answer == "agree" else f"/study/{slug}"
    return RedirectResponse(target, status.HTTP_303_SEE_OTHER)


@router.get("/study/{slug}/task", response_model=None)
def task_page(
    slug: str, request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    """The task and how to answer; shown after consent and at any time from the study page."""
    try:
        study = get_study(session=session, slug=slug)
    except HTTPException as e:
        return _error(request, e)
    p = service.participant_from_cookie(request=request, session=session, settings=settings, study=study)
    if p is None or p.consent_at is None:
        return RedirectResponse(f"/study/{slug}", status.HTTP_303_SEE_OTHER)
    return _page(request, "task.html", study=study, participant=p)
