"""The one Jinja2 environment, over web/templates: the participant pages and the admin area render with it. Its
filters (``simple_text`` for a study's texts, ``utc``, ``number``) and the ``static_v`` cache-buster are set here."""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path

import jinja2
from fastapi import Request
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates
from markupsafe import Markup, escape

WEB_DIR = Path(__file__).resolve().parents[2] / "web"
TEMPLATE_DIR = WEB_DIR / "templates"
STATIC_DIR = WEB_DIR / "static"
BOLD_RE = re.compile(r"\*\*(.+?)\*\*")
BULLET_RE = re.compile(r"^\s*[-*]\s+")
NO_STORE = {"Cache-Control": "no-store"}


def _inline(line: str) -> str:
    return BOLD_RE.sub(r"<strong>\1</strong>", str(escape(line)))


def simple_text(text: str | None) -> Markup:
    """A study's consent or task text as safe HTML: everything escaped, then blank lines make paragraphs, lines
    starting with '- ' make a list, '**bold**' is bold and single line breaks stay."""
    out = []
    for block in re.split(r"\n\s*\n", (text or "").replace("\r\n", "\n").strip()):
        lines = [ln.rstrip() for ln in block.split("\n") if ln.strip()]
        i = 0
        while i < len(lines):  # runs of bullet lines become a list, runs of other lines a paragraph
            bullet = bool(BULLET_RE.match(lines[i]))
            j = i
            while j < len(lines) and bool(BULLET_RE.match(lines[j])) == bullet:
                j += 1
            run = lines[i:j]
            if bullet:
                out.append("<ul>" + "".join(f"<li>{_inline(BULLET_RE.sub('', ln))}</li>" for ln in run) + "</ul>")
            else:
                out.append("<p>" + "<br>\n".join(_inline(ln.strip()) for ln in run) + "</p>")
            i = j
    return Markup("\n".join(out))


def utc(value: datetime | None) -> str:
    """A timestamp in UTC with its zone, to the second."""
    return "" if value is None else value.isoformat(timespec="seconds")


def number(value: float | None, digits: int = 2) -> str:
    return "" if value is None else f"{value:.{digits}f}"


env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATE_DIR), autoescape=True)
env.filters.update(simple_text=simple_text, utc=utc, number=number)
# cache-busting for /static: changes whenever a static file changes
env.globals["static_v"] = format(int(max((f.stat().st_mtime for f in STATIC_DIR.iterdir()), default=0)), "x")
templates = Jinja2Templates(env=env)


def error_page(request: Request, code: int, message: str, study: object | None = None) -> HTMLResponse:
    """A participant-facing error, in words (never JSON or a blank page): ``message`` as a sentence, never cached."""
    msg = message or "unknown problem"
    msg = msg[:1].upper() + msg[1:] + ("" if msg.endswith((".", "!", "?")) else ".")
    context = {"study": study, "code": code, "message": msg}
    return templates.TemplateResponse(request, "error.html", context, status_code=code, headers=NO_STORE)
