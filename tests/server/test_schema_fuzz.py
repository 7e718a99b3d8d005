"""Property-based fuzzing of every operation in the OpenAPI schema (schemathesis, in-process over ASGI): whatever a
client sends, the server answers below 500. Two kinds of caller: anonymous (no credentials, or the random ones
schemathesis makes up for the bearer scheme), and authorized, where each operation gets the credentials it expects
(admin token, worker token, the run's token, the participant's cookie) so that cases reach the handlers rather than
stopping at 401. Bounded and derandomized: the same cases on every run.

Then plain regression tests for what the fuzzing found (numbers the database cannot hold, NaN, NUL characters, an
endless long poll), and the body size limits (413, nothing stored)."""

from __future__ import annotations

import hashlib

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from sqlalchemy import select

from server.core.all_models import Run
from server.core.middleware import MAX_BODY_BYTES
from server.core.params import INT_MAX
from server.core.security import COOKIE_NAME
from server.main import create_app
from tests.server.conftest import ADMIN, WORKER, fake_mp4, study_body
from tests.server.test_api import setup_one
from tests.server.test_isolation import snapshot

EXAMPLES = 15
"""Cases per operation and kind of caller."""
FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    database=None,
    deadline=None,
    phases=[Phase.explicit, Phase.generate, Phase.shrink],
    suppress_health_check=list(HealthCheck),
)
# ending the study or the run makes most other operations answer 409: fuzz them last
LAST = ("/api/me/finish", "/api/trainer/runs/{run_id}/finish")


def caller(path: str) -> str:
    """Who may call an operation."""
    if path.startswith("/api/admin/"):
        return "admin"
    if path == "/api/trainer/claim":
        return "worker"
    if path.startswith("/api/trainer/runs/{run_id}/"):
        return "run"
    if path.startswith(("/api/me", "/api/clips/")):
        return "participant"
    if path.startswith("/api/studies/") or path == "/healthz":
        return "public"
    raise AssertionError(f"{path}: no caller known for this operation; add it to caller()")


def fuzz(cases: st.SearchStrategy, headers: dict[str, str], cookies: dict[str, str]) -> None:
    @FUZZ
    @given(case=cases)
    def check(case) -> None:
        response = case.call(headers=headers, cookies=cookies)
        assert response.status_code < 500, (
            f"{case.method} {case.formatted_path} -> {response.status_code} {response.text[:300]}\n"
            f"{case.as_curl_command(headers=headers)}"
        )

    check()


@pytest.fixture
def fuzz_client(settings):
    """The app without the label rate limit (fuzzed labels reach the handler rather than a 429) and with a short
    long poll (a fuzzed ``wait`` holds a request for at most 0.2 s)."""
    app = create_app(settings.model_copy(update={"label_burst": 10**9, "long_poll_seconds": 0.2}))
    with TestClient(app) as c:
        yield c, app


@pytest.mark.parametrize("kind", ["anonymous", "authorized"])
def test_no_operation_answers_a_server_error(fuzz_client, kind):
    client, app = fuzz_client
    run, _ = setup_one(client)  # a study, a consented participant, a claimed run and a session of two pairs
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    creds = {
        "admin": ({**ADMIN}, {}),
        "worker": ({**WORKER}, {}),
        "run": ({"Authorization": f"Bearer {run['token']}"}, {}),
        "participant": ({}, {COOKIE_NAME: client.cookies[COOKIE_NAME]}),
        "public": ({}, {}),
    }
    operations = sorted((r.ok() for r in schema.get_all_operations()), key=lambda op: op.path in LAST)
    assert len(operations) >= 20
    failures = []
    for op in operations:
        who = caller(op.path)
        headers, cookies = creds[who] if kind == "authorized" else ({}, {})
        strategies = [op.as_strategy(mode) for mode in GenerationMode]
        if who == "run" and kind == "authorized":  # the run's own id too, so that cases get past the token check
            strategies += [op.as_strategy(mode, path_parameters={"run_id": run["run_id"]}) for mode in GenerationMode]
        try:
            fuzz(st.one_of(strategies), headers, cookies)
        except Exception as e:  # a 5xx, or the exception the app raised (the in-process client re-raises it)
            notes = "\n".join(getattr(e, "__notes__", []))
            failures.append(f"{op.method.upper()} {op.path}: {type(e).__name__}: {e}\n{notes}")
    assert not failures, "\n\n".join(failures)


# ---- regressions: what the fuzzing found


def on_postgres(app) -> bool:
    return app.state.settings.resolved_database_url.startswith("postgresql")


def test_numbers_the_database_cannot_hold_are_422_and_change_nothing(client, app):
    """Ids and counts above 2**31 - 1 (PostgreSQL's integer) or 2**63 - 1 (SQLite's) overflowed in the database
    driver: a 500."""
    run, _ = setup_one(client)
    rid, big = run["run_id"], INT_MAX + 1
    h = {"Authorization": f"Bearer {run['token']}"}
    sha, clip = fake_mp4(7)
    pair = {"position": 0, "segment0": "a", "segment1": "b", "clip0": sha, "clip1": sha}
    requests = [
        ("POST", f"/api/trainer/runs/{big}/heartbeat", {}, h),
        ("POST", f"/api/trainer/runs/{rid}/heartbeat", {"step": 2**63}, h),
        ("POST", f"/api/trainer/runs/{rid}/heartbeat", {"feedback_used": big}, h),
        ("POST", f"/api/trainer/runs/{rid}/metrics", {"step": big, "feedback_used": 0, "success_rate": 1.0}, h),
        ("POST", f"/api/trainer/runs/{rid}/finish", {"step": big}, h),
        ("POST", f"/api/trainer/runs/{rid}/sessions", {"index": 1, "step": 2**40, "size": 1}, h),
        ("POST", f"/api/trainer/runs/{rid}/sessions/{big}/pairs", pair, h),
        ("POST", f"/api/trainer/runs/{rid}/sessions/{big}/behaviour", {"clips": [sha]}, h),
        ("GET", f"/api/trainer/runs/{rid}/sessions/{big}/labels", None, h),
        ("GET", f"/api/trainer/runs/{big}/sessions/0/labels", None, h),
        ("POST", "/api/me/labels", {"query_id": big, "choice": "left", "response_ms": 1}, {}),
        ("POST", "/api/me/labels", {"query_id": -big, "choice": "left", "response_ms": 1}, {}),
        ("GET", f"/api/admin/queries/{big}/truth", None, ADMIN),
        ("GET", f"/api/admin/runs/{big}/success.png", None, ADMIN),
        ("GET", f"/admin/runs/{big}", None, ADMIN),
        ("POST", "/api/admin/studies", study_body(slug="big", steps=big), ADMIN),
    ]
    before = snapshot(app)
    for method, url, body, headers in requests:
        r = client.request(method, url, json=body, headers=headers)
        assert r.status_code == 422, (method, url, body, r.status_code, r.text[:200])
    assert client.put(f"/api/trainer/runs/{big}/clips/{sha}", content=clip, headers=h).status_code == 422
    assert snapshot(app) == before
    # the largest value is fine
    r = client.post(f"/api/trainer/runs/{rid}/heartbeat", json={"step": INT_MAX}, headers=h)
    assert r.status_code == 200
    assert client.get(f"/api/admin/queries/{INT_MAX}/truth", headers=ADMIN).status_code == 404


def test_long_poll_wait_must_be_a_number(client, app):
    """``?wait=nan`` made a deadline no time reaches: the request was held until the session was complete."""
    run, _ = setup_one(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    url = f"/api/trainer/runs/{run['run_id']}/sessions/0/labels"
    for wait in ("nan", "NaN", "-nan"):
        r = client.get(url, params={"wait": wait}, headers=h)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "wait"], r.text
    r = client.get(url, params={"wait": "-1"}, headers=h)  # below zero: no wait
    assert r.status_code == 200 and not r.json()["complete"]


def test_nan_and_infinity_in_a_body_are_422_and_change_nothing(client, app):
    """Python's JSON parser takes NaN and Infinity. A body that failed validation with one echoed it in the 422,
    which then could not be written as JSON: a 500. A NaN that passed went into a JSON column, which PostgreSQL
    refused (another 500)."""
    run, _ = setup_one(client)
    rid = run["run_id"]
    h = {"Authorization": f"Bearer {run['token']}", "content-type": "application/json"}
    hb, metrics = f"/api/trainer/runs/{rid}/heartbeat", f"/api/trainer/runs/{rid}/metrics"
    bodies = [
        ("/api/me/labels", b'{"query_id": NaN, "choice": "left", "response_ms": 1}'),
        ("/api/me/labels", b'{"query_id": 1, "choice": "left", "response_ms": Infinity}'),
        (hb, b'{"phase": "x", "last_success": NaN}'),
        (hb, b'{"eta_s": Infinity}'),
        (metrics, b'{"step": 1, "feedback_used": 0, "success_rate": NaN}'),
        (metrics, b'{"step": 1, "feedback_used": 0, "success_rate": 1, "values": {"a": -Infinity}}'),
    ]
    before = snapshot(app)
    for url, body in bodies:
        r = client.post(url, content=body, headers=h)
        assert r.status_code == 422, (url, body, r.status_code, r.text[:200])
        assert r.json()["detail"][0]["input"] is None  # the NaN echoed as null
    assert snapshot(app) == before


def test_nul_characters_are_never_a_server_error(client, app):
    """PostgreSQL's text columns cannot hold a NUL character: storing one, or even looking one up, failed in the
    driver (a 500). Every request body refuses one, anywhere in it, with the same 422 on both databases
    (``server.core.params.Input``), naming the field; a slug no study can have is not looked up (404); a NUL in
    another path parameter is a 422 from PostgreSQL and a 404 from SQLite. None of them changes anything."""
    run, _ = setup_one(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    metric_k_nul = {"step": 1, "feedback_used": 0, "success_rate": 0.0, "values": {"k\x00": 1}}  # in a dict key
    requests = [  # (method, url, body, headers, answer on SQLite, answer on PostgreSQL)
        ("POST", "/api/studies/demo/enter", {"pid": "nul\x00"}, {}, 422, 422),
        ("GET", "/study/demo?PROLIFIC_PID=nul%00", None, {}, 422, 422),  # the page in words
        ("GET", "/api/studies/de%00mo", None, {}, 404, 404),
        ("GET", "/study/de%00mo", None, {}, 404, 404),
        ("POST", f"/api/trainer/runs/{run['run_id']}/heartbeat", {"phase": "p\x00"}, h, 422, 422),
        ("POST", f"/api/trainer/runs/{run['run_id']}/metrics", metric_k_nul, h, 422, 422),
        ("POST", f"/api/trainer/runs/{run['run_id']}/finish", {"reason": "r\x00"}, h, 422, 422),
        ("GET", "/api/admin/studies/demo/participants/a%00/behaviour", None, ADMIN, 404, 422),
        ("GET", "/api/admin/studies/de%00mo/export/labels", None, ADMIN, 404, 422),
        ("POST", "/api/admin/studies", study_body(slug="nul", title="t\x00"), ADMIN, 422, 422),
        ("POST", "/api/admin/studies", study_body(slug="nul", allowed_answers=["left", "ri\x00"]), ADMIN, 422, 422),
    ]
    for method, url, body, headers, sqlite_code, pg_code in requests:
        before = snapshot(app)
        r = client.request(method, url, json=body, headers=headers)
        code = pg_code if on_postgres(app) else sqlite_code
        assert r.status_code == code, (url, r.status_code, r.text[:200])
        if body is not None:
            assert "must not contain a NUL character" in r.text, r.text[:200]
        if url.startswith("/study/"):
            assert r.headers["content-type"].startswith("text/html")
        if code >= 400:
            assert snapshot(app) == before, url


# ---- body size limits


def test_oversized_json_bodies_are_413_and_store_nothing(client, app):
    run, _ = setup_one(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    big = b'{"phase": "' + b"x" * MAX_BODY_BYTES + b'"}'
    posts = [
        ("/api/me/labels", {}),
        (f"/api/trainer/runs/{run['run_id']}/heartbeat", h),
        ("/api/admin/studies", ADMIN),
        ("/api/studies/demo/enter", {}),
        ("/admin/login", {}),
    ]
    before = snapshot(app)
    for url, headers in posts:
        for content in (big, iter([big[: len(big) // 2], big[len(big) // 2 :]])):  # with a Content-Length, chunked
            r = client.post(url, content=content, headers={**headers, "content-type": "application/json"})
            assert r.status_code == 413, (url, r.status_code, r.text[:200])
            assert r.json()["detail"] == f"request body larger than {MAX_BODY_BYTES} bytes"
    assert snapshot(app) == before
    # the limit itself is accepted (the request fails validation, not the limit)
    r = client.post("/api/me/labels", content=b" " * MAX_BODY_BYTES, headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_oversized_clips_are_413_and_store_nothing(client, app, settings):
    run, _ = setup_one(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    url = f"/api/trainer/runs/{run['run_id']}/clips"
    big = b"\x00\x00\x00\x18ftyp" + b"0" * settings.max_clip_bytes
    sha = hashlib.sha256(big).hexdigest()
    before = snapshot(app)
    for content in (big, iter([big[:1_000_000], big[1_000_000:]])):  # with a Content-Length, chunked
        r = client.put(f"{url}/{sha}", content=content, headers=h)
        assert r.status_code == 413, r.text[:200]
        assert r.json()["detail"] == f"clip larger than {settings.max_clip_bytes} bytes"
    assert snapshot(app) == before  # no row, no file (not even a partial one)
    # a clip of exactly the limit is stored; a JSON body of that size is not
    exact = big[: settings.max_clip_bytes]
    assert client.put(f"{url}/{hashlib.sha256(exact).hexdigest()}", content=exact, headers=h).status_code == 204
    r = client.post(f"/api/trainer/runs/{run['run_id']}/heartbeat", content=exact, headers=h)
    assert r.status_code == 413
    with app.state.sessionmaker() as s:
        assert s.scalar(select(Run.phase).where(Run.id == run["run_id"])) == "waiting for labels"
