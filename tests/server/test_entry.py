"""Who may enter a study as whom (issue 20), over real HTTP on SQLite and PostgreSQL: re-entry without the cookie
needs Prolific's SESSION_ID and STUDY_ID of the first entry or a signed link; a link for someone else asks before it
swaps the browser's participant; entries and consents are rate-limited per client and capped by the study's
pending runs; an admin cancels runs (the worker is told to stop) and ends a participant's sessions; cookies expire
server-side. Every refusal changes nothing."""

from __future__ import annotations

import time
from unittest import mock

import pytest
from fastapi.testclient import TestClient
from itsdangerous import URLSafeSerializer, URLSafeTimedSerializer

from server.core.security import COOKIE_NAME, link_signature
from server.main import create_app
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim
from tests.server.test_isolation import snapshot

PROLIFIC = {"PROLIFIC_PID": "alice", "STUDY_ID": "st-1", "SESSION_ID": "se-a"}


def make_study(client: TestClient, **kw) -> None:
    assert client.post("/api/admin/studies", json=study_body(**kw), headers=ADMIN).status_code == 201


def participant_id(client: TestClient) -> int:
    r = client.get("/api/me")
    assert r.status_code == 200, r.text
    return r.json()["participant_id"]


def consent(client: TestClient):
    return client.post("/api/me/consent", json={"agree": True, "consent_version": "1"})


# ---- 1. taking over another participant by their id


def test_prolific_reentry_needs_the_session_and_study_of_the_first_entry(client, app):
    make_study(client)
    assert client.post("/api/studies/demo/enter", json=PROLIFIC).status_code == 200 and consent(client).is_success
    alice = participant_id(client)
    before = snapshot(app)
    attempts = [
        {"PROLIFIC_PID": "alice"},
        {"PROLIFIC_PID": "alice", "STUDY_ID": "st-1"},
        {**PROLIFIC, "SESSION_ID": "se-guess"},
        {**PROLIFIC, "STUDY_ID": "st-other"},
    ]
    for ids in attempts:
        other = TestClient(app)
        r = other.post("/api/studies/demo/enter", json=ids)
        assert r.status_code == 403 and "set-cookie" not in r.headers, (ids, r.text)
        page = other.get("/study/demo", params=ids)
        assert page.status_code == 403 and page.headers["content-type"].startswith("text/html")
        assert "This link cannot be used" in page.text and "already entered this study" in page.text
        assert COOKIE_NAME not in other.cookies
    assert snapshot(app) == before  # nothing changed, and the real participant goes on
    assert participant_id(client) == alice and client.get("/api/me/next").status_code == 200
    # the same three ids as at first entry: the participant comes back in a new browser
    back = TestClient(app)
    assert back.get("/study/demo", params=PROLIFIC).status_code == 200 and participant_id(back) == alice


def test_pid_links_are_signed_and_reentry_needs_the_signature(client, app, settings):
    make_study(client, slug="signed", require_signed_links=True)
    make_study(client, slug="open", title="Open")  # require_signed_links=False
    before = snapshot(app)
    stranger = TestClient(app)
    wrong_study = link_signature(settings, "open", "bob")
    for params in ({"pid": "bob"}, {"pid": "bob", "sig": "0" * 32}, {"pid": "bob", "sig": wrong_study}):
        r = stranger.get("/study/signed", params=params)
        assert r.status_code == 403 and "not valid" in r.text and COOKIE_NAME not in stranger.cookies
        assert stranger.post("/api/studies/signed/enter", json=params).status_code == 403
    assert "Participant ID</label>" not in stranger.get("/study/signed").text  # no form to type an unsigned id
    assert snapshot(app) == before
    signed = {"pid": "bob", "sig": link_signature(settings, "signed", "bob")}
    bob = TestClient(app)
    assert bob.get("/study/signed", params=signed).status_code == 200
    bob_id = participant_id(bob)
    again = TestClient(app)
    assert again.get("/study/signed", params=signed).status_code == 200 and participant_id(again) == bob_id
    # an open study lets a newcomer in with a plain pid, but not someone else back in with it
    assert TestClient(app).post("/api/studies/open/enter", json={"pid": "carol"}).status_code == 200
    before = snapshot(app)
    r = TestClient(app).get("/study/open", params={"pid": "carol"})
    assert r.status_code == 403 and "already taking part" in r.text
    assert snapshot(app) == before


def test_study_link_command_prints_a_link_that_enters(client, app, settings, monkeypatch, capsys):
    from server.cli import main
    from server.core.settings import get_settings

    make_study(client, require_signed_links=True)
    monkeypatch.setenv("PREFSTUDY_SECRET_KEY", settings.secret_key)
    get_settings.cache_clear()
    try:
        assert main(["study", "link", "--study", "demo", "--pid", "p 17", "--base", "http://testserver/"]) == 0
    finally:
        get_settings.cache_clear()
    url = capsys.readouterr().out.strip()
    assert url.startswith("http://testserver/study/demo?pid=p+17&sig=")
    visitor = TestClient(app)
    assert visitor.get(url).status_code == 200 and visitor.get("/api/me").json()["external_id"] == "p 17"


# ---- 2. a GET that swaps identities


def test_a_link_for_someone_else_asks_before_it_swaps_the_browser(client, app):
    make_study(client)
    assert client.get("/study/demo", params={"pid": "victim"}).status_code == 200 and consent(client).is_success
    victim, cookie = participant_id(client), client.cookies[COOKIE_NAME]
    before = snapshot(app)
    r = client.get("/study/demo", params={"pid": "attacker"})
    assert r.status_code == 200 and "already taking part" in r.text and 'action="/study/demo/enter"' in r.text
    assert "set-cookie" not in r.headers and client.cookies[COOKIE_NAME] == cookie
    assert snapshot(app) == before and participant_id(client) == victim
    # the explicit confirmation (a POST from that page) switches
    r = client.post("/study/demo/enter", data={"pid": "newcomer"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/study/demo"
    assert client.get("/api/me").json()["external_id"] == "newcomer"
    # a cross-site post of that form is refused
    client.cookies.clear()  # one cookie jar entry: httpx2 (starlette's test client with it) keeps both otherwise
    client.cookies.set(COOKIE_NAME, cookie)
    r = client.post("/study/demo/enter", data={"pid": "other"}, headers={"Origin": "https://evil.example"})
    assert r.status_code == 403 and participant_id(client) == victim


# ---- 3. unlimited self-enrolment


@pytest.fixture
def strict_app(settings):
    return create_app(settings.model_copy(update={"entry_burst": 3, "entry_rate_per_min": 0.1}))


def test_entries_and_consents_are_rate_limited_per_client(strict_app):
    app = strict_app
    with TestClient(app) as admin:
        make_study(admin)
        script = TestClient(app, client=("203.0.113.9", 4000))
        codes = [script.post("/api/studies/demo/enter", json={"pid": f"junk{i}"}).status_code for i in range(3)]
        assert codes == [200, 200, 200]
        before = snapshot(app)
        r = script.post("/api/studies/demo/enter", json={"pid": "junk3"})
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert consent(script).status_code == 429
        page = TestClient(app, client=("203.0.113.9", 4001)).get("/study/demo", params={"pid": "junk4"})
        assert page.status_code == 429 and "Too many requests" in page.text
        assert snapshot(app) == before
        # another client is not held up
        person = TestClient(app, client=("198.51.100.7", 4000))
        assert person.get("/study/demo", params={"pid": "real"}).status_code == 200 and consent(person).is_success


def test_consent_waits_while_the_study_has_max_pending_runs(client, app):
    make_study(client, max_pending_runs=1)
    first, second = TestClient(app), TestClient(app)
    for c, pid in ((first, "p1"), (second, "p2")):
        assert c.post("/api/studies/demo/enter", json={"pid": pid}).status_code == 200
    assert consent(first).status_code == 200
    before = snapshot(app)
    r = consent(second)
    assert r.status_code == 503 and "full" in r.json()["detail"] and r.headers["retry-after"]
    page = second.post("/study/demo/consent", data={"answer": "agree", "consent_version": "1"})
    assert page.status_code == 503 and "Please come back later" in page.text
    assert snapshot(app) == before and not second.get("/api/me").json()["consented"]
    claim(client)  # a worker takes the first run: the second participant may start
    assert consent(second).status_code == 200 and second.get("/api/me").json()["has_run"]


def test_admin_cancels_a_run_and_its_worker_is_told_to_stop(client, app):
    make_study(client)
    assert client.post("/api/studies/demo/enter", json=PROLIFIC).status_code == 200 and consent(client).is_success
    run = claim(client)
    url, h = f"/api/trainer/runs/{run['run_id']}/heartbeat", {"Authorization": f"Bearer {run['token']}"}
    assert client.post(url, json={"phase": "training"}, headers=h).json()["stop"] is False
    page = client.get(f"/admin/runs/{run['run_id']}", headers=ADMIN)
    assert 'id="cancel-run"' in page.text and f'action="/admin/runs/{run["run_id"]}/cancel"' in page.text
    assert client.post(f"/api/admin/runs/{run['run_id']}/cancel").status_code == 401
    before = snapshot(app)
    assert client.post(f"/admin/runs/{run['run_id']}/cancel", follow_redirects=False).status_code == 401
    assert snapshot(app) == before
    r = client.post(f"/admin/runs/{run['run_id']}/cancel", headers=ADMIN, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/admin/runs/{run['run_id']}"
    beat = client.post(url, json={"phase": "training"}, headers=h).json()
    assert beat["stop"] is True and beat["status"] == "finished"
    assert client.get("/api/me/next").json()["state"] == "finished"
    assert "ended your part" in client.get("/study/demo").text
    assert 'id="cancel-run"' not in client.get(f"/admin/runs/{run['run_id']}", headers=ADMIN).text
    assert client.post("/api/admin/runs/999999/cancel", headers=ADMIN).status_code == 404
    assert client.post(f"/api/admin/runs/{run['run_id']}/cancel", headers=ADMIN).status_code == 204  # idempotent


# ---- 4. participant cookies: timed and revocable


def test_participant_cookies_expire_server_side_and_can_be_revoked(client, app, settings):
    make_study(client)
    assert client.post("/api/studies/demo/enter", json=PROLIFIC).status_code == 200
    me = participant_id(client)
    with app.state.sessionmaker() as s:
        from server.participants.models import Participant

        nonce = s.get(Participant, me).session_nonce

    issued = time.time() - 2 * 3600
    with mock.patch("time.time", return_value=issued):  # a cookie issued 2 h ago
        old = URLSafeTimedSerializer(settings.secret_key, salt="participant").dumps({"p": me, "n": nonce})
    untimed = URLSafeSerializer(settings.secret_key, salt="participant").dumps({"p": me})  # today's cookie
    assert TestClient(app, cookies={COOKIE_NAME: old}).get("/api/me").status_code == 200  # 2 h < 30 days
    assert TestClient(app, cookies={COOKIE_NAME: untimed}).get("/api/me").status_code == 401
    short = create_app(settings.model_copy(update={"participant_session_seconds": 3600}))
    r = TestClient(short, cookies={COOKIE_NAME: old}).get("/api/me")
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    r = TestClient(short).post("/api/studies/demo/enter", json={"pid": "x"})
    assert "max-age=3600" in r.headers["set-cookie"].lower()
    # revoked: the cookie stops working; entering again with the first entry's ids gives a new one
    assert client.post(f"/api/admin/participants/{me}/revoke").status_code == 401
    assert client.post(f"/api/admin/participants/{me}/revoke", headers=ADMIN).status_code == 204
    assert client.post("/api/admin/participants/999999/revoke", headers=ADMIN).status_code == 404
    r = client.get("/api/me")
    assert r.status_code == 401 and "ended" in r.json()["detail"]
    assert TestClient(app, cookies={COOKIE_NAME: old}).get("/api/me").status_code == 401
    assert client.get("/study/demo").status_code == 200 and "Who are you?" in client.get("/study/demo").text
    assert client.post("/api/studies/demo/enter", json=PROLIFIC).status_code == 200 and participant_id(client) == me
