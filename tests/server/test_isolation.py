"""Isolation of participants, swept over every participant-facing route (enumerated from the app, so that a new route
without a case here fails the sweep). Two participants A and B of one study, each with a claimed run, a session of
two pairs and labels; B's session is fully labelled and has a behaviour clip.

For each route: without a session cookie, and with a tampered one, the answer is the anonymous one (401 for the
API) and the database is unchanged; A's cookie with B's ids (queries, clips) gets the same 404 as an id that does
not exist, changes nothing, and no answer to A carries B's external id or clips. Routes that take no ids act on A's
own things only: B's rows stay as they were. The worker side likewise: A's run token reaches nothing of B's run."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient
from itsdangerous import URLSafeSerializer, URLSafeTimedSerializer
from sqlalchemy import select

from server.core.all_models import Base, BehaviourClip, FeedbackSession, Label, Participant, QueryPair, Run, RunMetric
from server.core.routing import HotRoutes
from server.core.security import COOKIE_NAME
from tests.server.conftest import ADMIN, WORKER, fake_mp4, study_body
from tests.server.test_api import claim, enter, upload_session

PIDS = ("alice5e1f", "bob9c2d")
FRAMEWORK = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/healthz"}
NOT_PARTICIPANT = ("/api/admin/", "/admin", "/api/trainer/")
# names of request fields that refer to stored objects (queries, pairs, clips, runs, sessions, labels)
ID_NAME = re.compile(r"^(id|sha|index)$|_(id|sha|index)$|^(query|pair|clip|run|session|label)")
ARRIVAL = {"PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "pid", "sig"}
"""The ids of a study link: who the participant is (Prolific's ids), not ids of stored objects."""


def flat_routes(routes: list[Any]) -> Iterator[Any]:
    """The app's routes with included routers flattened (FastAPI >= 0.16x nests them)."""
    for r in routes:
        contexts = getattr(r, "effective_route_contexts", None)
        if contexts is not None:
            yield from contexts()
        else:
            yield r


def participant_routes(app) -> set[tuple[str, str]]:
    """(method, path) of every route a participant's browser may call: all but the admin's, the workers', and the
    framework's own (docs, schema, health)."""
    out = set()
    for r in flat_routes(app.routes):
        if isinstance(r, HotRoutes):  # answers routes listed here as well (GET next, POST label): no route of its own
            continue
        path = getattr(r, "path", "")
        if path in FRAMEWORK or path.startswith(NOT_PARTICIPANT):
            continue
        methods = getattr(r, "methods", None)
        if not methods:
            assert path == "/static", f"a mount at {path}: decide whether participants reach it, then sweep it"
            continue
        out |= {(m, path) for m in methods - {"HEAD"}}
    return out


def snapshot(app) -> dict[str, Any]:
    """Every row of every table, and the files in the clip store."""
    with app.state.sessionmaker() as s:
        rows = {
            t.name: [tuple(r) for r in s.execute(select(t).order_by(*t.primary_key.columns))]
            for t in Base.metadata.sorted_tables
        }
    rows["clip files"] = sorted(str(p) for p in app.state.settings.clip_dir.rglob("*"))
    return rows


# ---- the two participants


@dataclass
class World:
    app: Any
    settings: Any
    a: TestClient
    b: TestClient
    pid_a: int
    pid_b: int
    queries_a: list[int]
    queries_b: list[int]
    clips_a: list[str]
    clips_b: list[str]
    """B's pair clips and B's behaviour clip."""
    run_a: dict[str, Any]
    run_b: dict[str, Any]
    """The workers' claims of A's and B's runs (run_id, token)."""

    def strangers(self) -> list[tuple[str, TestClient]]:
        """Browsers without a valid participant cookie: none at all, and tampered ones."""
        real = self.a.cookies[COOKIE_NAME]
        payload, sig = real.rsplit(".", 1)
        other_key = URLSafeSerializer("not-the-secret", salt="participant").dumps({"p": self.pid_b})
        wrong_salt = URLSafeTimedSerializer(self.settings.secret_key, salt="admin").dumps({"p": self.pid_b})
        forged = {
            "B's id signed with another key": other_key,
            "B's id with A's signature": other_key.rsplit(".", 1)[0] + "." + sig,
            "A's cookie with its signature altered": payload + "." + sig[:-2] + ("AA" if sig[-2:] != "AA" else "BB"),
            "B's id signed for another purpose (salt)": wrong_salt,
            "not a cookie at all": "garbage",
            "empty": "",
        }
        return [("no cookie", TestClient(self.app))] + [
            (name, TestClient(self.app, cookies={COOKIE_NAME: value})) for name, value in forged.items()
        ]

    def snapshot(self) -> dict[str, Any]:
        return snapshot(self.app)

    def rows_of_b(self) -> dict[str, Any]:
        """Everything that belongs to B: the participant, the run, its sessions, pairs, behaviour clips, metrics,
        and B's labels."""
        with self.app.state.sessionmaker() as s:
            run = s.scalar(select(Run).where(Run.participant_id == self.pid_b))
            assert run is not None
            sessions = select(FeedbackSession.id).where(FeedbackSession.run_id == run.id)
            queries = [
                select(Participant.__table__).where(Participant.id == self.pid_b),
                select(Run.__table__).where(Run.id == run.id),
                select(FeedbackSession.__table__).where(FeedbackSession.run_id == run.id),
                select(QueryPair.__table__).where(QueryPair.run_id == run.id),
                select(BehaviourClip.__table__).where(BehaviourClip.session_id.in_(sessions)),
                select(RunMetric.__table__).where(RunMetric.run_id == run.id),
                select(Label.__table__).where(Label.participant_id == self.pid_b),
            ]
            return {str(q): [tuple(r) for r in s.execute(q)] for q in queries}

    @contextmanager
    def unchanged(self, what: str) -> Iterator[None]:
        before = self.snapshot()
        yield
        assert self.snapshot() == before, f"{what} changed the database"

    @contextmanager
    def b_unchanged(self, what: str) -> Iterator[None]:
        before = self.rows_of_b()
        yield
        assert self.rows_of_b() == before, f"{what} changed B's rows"

    def shows_nothing_of_b(self, text: str, what: str) -> None:
        assert PIDS[1] not in text, f"{what} shows B's external id"
        for sha in self.clips_b:
            assert sha not in text, f"{what} shows B's clip {sha}"


@pytest.fixture
def world(app, client, settings) -> World:
    # with control pairs (none ever due at this rate), so that an answer to an id that is no pair is looked up as a
    # control pair's (case_controls)
    body = study_body(controls={"gold_rate": 0.01, "gold_margin": 1e9})
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    r = client.post("/api/admin/studies", json=study_body(slug="other", title="Other"), headers=ADMIN)
    assert r.status_code == 201
    a, b = client, TestClient(app)
    enter(a, PIDS[0])
    enter(b, PIDS[1])
    run_a, run_b = claim(client, "wa"), claim(client, "wb")  # the oldest run first: A's
    with app.state.sessionmaker() as s:
        pid_a, pid_b = (s.get(Run, r["run_id"]).participant_id for r in (run_a, run_b))
    assert (a.get("/api/me").json()["participant_id"], b.get("/api/me").json()["participant_id"]) == (pid_a, pid_b)
    clips_a = upload_session(client, run_a, seed=0)
    clips_b = upload_session(client, run_b, seed=1)
    # B's behaviour clip, shown at the end of B's session
    sha, body = fake_mp4(999)
    hb = {"Authorization": f"Bearer {run_b['token']}"}
    assert client.put(f"/api/trainer/runs/{run_b['run_id']}/clips/{sha}", content=body, headers=hb).status_code == 204
    r = client.post(f"/api/trainer/runs/{run_b['run_id']}/sessions/0/behaviour", json={"clips": [sha]}, headers=hb)
    assert r.status_code == 204
    clips_b.append(sha)

    def queries(c: TestClient) -> list[int]:
        nxt = c.get("/api/me/next").json()
        return [nxt["query"]["query_id"], nxt["next_query"]["query_id"]]

    queries_a, queries_b = queries(a), queries(b)
    for q in queries_b:  # B answers both: B's session waits for B's decision
        assert b.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 5}).status_code == 201
    assert b.get("/api/me/next").json()["state"] == "session_end"
    r = a.post("/api/me/labels", json={"query_id": queries_a[0], "choice": "left", "response_ms": 5})
    assert r.status_code == 201
    assert not set(clips_a) & set(clips_b)
    return World(app, settings, a, b, pid_a, pid_b, queries_a, queries_b, clips_a, clips_b, run_a, run_b)


# ---- one case per route


def api_needs_a_cookie(w: World, call: Callable[[TestClient], Any], what: str) -> None:
    for name, c in w.strangers():
        with w.unchanged(f"{what} ({name})"):
            r = call(c)
        assert r.status_code in (401, 403), f"{what} ({name}): {r.status_code} {r.text[:200]}"


def case_study(w: World) -> None:
    """GET /api/studies/{slug}: public, the same for everyone."""
    with w.unchanged("GET /api/studies/demo"):
        bodies = {c.get("/api/studies/demo").text for _, c in [*w.strangers(), ("A", w.a)]}
    assert len(bodies) == 1
    w.shows_nothing_of_b(bodies.pop(), "GET /api/studies/demo")


def case_enter(w: World) -> None:
    """POST /api/studies/{slug}/enter: the participant is who the study link says (Prolific's id), whatever cookie
    the browser has; a tampered cookie is not someone else's session."""
    for i, (name, c) in enumerate(w.strangers()):
        with w.unchanged(f"enter without a participant id ({name})"):
            assert c.post("/api/studies/demo/enter", json={}).status_code == 422
        with w.b_unchanged(f"enter ({name})"):
            r = c.post("/api/studies/demo/enter", json={"pid": f"newcomer{i}"})
        assert r.status_code == 200 and r.json()["participant_id"] not in (w.pid_a, w.pid_b), name
        assert not r.json()["consented"]
    for name, c in [*w.strangers(), ("A's cookie", w.a)]:
        for ids in ({"PROLIFIC_PID": PIDS[1]}, {"PROLIFIC_PID": PIDS[1], "STUDY_ID": "s1", "SESSION_ID": "guess"}):
            with w.unchanged(f"entering as B with B's id only ({name})"):
                r = c.post("/api/studies/demo/enter", json=ids)
            assert r.status_code == 403 and "set-cookie" not in r.headers, name
            w.shows_nothing_of_b(r.text, "enter as B")
    with w.unchanged("A entering again"):
        r = w.a.post("/api/studies/demo/enter", json={"PROLIFIC_PID": PIDS[0]})
    assert r.status_code == 200 and r.json()["participant_id"] == w.pid_a
    w.shows_nothing_of_b(r.text, "enter")


def case_me(w: World) -> None:
    """GET /api/me: A's state only."""
    api_needs_a_cookie(w, lambda c: c.get("/api/me"), "GET /api/me")
    with w.unchanged("GET /api/me"):
        r = w.a.get("/api/me")
    assert r.status_code == 200 and r.json()["participant_id"] == w.pid_a and r.json()["external_id"] == PIDS[0]
    w.shows_nothing_of_b(r.text, "GET /api/me")


def case_consent(w: World) -> None:
    """POST /api/me/consent: A's consent only (A has consented: agreeing again changes nothing)."""
    body = {"agree": True, "consent_version": "1"}
    api_needs_a_cookie(w, lambda c: c.post("/api/me/consent", json=body), "POST /api/me/consent")
    with w.unchanged("A's consent again"):
        assert w.a.post("/api/me/consent", json=body).status_code == 200
        assert w.a.post("/api/me/consent", json={**body, "agree": False}).status_code == 409


def case_finish(w: World) -> None:
    """POST /api/me/finish: ends A's study and A's run, nothing of B's."""
    api_needs_a_cookie(w, lambda c: c.post("/api/me/finish", json={"reason": "stop"}), "POST /api/me/finish")
    with w.b_unchanged("A finishing"):
        r = w.a.post("/api/me/finish", json={"reason": "stop"})
    assert r.status_code == 200 and r.json()["finished"] and r.json()["participant_id"] == w.pid_a
    assert not w.b.get("/api/me").json()["finished"]
    assert w.b.get("/api/me/next").json()["state"] == "session_end"


def case_next(w: World) -> None:
    """GET /api/me/next: A's own pairs, never B's."""
    api_needs_a_cookie(w, lambda c: c.get("/api/me/next"), "GET /api/me/next")
    with w.unchanged("GET /api/me/next"):
        r = w.a.get("/api/me/next")
    nxt = r.json()
    assert r.status_code == 200 and nxt["state"] == "query" and nxt["query"]["query_id"] == w.queries_a[1]
    assert {nxt["query"]["left_clip"], nxt["query"]["right_clip"]} <= set(w.clips_a)
    w.shows_nothing_of_b(r.text, "GET /api/me/next")


def case_decision(w: World) -> None:
    """POST /api/me/decision: B's session waits for a decision, A's does not; A cannot decide B's."""
    api_needs_a_cookie(w, lambda c: c.post("/api/me/decision", json={"decision": "stop"}), "POST /api/me/decision")
    for decision in ("continue", "complete", "stop"):
        with w.unchanged(f"A's decision {decision!r}"):
            r = w.a.post("/api/me/decision", json={"decision": decision})
        assert r.status_code == 409, r.text
        w.shows_nothing_of_b(r.text, "POST /api/me/decision")
    assert w.b.get("/api/me/next").json()["state"] == "session_end"


def case_clip(w: World) -> None:
    """GET /api/clips/{sha}.mp4: B's clips (pairs and behaviour) are 404 to A, exactly like a clip that does not
    exist."""
    url = "/api/clips/{}.mp4"
    api_needs_a_cookie(w, lambda c: c.get(url.format(w.clips_b[0])), "GET a clip")
    api_needs_a_cookie(w, lambda c: c.get(url.format(w.clips_a[0])), "GET a clip")
    with w.unchanged("A fetching clips"):
        missing = w.a.get(url.format("0" * 64))
        assert missing.status_code == 404
        for sha in w.clips_b:
            r = w.a.get(url.format(sha))
            assert (r.status_code, r.text) == (missing.status_code, missing.text), f"B's clip {sha}: {r.status_code}"
        r = w.a.get(url.format(w.clips_a[0]))
        assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"  # A's own clip: the cookie works


def case_labels(w: World) -> None:
    """POST /api/me/labels: B's queries (all labelled by B) are 404 to A, exactly like a query that does not exist:
    neither 'duplicate' (the same answer as B's) nor 409 (a different one) tells A that they exist."""
    for q in (w.queries_b[0], w.queries_a[1]):
        body = {"query_id": q, "choice": "left", "response_ms": 5}
        api_needs_a_cookie(w, lambda c, body=body: c.post("/api/me/labels", json=body), "POST /api/me/labels")

    def detail(r) -> str:
        return r.json()["detail"]

    with w.unchanged("A labelling B's queries"):
        missing = w.a.post("/api/me/labels", json={"query_id": 999_999, "choice": "left", "response_ms": 5})
        assert missing.status_code == 404
        for q in w.queries_b:
            for choice in ("left", "right"):
                r = w.a.post("/api/me/labels", json={"query_id": q, "choice": choice, "response_ms": 5})
                assert r.status_code == 404, f"B's query {q}, {choice}: {r.status_code} {r.text}"
                assert detail(r).replace(str(q), "N") == detail(missing).replace("999999", "N")
    case_controls(w)  # B's control pair, answered like a pair (issue 17)


def page_of_nobody(w: World, method: str, url: str, expected: int, **kw: Any) -> None:
    """A page asked without a valid cookie, or with A's cookie for another study: the page for nobody."""
    clients = [*w.strangers(), ("A's cookie, another study", w.a)]
    for name, c in clients:
        target = url if name != "A's cookie, another study" else url.replace("/study/demo", "/study/other")
        with w.unchanged(f"{method} {target} ({name})"):
            r = c.request(method, target, follow_redirects=False, **kw)
        assert r.status_code == expected, f"{method} {target} ({name}): {r.status_code}"
        assert PIDS[0] not in r.text, f"{method} {target} ({name}) shows A's external id"
        w.shows_nothing_of_b(r.text, f"{method} {target} ({name})")


def case_home(w: World) -> None:
    """GET /: the same page for everyone."""
    with w.unchanged("GET /"):
        texts = {c.get("/").text for _, c in [*w.strangers(), ("A", w.a)]}
    assert len(texts) == 1


def case_study_page(w: World) -> None:
    """GET /study/{slug}: A's cookie shows A's page; no or a tampered cookie the page that asks for an id."""
    page_of_nobody(w, "GET", "/study/demo", 200)
    with w.unchanged("A's study page"):
        r = w.a.get("/study/demo")
    assert r.status_code == 200 and PIDS[0] in r.text
    w.shows_nothing_of_b(r.text, "A's study page")


def case_consent_form(w: World) -> None:
    """POST /study/{slug}/consent: no consent is recorded for anyone without a valid cookie of that study."""
    form = {"answer": "agree", "consent_version": "1"}
    page_of_nobody(w, "POST", "/study/demo/consent", 401, data=form)
    with w.unchanged("A's consent form again"):
        assert w.a.post("/study/demo/consent", data=form, follow_redirects=False).status_code == 303


def case_switch_form(w: World) -> None:
    """POST /study/{slug}/enter (the switch page's form): B's id alone, or with a wrong SESSION_ID, enters no one,
    whatever cookie the browser holds; A's own ids with A's cookie keep A."""
    for name, c in [*w.strangers(), ("A's cookie", w.a)]:
        for form in ({"PROLIFIC_PID": PIDS[1]}, {"PROLIFIC_PID": PIDS[1], "STUDY_ID": "s1", "SESSION_ID": "y"}):
            with w.unchanged(f"the switch form as B ({name})"):
                r = c.post("/study/demo/enter", data=form, follow_redirects=False)
            assert r.status_code == 403 and "set-cookie" not in r.headers, f"{name}: {r.status_code}"
            w.shows_nothing_of_b(r.text, f"the switch form ({name})")
    with w.unchanged("A's switch form for A"):
        r = w.a.post("/study/demo/enter", data={"PROLIFIC_PID": PIDS[0]}, follow_redirects=False)
    assert r.status_code == 303 and w.a.get("/api/me").json()["participant_id"] == w.pid_a


def case_task_page(w: World) -> None:
    """GET /study/{slug}/task: a browser that is not a consented participant of the study goes to the study page."""
    page_of_nobody(w, "GET", "/study/demo/task", 303)
    with w.unchanged("A's task page"):
        assert w.a.get("/study/demo/task").status_code == 200


def case_controls(w: World) -> None:
    """POST /api/me/labels with the id of B's control pair (issue 17: shown under an id of the pairs' space and
    answered at the labels endpoint): 404 to A, exactly like an id that does not exist, and it stays unanswered."""
    from server.core.all_models import ControlPair
    from server.core.models_base import utcnow
    from server.studies.controls import reserve_query_id

    with w.app.state.sessionmaker() as s:
        run_b = s.scalar(select(Run).where(Run.participant_id == w.pid_b))
        fs_b = s.scalar(select(FeedbackSession).where(FeedbackSession.run_id == run_b.id))
        ctl = ControlPair(
            participant_id=w.pid_b,
            run_id=run_b.id,
            session_id=fs_b.id,
            after_labels=1,
            kind="gold",
            public_id=reserve_query_id(s),
            clip0=w.clips_b[0],
            clip1=w.clips_b[1],
            swapped=False,
            expected="right",
            created_at=utcnow(),
        )
        s.add(ctl)
        s.commit()
        ctl_id = ctl.public_id
    body = {"choice": "left", "response_ms": 5}
    with w.unchanged("A answering B's control pair"):
        missing = w.a.post("/api/me/labels", json={**body, "query_id": 999999})
        r = w.a.post("/api/me/labels", json={**body, "query_id": ctl_id})
    assert missing.status_code == r.status_code == 404
    assert r.json()["detail"].replace(str(ctl_id), "N") == missing.json()["detail"].replace("999999", "N")
    with w.app.state.sessionmaker() as s:
        left = s.scalar(select(ControlPair).where(ControlPair.public_id == ctl_id))
        assert left is not None and left.answered_at is None
        s.delete(left)  # B would be shown it next: the later cases expect B's session as it was
        s.commit()


def case_comprehension(w: World) -> None:
    """POST /api/me/comprehension (issue 17): A's own answer only (this study has no check: 409, nothing changes)."""
    body = {"answer": "left"}
    api_needs_a_cookie(w, lambda c: c.post("/api/me/comprehension", json=body), "POST /api/me/comprehension")
    with w.unchanged("A answering a check the study does not have"):
        assert w.a.post("/api/me/comprehension", json=body).status_code == 409


def case_page_time(w: World) -> None:
    """POST /api/me/page-time (issue 17): A's own session's time on page; B's rows stay as they were."""
    body = {"session_index": 0, "ms": 1234}
    api_needs_a_cookie(w, lambda c: c.post("/api/me/page-time", json=body), "POST /api/me/page-time")
    with w.unchanged("A's time for a session A does not have"):
        assert w.a.post("/api/me/page-time", json={**body, "session_index": 7}).status_code == 404
    with w.b_unchanged("A's time on page"):
        assert w.a.post("/api/me/page-time", json=body).status_code == 204


SWEEP: dict[tuple[str, str], Callable[[World], None]] = {
    ("POST", "/api/me/comprehension"): case_comprehension,
    ("POST", "/api/me/page-time"): case_page_time,
    ("GET", "/api/studies/{slug}"): case_study,
    ("POST", "/api/studies/{slug}/enter"): case_enter,
    ("GET", "/api/me"): case_me,
    ("POST", "/api/me/consent"): case_consent,
    ("GET", "/api/me/next"): case_next,
    ("POST", "/api/me/decision"): case_decision,
    ("GET", "/api/clips/{sha}.mp4"): case_clip,
    ("POST", "/api/me/labels"): case_labels,
    ("GET", "/"): case_home,
    ("GET", "/study/{slug}"): case_study_page,
    ("POST", "/study/{slug}/consent"): case_consent_form,
    ("GET", "/study/{slug}/task"): case_task_page,
    ("POST", "/study/{slug}/enter"): case_switch_form,
    ("POST", "/api/me/finish"): case_finish,  # last: it ends A's study
}
TAKES_IDS = {
    ("GET", "/api/clips/{sha}.mp4"),
    ("POST", "/api/me/labels"),
    ("POST", "/api/me/page-time"),
}
"""The participant routes that take ids of stored objects; their cases try B's."""


def test_every_participant_route_has_a_case(app):
    routes = participant_routes(app)
    assert routes == set(SWEEP), (
        f"participant routes without a case here: {sorted(routes - set(SWEEP))}; "
        f"cases for routes that are gone: {sorted(set(SWEEP) - routes)}"
    )


def test_every_route_that_takes_ids_is_tried_with_someone_elses(app):
    schema = app.openapi()

    def props(node: dict) -> set[str]:
        if "$ref" in node:
            node = schema["components"]["schemas"][node["$ref"].rsplit("/", 1)[1]]
        return set(node.get("properties", {}))

    for method, path in participant_routes(app):
        op = schema["paths"].get(path, {}).get(method.lower())
        names = set(re.findall(r"{(\w+)}", path))
        if op is not None:
            names |= {p["name"] for p in op.get("parameters", [])}
            for media in op.get("requestBody", {}).get("content", {}).values():
                names |= props(media["schema"])
        ids = {n for n in names - ARRIVAL if ID_NAME.search(n.lower())}
        if ids:
            assert (method, path) in TAKES_IDS, f"{method} {path} takes {sorted(ids)}: sweep it with B's ids"


def test_participants_see_and_change_only_their_own(world):
    failures = []
    for (method, path), case in SWEEP.items():
        try:
            case(world)
        except Exception as e:
            failures.append(f"{method} {path}: {type(e).__name__}: {e}")
    assert not failures, "\n".join(failures)


def test_a_runs_token_cannot_touch_another_run(world):
    """The worker side of the same rule: every route of a run (enumerated from the app), called for B's run with A's
    run token, the worker token or no token, is refused before it reads or changes anything of B's run: 403 (the
    token does not hold that run) or 401 (no token)."""
    w = world
    prefix = "/api/trainer/runs/{run_id}/"
    routes = sorted(
        (m, r.path)
        for r in flat_routes(w.app.routes)
        if getattr(r, "path", "").startswith(prefix)
        for m in (getattr(r, "methods", None) or set()) - {"HEAD"}
    )
    assert len(routes) >= 8, routes
    sha, clip = fake_mp4(4242)
    tokens = {"A's run token": w.run_a["token"], "the worker token": WORKER["Authorization"][7:], "no token": None}
    for method, path in routes:
        url = path.format(run_id=w.run_b["run_id"], index=0, position=0, sha=sha)
        for name, token in tokens.items():
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            kw: dict[str, Any] = {"content": clip} if method == "PUT" else {"json": {}} if method == "POST" else {}
            with w.unchanged(f"{method} {url} with {name}"):
                r = w.a.request(method, url, headers=headers, **kw)
            assert r.status_code == (403 if token else 401), f"{method} {url} with {name}: {r.status_code} {r.text}"
            w.shows_nothing_of_b(r.text, f"{method} {url} with {name}")
