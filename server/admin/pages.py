"""The admin area's HTML pages (templates in web/templates/admin/): studies, participants with consent status, runs
with live status, a run's success-rate curve, and the exports. Every page needs the admin token (bearer) or the
admin cookie from the login form; without it the page answers 401 (nothing offered) or 403 (wrong token, bad
cookie) with the login form as its body."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any
from urllib.parse import parse_qs

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse

from server.admin import exports, service
from server.admin.auth import ADMIN_COOKIE, clear_admin_cookie, cookie_is_valid, set_admin_cookie, token_matches
from server.core.deps import AdminBrowserDep, SessionDep, SettingsDep
from server.core.params import PathId
from server.core.routing import OneHopRoute
from server.core.templates import STATIC_DIR, templates

REFRESH_S = 10
"""Seconds between reloads of the pages with live run status."""
PAGE_HEADERS = {
    "Cache-Control": "no-store",
    "X-Frame-Options": "DENY",
    # not no-referrer: with it Chromium posts the login and logout forms with `Origin: null`; same-origin still sends
    # no referrer to other sites
    "Referrer-Policy": "same-origin",
    "X-Content-Type-Options": "nosniff",
}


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


class AdminPageRoute(OneHopRoute):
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
    return FileResponse(STATIC_DIR / "admin.css", media_type="text/css", headers={"Cache-Control": "max-age=300"})


# ---- pages


@router.get("/admin", response_class=HTMLResponse)
def studies_page(request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    rows = service.studies_overview(session=session)
    return render(request, "studies.html", {"rows": rows, "kinds": exports.KINDS})


@router.get("/admin/runs", response_class=HTMLResponse)
def runs_page(request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    runs = service.runs_overview(session=session)
    return render(request, "runs.html", {"runs": runs, "refresh": REFRESH_S})


@router.get("/admin/studies/{slug}", response_class=HTMLResponse)
def study_page(slug: str, request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    study = service.get_study(session=session, slug=slug)
    context = {
        "study": study,
        **service.study_detail(session=session, study=study),
        "std_convention": exports.STD_CONVENTION,
        "kinds": exports.KINDS,
        "refresh": REFRESH_S,
    }
    return render(request, "study.html", context)


@router.get("/admin/runs/{run_id}", response_class=HTMLResponse)
def run_page(run_id: PathId, request: Request, session: SessionDep, _: AdminBrowserDep) -> HTMLResponse:
    context = {**service.run_detail(session=session, run_id=run_id), "refresh": REFRESH_S}
    return render(request, "run.html", context)
