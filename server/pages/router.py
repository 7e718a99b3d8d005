"""The participant's pages. ``/study/<slug>`` enters (with a study link's ids) and shows the page the participant's
state calls for: consent, the study (labelling, end of session, waiting: one page driven by web/static/study.js over
the JSON API), declined, or completion. Errors are pages in words, never JSON or a blank page."""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qs

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse

from server.core.deps import SessionDep, SettingsDep
from server.core.routing import OneHopRoute
from server.core.security import set_participant_cookie
from server.core.templates import NO_STORE, error_page, templates
from server.pages import service
from server.participants import service as participants
from server.participants.models import Participant
from server.participants.ratelimit import check_entry_rate
from server.participants.schemas import EnterRequest
from server.studies import arms, outcomes
from server.studies.models import Study
from server.studies.service import get_study

router = APIRouter(route_class=OneHopRoute, tags=["pages"], include_in_schema=False)


def _page(request: Request, name: str, status_code: int = 200, **context: Any) -> HTMLResponse:
    # never cached: Back or a reload asks the server again, which shows where the participant is now
    return templates.TemplateResponse(request, name, context, status_code=status_code, headers=NO_STORE)


def _error(request: Request, exc: HTTPException, study: Study | None = None) -> HTMLResponse:
    return error_page(request, exc.status_code, str(exc.detail), study)


def _show(request: Request, session: SessionDep, participant: Participant, study: Study) -> HTMLResponse:
    page = service.page_for(session=session, participant=participant, study=study)
    ctx: dict[str, Any] = {"study": study, "participant": participant, "arm": _arm(session, participant, study)}
    if page == "completion":
        ctx.update(service.completion_info(session=session, participant=participant, study=study))
    if page == "declined":  # screened out by consent: the study's screened-out code, if it has one
        ctx["completion_url"] = outcomes.redirect_url(study, "screened_out")
    if page == "study":
        ctx["config"] = {
            "slug": study.slug,
            "page_url": f"/study/{study.slug}",
            "allowed_answers": study.allowed_answers,
            # the current run's arm's (within-subject: this condition's), not the study's
            "queries_per_session": ctx["arm"]["queries_per_session"],
            "feedback_budget": ctx["arm"]["feedback_budget"],
            **service.design_config(study=study, participant=participant),
        }
        ctx["wording"] = ctx["config"]["wording"]
    return _page(request, f"{page}.html", **ctx)


def _arm(session: SessionDep, participant: Participant, study: Study) -> dict[str, Any]:
    """The task text, session size and budget the participant's pages show: their current run's arm's."""
    run = participants.run_of(session=session, participant=participant) if study.arms else None
    return arms.shown(study, run.arm if run is not None else participant.arm)


def _returning(
    slug: str, request: Request, session: SessionDep, settings: SettingsDep
) -> tuple[Study, Participant | None] | HTMLResponse:
    """The study of ``slug`` and its participant whose cookie the browser sent (None: no, an invalid, or another
    study's cookie); the error page for an unknown study."""
    try:
        study = get_study(session=session, slug=slug)
    except HTTPException as e:
        return _error(request, e)
    return study, service.participant_from_cookie(request=request, session=session, settings=settings, study=study)


@router.get("/", response_class=HTMLResponse)
def home(request: Request) -> HTMLResponse:
    return _page(request, "home.html")


@router.get("/study/{slug}", response_class=HTMLResponse)
def study_page(slug: str, request: Request, session: SessionDep, settings: SettingsDep) -> HTMLResponse:
    """Arrive (``?PROLIFIC_PID=..&STUDY_ID=..&SESSION_ID=..`` or ``?pid=..&sig=..``; the same as POST
    /api/studies/{slug}/enter, and it sets the same cookie) or come back (the cookie), then see where you are.

    A link naming someone else than the participant whose cookie the browser holds changes nothing: it asks first
    (``switch.html``, whose form posts to :func:`switch_form`)."""
    try:
        study = get_study(session=session, slug=slug)
        data = service.arrival(dict(request.query_params))
    except HTTPException as e:
        return _error(request, e)
    current = service.participant_from_cookie(request=request, session=session, settings=settings, study=study)
    if data is None:
        if current is None:
            return _page(request, "ask_id.html", study=study)
        return _show(request, session, current, study)
    if service.is_someone_else(current, data):
        params = service.arrival_params(data)
        return _page(request, "switch.html", study=study, participant=current, params=params)
    p = _enter(request, session, settings, study, data, current)
    if isinstance(p, HTMLResponse):
        return p
    response = _show(request, session, p, study)
    set_participant_cookie(response, settings, p.id, p.session_nonce)
    return response


def _enter(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    study: Study,
    data: EnterRequest,
    current: Participant | None,
) -> Participant | HTMLResponse:
    """The participant a link enters (rate-limited per client), or the error page."""
    try:
        check_entry_rate(request, settings)
        return participants.enter(session=session, study=study, data=data, current=current, settings=settings)
    except HTTPException as e:
        return _error(request, e, study)


@router.post("/study/{slug}/enter", response_model=None)
async def switch_form(
    slug: str, request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    """The confirmation page's form (``switch.html``): enter as the participant the link named (its ids as hidden
    fields), replacing this browser's session."""
    form = await _read_form(request)
    if isinstance(form, HTMLResponse):
        return form
    return await run_in_threadpool(_switch, slug, form, request, session, settings)


async def _read_form(request: Request) -> dict[str, str] | HTMLResponse:
    """A page form's fields (the first value of each), or the error page when the body is refused (too large)."""
    try:
        raw = await request.body()
    except HTTPException as e:
        return _error(request, e)
    return {k: v[0] for k, v in parse_qs(raw.decode("utf-8", "replace")).items()}


def _switch(
    slug: str, form: dict[str, str], request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    found = _returning(slug, request, session, settings)
    if isinstance(found, HTMLResponse):
        return found
    study, current = found
    try:
        data = service.arrival(form)
    except HTTPException as e:
        return _error(request, e, study)
    if data is None:
        return _error(request, HTTPException(422, "this form does not say which participant to continue as"), study)
    p = _enter(request, session, settings, study, data, current)
    if isinstance(p, HTMLResponse):
        return p
    response = RedirectResponse(f"/study/{slug}", status.HTTP_303_SEE_OTHER)
    set_participant_cookie(response, settings, p.id, p.session_nonce)
    return response


@router.post("/study/{slug}/consent", response_model=None)
async def consent_form(
    slug: str, request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    """The consent page's form: ``answer`` = agree or decline, ``consent_version`` as shown. (Its size is bounded by
    the body limit, :mod:`server.core.middleware`, answered here as a page while the body streams in.)"""
    form = await _read_form(request)
    if isinstance(form, HTMLResponse):
        return form
    return await run_in_threadpool(_consent, slug, form, request, session, settings)


def _consent(
    slug: str, form: dict[str, str], request: Request, session: SessionDep, settings: SettingsDep
) -> HTMLResponse | RedirectResponse:
    found = _returning(slug, request, session, settings)
    if isinstance(found, HTMLResponse):
        return found
    study, p = found
    if p is None:
        return _page(request, "ask_id.html", status.HTTP_401_UNAUTHORIZED, study=study, expired=True)
    answer = form.get("answer")
    if answer not in ("agree", "decline"):
        return _error(request, HTTPException(422, "choose 'I agree' or 'I do not agree'"), study)
    try:
        check_entry_rate(request, settings)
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
    found = _returning(slug, request, session, settings)
    if isinstance(found, HTMLResponse):
        return found
    study, p = found
    if p is None or p.consent_at is None:
        return RedirectResponse(f"/study/{slug}", status.HTTP_303_SEE_OTHER)
    return _page(request, "task.html", study=study, participant=p, arm=_arm(session, p, study))
