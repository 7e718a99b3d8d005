"""The admin area in a real browser (Debian's Chromium, headless, Playwright) against a real server over HTTP: log in
through the form, a study page, a run page with its success-rate curve, an export download, log out. Every form
post goes through the server's cross-site check as a browser sends it (Chromium posts a form of a page with
`Referrer-Policy: no-referrer` with `Origin: null`, which this test would catch)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from tests.e2e.test_browser import ADMIN, WORKER, Live, browser, live, shot  # noqa: F401 (fixtures)

pytestmark = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # the db_url fixture, SQLite only


def a_run_with_a_curve(lv: Live) -> int:
    """A participant with a run whose worker posted two evaluations and one label's worth of progress."""
    import httpx

    with httpx.Client(base_url=lv.base, timeout=15) as p:
        assert p.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "ada", "STUDY_ID": "s", "SESSION_ID": "x"})
        r = p.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
        assert r.status_code == 200, r.text
    r = lv.http.post("/api/trainer/claim", json={"worker_id": "admin-browser"}, headers=WORKER)
    assert r.status_code == 200, r.text
    rid, h = r.json()["run_id"], {"Authorization": f"Bearer {r.json()['token']}"}
    for step, success in ((500, 0.0), (1000, 0.5), (1500, 1.0)):
        body = {"step": step, "feedback_used": step // 100, "success_rate": success}
        assert lv.http.post(f"/api/trainer/runs/{rid}/metrics", json=body, headers=h).status_code == 204
    return rid


def test_a_researcher_logs_in_browses_exports_and_logs_out(live, browser):  # noqa: F811
    rid = a_run_with_a_curve(live)
    context = browser.new_context(accept_downloads=True, viewport={"width": 1200, "height": 900})
    page = context.new_page()
    posts: list[tuple[str, int]] = []
    page.on("response", lambda r: posts.append((r.url, r.status)) if r.request.method == "POST" else None)
    try:
        # an admin page without a session answers the login form
        page.goto(f"{live.base}/admin/studies/demo")
        assert page.locator("h1").inner_text() == "Researcher login"
        page.fill("#token", "test-admin")
        page.click("button[type=submit]")
        page.wait_for_url(f"{live.base}/admin/studies/demo")
        assert "cross-site request refused" not in page.content()
        assert page.locator("h1").first.inner_text().startswith("Quadruped study") or "demo" in page.content()
        assert posts and posts[0][0].endswith("/admin/login") and posts[0][1] == 303, posts
        shot(page, "admin-study")

        # the run page, its curve drawn from the worker's evaluations
        page.goto(f"{live.base}/admin/runs/{rid}")
        assert page.locator("h1").first.inner_text().startswith(f"Run {rid}")
        page.wait_for_function(
            "(() => { const i = document.querySelector('img.curve'); return i && i.complete && i.naturalWidth > 0 })()",
            timeout=15000,
        )
        shot(page, "admin-run")

        # an export, downloaded as a browser does (the cookie, not a bearer header)
        page.goto(f"{live.base}/admin/studies/demo")
        with page.expect_download() as got:
            page.click("a[href$='/consent?format=csv']")
        download = got.value
        assert download.suggested_filename.endswith(".csv")
        rows = list(csv.DictReader(io.StringIO(Path(download.path()).read_text(encoding="utf-8"))))
        assert len(rows) == 1 and "ada" in str(rows[0]), rows

        # log out: the form post clears the session; admin pages ask for the token again
        page.click("form.logout button")
        page.wait_for_url(f"{live.base}/admin/login")
        assert posts[-1][0].endswith("/admin/logout") and posts[-1][1] == 303, posts
        page.goto(f"{live.base}/admin")
        assert page.locator("h1").inner_text() == "Researcher login"
        assert not [c for c in context.cookies() if c["name"] == "prefstudy_admin"]
    finally:
        context.close()
