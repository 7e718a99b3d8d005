"""The participants' two hot routes (GET /api/me/next, POST /api/me/labels) and the workers' batch upload (POST
/api/trainer/runs/R/sessions/I/pairs/batch) are answered by plain ASGI handlers (server/core/routing.py: HotRoutes),
past FastAPI's routing and request handling: they answer every request exactly as FastAPI's own handling of the same
endpoints does (status, headers, body; refusals included), FastAPI's dependency solving is not run for them, and /docs
still lists them."""

from __future__ import annotations

import threading
import time

import fastapi.routing
import pytest
from fastapi.testclient import TestClient

from server.core.db import engine_writer_locks
from server.core.security import COOKIE_NAME
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session

DECLINED = "prefstudy.hot_declined"
JSON = {"content-type": "application/json"}


def fastapi_client(app, cookies: dict[str, str]) -> TestClient:
    """A client of the same app whose requests skip the hot handlers: FastAPI routes and handles them."""

    async def declined(scope, receive, send):
        if scope["type"] == "http":
            scope[DECLINED] = True
        await app(scope, receive, send)

    c = TestClient(declined)  # no lifespan of its own: the fixture's client runs the app's
    c.cookies.update(cookies)
    return c


def answer(r) -> tuple[int, list[tuple[str, str]], bytes]:
    """A response as compared: status, headers (Server-Timing's value left out: a duration), body."""
    headers = [(k, "<ms>" if k == "server-timing" else v) for k, v in r.headers.multi_items()]
    return r.status_code, headers, r.content


def same(hot: TestClient, slow: TestClient, method: str, path: str, **kw) -> tuple[int, bytes]:
    a, b = answer(hot.request(method, path, **kw)), answer(slow.request(method, path, **kw))
    assert a == b, (method, path, kw)
    return a[0], a[2]


@pytest.fixture
def study(client: TestClient):
    assert client.post("/api/admin/studies", json=study_body(queries_per_session=3, feedback_budget=3),
                       headers=ADMIN).status_code == 201  # fmt: skip
    enter(client, "alice")
    run = claim(client)
    upload_session(client, run, size=3)
    return run


def test_get_next_answers_as_fastapi_does(client: TestClient, app, study):
    slow = fastapi_client(app, dict(client.cookies))
    code, body = same(client, slow, "GET", "/api/me/next")
    assert code == 200 and b'"state":"query"' in body and b'"left_url":"/api/clips/' in body
    anonymous, forged = TestClient(app), TestClient(app)
    forged.cookies.set(COOKIE_NAME, "not-a-signed-cookie")
    for c in (anonymous, forged):
        assert same(c, fastapi_client(app, dict(c.cookies)), "GET", "/api/me/next")[0] == 401
    bob = TestClient(app)
    enter(bob, "bob", consent=False)  # no consent yet: 403
    assert same(bob, fastapi_client(app, dict(bob.cookies)), "GET", "/api/me/next")[0] == 403
    assert same(client, slow, "HEAD", "/api/me/next")[0] == 405  # not a hot route's method: FastAPI's 405
    assert same(client, slow, "GET", "/api/me/next/", follow_redirects=False)[0] == 307  # FastAPI redirects it


def test_post_label_answers_as_fastapi_does(client: TestClient, app, study, monkeypatch):
    # the refusals below that get as far as the rate limit take tokens (both ways): a bucket they do not empty
    monkeypatch.setattr(app.state, "settings", app.state.settings.model_copy(update={"label_burst": 1000}))
    slow = fastapi_client(app, dict(client.cookies))
    q = [client.get("/api/me/next").json()["query"]["query_id"]]
    q.append(client.get("/api/me/next").json()["next_query"]["query_id"])
    ok = {"query_id": q[0], "choice": "left", "response_ms": 500}
    refused = {  # bodies FastAPI refuses (the hot handler hands them over) and labels the service refuses
        "not JSON": {"content": b"{nope", "headers": {"content-type": "application/json"}},
        "a field missing": {"json": {"query_id": q[0], "choice": "left"}},
        "an unknown field": {"json": {**ok, "extra": 1}},
        "a NUL character": {"json": {**ok, "definition_hash": "\x00"}},
        "a query id out of range": {"json": {**ok, "query_id": 2**31}},
        "not a label": {"json": [1, 2]},
        "no body": {},
        "no content type": {"content": b'{"query_id": 1, "choice": "left", "response_ms": 1}'},
        "a text content type": {"content": b"{}", "headers": {"content-type": "text/plain"}},
        "a choice the study does not allow": {"json": {**ok, "choice": "equal"}},
        "no such query": {"json": {**ok, "query_id": 999_999}},
        "cross-site": {"json": ok, "headers": {"sec-fetch-site": "cross-site"}},
        "too large": {"content": b" " * 1_000_001, "headers": {"content-type": "application/json"}},
        "nested deeper than the parser goes": {"content": b"[" * 200_000, "headers": JSON},  # a RecursionError
    }
    want = {"not JSON": 422, "a field missing": 422, "an unknown field": 422, "a NUL character": 422,
            "a query id out of range": 422, "not a label": 422, "no body": 422, "no content type": 422,
            "a text content type": 422, "a choice the study does not allow": 422, "no such query": 404,
            "cross-site": 403, "too large": 413, "nested deeper than the parser goes": 400}  # fmt: skip
    for what, kw in refused.items():
        assert same(client, slow, "POST", "/api/me/labels", **kw)[0] == want[what], what
    # without a Content-Length (chunked), refused as it grows past the limit; a generator is one request's
    chunked = [
        answer(c.post("/api/me/labels", content=iter([b" " * 600_000] * 2), headers=JSON)) for c in (client, slow)
    ]
    assert chunked[0] == chunked[1] and chunked[0][0] == 413
    assert client.get("/api/me/next").json()["labels_given"] == 0  # nothing stored by any of them

    first = client.post("/api/me/labels", json=ok)  # stored: 201
    assert first.status_code == 201 and first.json()["query_id"] == q[0] and first.json()["duplicate"] is False
    stored = slow.post("/api/me/labels", json={**ok, "query_id": q[1]})  # the same answer from FastAPI's handling
    assert stored.status_code == 201 and stored.headers.keys() == first.headers.keys()
    assert stored.headers["content-type"] == first.headers["content-type"] == "application/json"
    assert {**stored.json(), "label_id": 0, "query_id": 0, "created_at": 0} == {
        **first.json(), "label_id": 0, "query_id": 0, "created_at": 0}  # fmt: skip
    code, body = same(client, slow, "POST", "/api/me/labels", json=ok)  # the duplicate: 200, the stored label
    assert code == 200 and b'"duplicate":true' in body
    assert same(client, slow, "POST", "/api/me/labels", json={**ok, "choice": "right"})[0] == 409
    anonymous = TestClient(app)
    assert same(anonymous, fastapi_client(app, {}), "POST", "/api/me/labels", json=ok)[0] == 401
    assert client.get("/api/me/next").json()["labels_given"] == 2


def test_the_rate_limit_answers_as_fastapi_does(client: TestClient, app, study, monkeypatch):
    # one label at once, then one per 100 s: the participant's second label is a 429 (Retry-After: 100)
    monkeypatch.setattr(app.state, "settings", app.state.settings.model_copy(update={"label_burst": 1,
                        "label_rate_per_s": 0.01}))  # fmt: skip
    slow = fastapi_client(app, dict(client.cookies))
    view = client.get("/api/me/next").json()
    q0, q1 = view["query"]["query_id"], view["next_query"]["query_id"]
    assert client.post("/api/me/labels", json={"query_id": q0, "choice": "left", "response_ms": 1}).status_code == 201
    code, body = same(client, slow, "POST", "/api/me/labels", json={"query_id": q1, "choice": "left", "response_ms": 1})
    assert code == 429 and b"slow down" in body
    assert client.post("/api/me/labels", json={"query_id": q1, "choice": "left", "response_ms": 1}).headers[
        "retry-after"] == "100"  # fmt: skip
    assert client.get("/api/me/next").json()["labels_given"] == 1


def count_dependency_solving(monkeypatch) -> list[str]:
    """From now on, the path of each request FastAPI solves the dependencies of (its own handling: not a hot one)."""
    calls: list[str] = []
    real = fastapi.routing.solve_dependencies

    async def counted(*a, **kw):
        calls.append(kw["request"].url.path)
        return await real(*a, **kw)

    monkeypatch.setattr(fastapi.routing, "solve_dependencies", counted)
    return calls


def test_the_hot_routes_run_no_dependency_solving(client: TestClient, study, monkeypatch):
    calls = count_dependency_solving(monkeypatch)
    q = client.get("/api/me/next").json()["query"]["query_id"]
    ok = {"query_id": q, "choice": "left", "response_ms": 1}
    assert client.post("/api/me/labels", json=ok).status_code == 201 and calls == []
    # the answers the comparisons above take from the hot handler are its own, refusals included
    assert client.post("/api/me/labels", json=ok).status_code == 200  # the duplicate
    assert client.post("/api/me/labels", json={**ok, "choice": "right"}).status_code == 409
    assert client.post("/api/me/labels", json={**ok, "query_id": 999_999}).status_code == 404
    assert TestClient(client.app).post("/api/me/labels", json=ok).status_code == 401
    assert TestClient(client.app).get("/api/me/next").status_code == 401
    assert calls == []
    assert client.get("/api/me").status_code == 200 and calls == ["/api/me"]  # any other route: FastAPI's handling


def test_the_docs_still_list_the_hot_routes(client: TestClient):
    paths = client.get("/openapi.json").json()["paths"]
    nxt, label = paths["/api/me/next"]["get"], paths["/api/me/labels"]["post"]
    assert nxt["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/NextView")
    assert {"401", "403"} <= set(nxt["responses"])
    assert label["requestBody"]["content"]["application/json"]["schema"]["$ref"].endswith("/LabelIn")
    assert label["responses"]["201"]["content"]["application/json"]["schema"]["$ref"].endswith("/LabelAck")
    assert {"200", "401", "403", "404", "409", "422", "429"} <= set(label["responses"])
    assert client.get("/docs").status_code == 200


async def asgi_get(app, path: str, headers: list[tuple[bytes, bytes]], declined: bool) -> tuple[int, bytes]:
    """GET ``path`` through the app's ASGI interface with exactly these header lines (a client such as httpx merges
    Cookie headers into one; an HTTP/2 client or a proxy may send several)."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
             "path": path, "raw_path": path.encode(), "root_path": "", "query_string": b"", "headers": headers,
             "client": ("127.0.0.1", 50000), "server": ("testserver", 80)}  # fmt: skip
    if declined:
        scope[DECLINED] = True
    sent: list[dict] = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    await app(scope, receive, send)
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:])


def test_a_cookie_in_any_cookie_header_is_read_as_fastapi_reads_it(client: TestClient, app, study):
    """Every Cookie header line counts, a later value of the session cookie replacing an earlier one, on the hot
    route as on FastAPI's handling (Starlette's ``Request.cookies``)."""
    good = client.cookies[COOKIE_NAME].encode()
    for lines in (
        [(b"cookie", b"other=1"), (b"cookie", COOKIE_NAME.encode() + b"=" + good)],  # the session in the second
        [(b"cookie", COOKIE_NAME.encode() + b"=stale"), (b"cookie", COOKIE_NAME.encode() + b"=" + good)],
    ):
        hot, slow = (client.portal.call(asgi_get, app, "/api/me/next", lines, d) for d in (False, True))
        assert hot == slow and hot[0] == 200 and b'"state":"query"' in hot[1]
    stale_last = [(b"cookie", COOKIE_NAME.encode() + b"=" + good), (b"cookie", COOKIE_NAME.encode() + b"=stale")]
    hot, slow = (client.portal.call(asgi_get, app, "/api/me/next", stale_last, d) for d in (False, True))
    assert hot == slow and hot[0] == 401


def test_names_of_routes_still_resolve_past_the_hot_routes(app):
    """HotRoutes, the app's first route, has no name of its own: ``url_path_for`` finds the app's routes."""
    assert app.url_path_for("next_view") == "/api/me/next"
    assert app.url_path_for("submit_label") == "/api/me/labels"
    assert app.url_path_for("static", path="app.css") == "/static/app.css"


def test_the_hot_endpoints_take_only_what_their_hot_handlers_do(app):
    """A tripwire: the hot handlers do by hand what these endpoints' dependencies do (the cookie, the session, the
    settings, the label's rate limit). A dependency added to either endpoint or to its router would be skipped on
    the hot path without a word: it fails here, naming it (a prefix added where the app includes the router fails
    the docs test above: the routes' documented paths would move)."""
    from fastapi.routing import APIRoute

    from server.labels.router import router as labels
    from server.queries.router import router as queries

    def needs(path: str, method: str) -> set[str]:
        routes = [*labels.routes, *queries.routes]
        route = next(r for r in routes if isinstance(r, APIRoute) and r.path == path and method in r.methods)
        todo, names = list(route.dependant.dependencies), set()
        while todo:
            d = todo.pop()
            names.add(getattr(d.call, "__name__", type(d.call).__name__))
            todo.extend(d.dependencies)
        return names

    assert needs("/api/me/next", "GET") == {"participant_cookie", "get_session", "get_app_settings"}
    assert needs("/api/me/labels", "POST") == {"rate_limit", "participant_cookie", "get_session", "get_app_settings"}
    # the batch upload's: the run's token (HTTPBearer) and the session
    batch = "/api/trainer/runs/{run_id}/sessions/{index}/pairs/batch"
    assert needs(batch, "POST") == {"current_run", "HTTPBearer", "get_session"}


def test_the_hot_routes_say_where_their_time_went(client: TestClient, study):
    """Server-Timing: the app's time, then the trip to the thread pool's phases (server/core/routing.py:
    in_request_thread), each a duration in ms; ``cpu`` is part of ``work``."""
    nxt = client.get("/api/me/next")
    q = nxt.json()["query"]["query_id"]
    label = client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 1})
    for r in (nxt, label):
        metrics = dict(m.strip().split(";dur=") for m in r.headers["server-timing"].split(","))
        assert list(metrics) == ["app", "wait", "work", "cpu", "lock", "back"]
        ms = {k: float(v) for k, v in metrics.items()}
        assert all(v >= 0 for v in ms.values()) and ms["cpu"] <= ms["work"] + 0.01
        assert ms["lock"] == 0  # no other write: it queued for no writer lock
        assert ms["wait"] + ms["work"] + ms["back"] <= ms["app"] + 0.1
    other = client.get("/api/me").headers["server-timing"]  # any other route: the app's time only
    assert other.startswith("app;dur=") and "," not in other


def test_a_label_queued_behind_another_write_says_so_in_its_lock_phase(client: TestClient, app, study):
    """SQLite: a label whose write waits for the process's writer lock (held here by another thread's write
    transaction until the label has queued) reports that wait as its ``lock`` phase, within ``work``."""
    if app.state.engine.dialect.name != "sqlite":
        pytest.skip("the writer lock is SQLite's (PostgreSQL's label takes no lock of this process)")
    q = client.get("/api/me/next").json()["query"]["query_id"]
    writer = engine_writer_locks[app.state.engine]
    writer.acquire()  # another write in progress
    answer: dict = {}
    poster = threading.Thread(target=lambda: answer.update(r=client.post(
        "/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 1})))  # fmt: skip
    poster.start()
    deadline = time.monotonic() + 30
    while writer.waiting(False) == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert writer.waiting(False) == 1  # the label's write queued
    time.sleep(0.05)
    writer.release()
    poster.join(30)
    r = answer["r"]
    assert r.status_code == 201, r.text
    ms = {k: float(v) for k, v in (m.strip().split(";dur=") for m in r.headers["server-timing"].split(","))}
    assert 50 <= ms["lock"] <= ms["work"] + 0.01, ms  # it queued from before the 50 ms sleep until the release


# ---- the workers' batch upload


def test_a_batch_upload_answers_as_fastapi_does(client: TestClient, app):
    """POST .../pairs/batch: the hot handler (one trip to the workers' threads, the run read and written as columns)
    gives FastAPI's answer to every request, refusals included, and stores what FastAPI's handling stores."""
    from sqlalchemy import select

    from server.core.all_models import QueryPair, Run
    from tests.server.conftest import upload_clips

    assert client.post("/api/admin/studies", json=study_body(queries_per_session=6, feedback_budget=6),
                       headers=ADMIN).status_code == 201  # fmt: skip
    enter(client, "alice")
    run = claim(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    base = f"/api/trainer/runs/{rid}"
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 6}, headers=h).status_code == 201
    shas = upload_clips(client, base, h, range(12))
    slow = fastapi_client(app, {})
    url = f"{base}/sessions/0/pairs/batch"

    def pair(k: int, **kw) -> dict:
        return {"position": k, "segment0": f"e{k}:a", "segment1": f"e{k}:b", "clip0": shas[2 * k % 12],
                "clip1": shas[(2 * k + 1) % 12], "true_return0": float(k), **kw}  # fmt: skip

    ok = {"pairs": [pair(0), pair(1)]}
    refused = {
        "no token": {"json": ok, "headers": {}},
        "another scheme": {"json": ok, "headers": {"Authorization": f"Basic {run['token']}"}},
        "a wrong token": {"json": ok, "headers": {"Authorization": "Bearer nope"}},
        "not JSON": {"content": b"{nope", "headers": {**h, **JSON}},
        "no content type": {"content": b'{"pairs": []}', "headers": h},
        "no pairs": {"json": {"pairs": []}, "headers": h},
        "an unknown field": {"json": {"pairs": [pair(0, extra=1)]}, "headers": h},
        "a bad clip name": {"json": {"pairs": [pair(0, clip0="x")]}, "headers": h},
        "a position twice": {"json": {"pairs": [pair(0), pair(0)]}, "headers": h},
        "a position outside the session": {"json": {"pairs": [pair(6)]}, "headers": h},
        "a clip not uploaded": {"json": {"pairs": [pair(0, clip1="0" * 64)]}, "headers": h},
        "segments not base64": {"json": {"pairs": [pair(0, segments="!!")]}, "headers": h},
        "segments not an archive": {"json": {"pairs": [pair(0, segments="AAAA")]}, "headers": h},
    }
    want = {"no token": 401, "another scheme": 401, "a wrong token": 403, "not JSON": 422, "no content type": 422,
            "no pairs": 422, "an unknown field": 422, "a bad clip name": 422, "a position twice": 422,
            "a position outside the session": 422, "a clip not uploaded": 422, "segments not base64": 422,
            "segments not an archive": 422}  # fmt: skip
    for what, kw in refused.items():
        assert same(client, slow, "POST", url, **kw)[0] == want[what], what
    for path, code in ((f"/api/trainer/runs/{rid + 999}/sessions/0/pairs/batch", 403),  # an unknown run
                       (f"{base}/sessions/5/pairs/batch", 404),  # no such session
                       (f"/api/trainer/runs/x{rid}/sessions/0/pairs/batch", 422),  # path ids FastAPI refuses
                       (f"/api/trainer/runs/{2**31}/sessions/0/pairs/batch", 422)):  # fmt: skip
        assert same(client, slow, "POST", path, json=ok, headers=h)[0] == code, path
    with app.state.sessionmaker() as s:
        assert s.scalars(select(QueryPair)).all() == [] and s.get(Run, rid).phase != "waiting for labels"

    hot_r = client.post(url, json=ok, headers=h)
    slow_r = slow.post(url, json={"pairs": [pair(2), pair(3)]}, headers=h)
    assert (hot_r.status_code, hot_r.json()) == (200, {"created": [0, 1]})
    assert (slow_r.status_code, slow_r.json()) == (200, {"created": [2, 3]})
    assert answer(hot_r)[1] == [(k, "<ms>" if k == "server-timing" else v) for k, v in slow_r.headers.multi_items()]
    code, body = same(client, slow, "POST", url, json={"pairs": [pair(1), pair(2)]}, headers=h)  # a repeat
    assert (code, body) == (200, b'{"created":[]}')
    assert same(client, slow, "POST", url, json={"pairs": [pair(4), pair(0, segment0="other")]},
                headers=h)[0] == 409  # fmt: skip
    with app.state.sessionmaker() as s:
        stored = {p.position: p for p in s.scalars(select(QueryPair))}
        assert sorted(stored) == [0, 1, 2, 3] and s.get(Run, rid).phase == "waiting for labels"
    columns = ("session_id", "run_id", "segment0", "segment1", "clip0", "clip1", "true_return0", "true_return1",
               "swapped")  # fmt: skip
    for k in range(4):
        assert {c: getattr(stored[k], c) for c in columns} == {
            **{c: getattr(stored[0], c) for c in ("session_id", "run_id", "true_return1", "swapped")},
            "segment0": f"e{k}:a", "segment1": f"e{k}:b", "clip0": shas[2 * k], "clip1": shas[2 * k + 1],
            "true_return0": float(k)}  # fmt: skip


def test_a_batch_upload_runs_no_dependency_solving(client: TestClient, app, monkeypatch):
    assert client.post("/api/admin/studies", json=study_body(queries_per_session=2), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    rid, h = run["run_id"], {"Authorization": f"Bearer {run['token']}"}
    assert client.post(f"/api/trainer/runs/{rid}/sessions", json={"index": 0, "step": 1, "size": 2},
                       headers=h).status_code == 201  # fmt: skip
    from tests.server.conftest import upload_clips

    shas = upload_clips(client, f"/api/trainer/runs/{rid}", h, (1, 2))
    calls = count_dependency_solving(monkeypatch)
    body = {"pairs": [{"position": 0, "segment0": "a", "segment1": "b", "clip0": shas[0], "clip1": shas[1]}]}
    r = client.post(f"/api/trainer/runs/{rid}/sessions/0/pairs/batch", json=body, headers=h)
    assert r.status_code == 200 and calls == []
    metrics = [m.split(";")[0].strip() for m in r.headers["server-timing"].split(",")]
    assert metrics == ["app", "wait", "work", "cpu", "lock", "back"]  # timed as the participants' hot routes are
    assert client.post(f"/api/trainer/runs/{rid}/sessions/0/pairs", json=body["pairs"][0], headers=h).status_code == 204
    assert calls == [f"/api/trainer/runs/{rid}/sessions/0/pairs"]  # the one-pair route: FastAPI's handling
