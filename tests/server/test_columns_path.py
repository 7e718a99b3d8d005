"""GET next's and POST label's usual answers read from columns on a plain connection
(``next_query_from_columns``, ``submit_from_columns``): each either gives exactly the answer of the full (ORM) path
or declines, and a declined request has stored nothing, so the full path answers it as it answers every request.
Both databases."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from fastapi import HTTPException
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.core.cache import studies
from server.core.notify import session_key
from server.core.security import COOKIE_NAME, ParticipantCookie, participant_session_from_cookie
from server.labels import service as labels
from server.labels.models import Label
from server.labels.schemas import LabelIn
from server.participants.models import Participant
from server.queries import service as queries
from server.queries.models import FeedbackSession, QueryPair
from server.studies.models import Study
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


@pytest.fixture(autouse=True)
def fixed_clock(monkeypatch):
    """The clips' signed URLs of both paths with one expiry."""
    monkeypatch.setattr(queries, "time", SimpleNamespace(time=lambda: 1_800_000_000.0))


def cookie_of(client: TestClient, app) -> ParticipantCookie:
    return ParticipantCookie(*participant_session_from_cookie(client.cookies[COOKIE_NAME], app.state.settings))


def study_of(app, cookie: ParticipantCookie) -> int:
    with app.state.sessionmaker() as s:
        return s.scalar(select(Participant.study_id).where(Participant.id == cookie.participant_id))


def both(app, cookie: ParticipantCookie):
    """The columns path's answer (None: declined) and the full path's (a view, or the refusal's status)."""
    fast = queries.next_query_from_columns(app.state.engine, cookie, app.state.settings)
    with app.state.sessionmaker() as s:
        try:
            full = queries.next_for_cookie(session=s, cookie=cookie, settings=app.state.settings)
        except HTTPException as e:
            full = e.status_code
    return fast, full


def test_next_from_columns_is_the_full_paths_answer_or_declines(client: TestClient, app):
    r = client.post("/api/admin/studies", json=study_body(queries_per_session=2, feedback_budget=4), headers=ADMIN)
    assert r.status_code == 201
    enter(client, "alice", consent=False)
    alice = cookie_of(client, app)
    seen = []

    def check(want_state):
        fast, full = both(app, alice)
        state = full if isinstance(full, int) else full.state
        assert state == want_state
        if fast is not None:
            assert fast == full
        seen.append((state, fast is not None))

    check(403)  # no consent
    assert both(app, ParticipantCookie(alice.participant_id, "another-nonce")) == (None, 401)
    assert both(app, ParticipantCookie(10**6, alice.nonce)) == (None, 401)
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    check("waiting")  # no worker has the run yet
    run = claim(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    r = client.post(f"/api/trainer/runs/{run['run_id']}/sessions", json={"index": 0, "step": 1, "size": 2}, headers=h)
    assert r.status_code == 201
    check("preparing")  # the session is open, no pair uploaded yet
    upload_session(client, run, size=2)
    check("query")  # both pairs
    assert both(app, ParticipantCookie(alice.participant_id, "another-nonce")) == (None, 401)  # ended session
    studies.forget(study_of(app, alice))  # not in the process's cache: declined
    fast, full = both(app, alice)
    assert fast is None and full.state == "query"
    check("query")  # read into the cache by the full path: answered again
    q = client.get("/api/me/next").json()["query"]["query_id"]
    assert client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 9}).status_code == 201
    check("query")  # the last pair, no next_query
    q = client.get("/api/me/next").json()["query"]["query_id"]
    assert client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 9}).status_code == 201
    check("session_end")
    assert client.post("/api/me/decision", json={"decision": "continue"}).status_code == 200
    check("waiting")
    answered = [state for state, fast in seen if fast]
    assert answered == ["query", "query", "query"]  # the columns path answers pairs to label, and only them


def test_next_from_columns_declines_a_study_with_controls(client: TestClient, app):
    controls = {"gold_rate": 0.5, "gold_margin": 1.0}
    body = study_body(queries_per_session=4, feedback_budget=8, controls=controls)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    enter(client, "alice")
    upload_session(client, claim(client), size=4)
    alice = cookie_of(client, app)
    for _ in range(2):  # the second time with the study in the process's cache
        fast, full = both(app, alice)
        assert fast is None and not isinstance(full, int) and full.state == "query"
    assert studies.cached(app.state.engine, study_of(app, alice)) is not None


def label_row(app, query_id: int) -> dict:
    with app.state.sessionmaker() as s:
        label = s.scalar(select(Label).where(Label.query_id == query_id))
        assert label is not None
        return {c.key: getattr(label, c.key) for c in Label.__table__.columns}


def counters(app, participant_id: int) -> tuple[int, list[tuple[int, str]]]:
    with app.state.sessionmaker() as s:
        given = s.scalar(select(Participant.labels_given).where(Participant.id == participant_id))
        sessions = [tuple(r) for r in s.execute(select(FeedbackSession.labelled, FeedbackSession.status))]
        return given, sessions


def submit_full(app, cookie: ParticipantCookie, data: LabelIn):
    with app.state.sessionmaker() as s:
        return labels.submit(session=s, participant_id=cookie.participant_id, nonce=cookie.nonce, data=data)


def test_a_label_from_columns_stores_what_the_full_path_stores(client: TestClient, app, monkeypatch):
    woken = []
    monkeypatch.setattr(labels.notifier, "wake", woken.append)
    body = study_body(queries_per_session=3, feedback_budget=3, allowed_answers=["left", "right", "equal"])
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    upload_session(client, run, size=3)
    alice = cookie_of(client, app)
    client.get("/api/me/next")  # the study in the process's cache
    with app.state.sessionmaker() as s:
        pairs = list(s.scalars(select(QueryPair.id).order_by(QueryPair.position)))
    with app.state.sessionmaker() as s:
        definition = s.get(Study, study_of(app, alice)).definition_hash  # the page's, sent back with the label
    fast_in = LabelIn(query_id=pairs[0], choice="equal", response_ms=1234, definition_hash=definition)
    ack = labels.submit_from_columns(app.state.engine, participant_id=alice.participant_id, nonce=alice.nonce,
                                     data=fast_in)  # fmt: skip
    assert ack is not None and ack.query_id == pairs[0] and ack.choice == "equal" and ack.duplicate is False
    full_ack = submit_full(app, alice, LabelIn(query_id=pairs[1], choice="equal", response_ms=1234,
                                               definition_hash=definition))  # fmt: skip
    fast_row, full_row = label_row(app, pairs[0]), label_row(app, pairs[1])
    assert fast_row["id"] == ack.label_id and full_row["id"] == full_ack.label_id
    different = {"id", "query_id", "created_at"}
    assert {k: v for k, v in fast_row.items() if k not in different} == {
        k: v for k, v in full_row.items() if k not in different
    }
    assert fast_row["participant_id"] == alice.participant_id and fast_row["response_ms"] == 1234
    assert fast_row["y"] == 0.5  # equal
    assert counters(app, alice.participant_id) == (2, [(2, "open")]) and woken == []
    # the session's last label completes it and wakes the worker's long-poll
    last = LabelIn(query_id=pairs[2], choice="left", response_ms=5)
    assert labels.submit_from_columns(app.state.engine, participant_id=alice.participant_id, nonce=alice.nonce,
                                      data=last) is not None  # fmt: skip
    assert counters(app, alice.participant_id) == (3, [(3, "labelled")])
    assert woken == [session_key(run["run_id"], 0)]
    assert label_row(app, pairs[2])["y"] == 0.0  # left on an unswapped pair: segment 0 preferred (y = 0)


def test_a_label_the_columns_path_does_not_store_is_declined_with_nothing_written(client: TestClient, app):
    body = study_body(queries_per_session=3, feedback_budget=3)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    enter(client, "alice")
    upload_session(client, claim(client), size=3)
    alice = cookie_of(client, app)
    bob_client = TestClient(app)
    enter(bob_client, "bob")
    bob_run = claim(bob_client, "w2")
    upload_session(bob_client, bob_run, size=3, seed=7)
    client.get("/api/me/next")
    with app.state.sessionmaker() as s:
        mine = list(s.scalars(select(QueryPair.id).where(QueryPair.run_id != bob_run["run_id"])))
        bobs = list(s.scalars(select(QueryPair.id).where(QueryPair.run_id == bob_run["run_id"])))

    def fast(cookie=alice, **kw):
        data = LabelIn(**{"query_id": mine[0], "choice": "left", "response_ms": 5, **kw})
        return labels.submit_from_columns(app.state.engine, participant_id=cookie.participant_id, nonce=cookie.nonce,
                                          data=data)  # fmt: skip

    assert fast() is not None  # stored
    before = counters(app, alice.participant_id), label_row(app, mine[0])
    declined = {
        "the duplicate": {},
        "another choice of a labelled pair": {"choice": "right"},
        "another participant's pair": {"query_id": bobs[0]},
        "no such pair": {"query_id": 10**6},
        "a choice the study does not allow": {"query_id": mine[1], "choice": "equal"},
        "a definition hash of no version": {"query_id": mine[1], "definition_hash": "f" * 64},
    }
    for what, kw in declined.items():
        assert fast(**kw) is None, what
    assert fast(ParticipantCookie(alice.participant_id, "revoked"), query_id=mine[1]) is None
    studies.forget(study_of(app, alice))
    assert fast(query_id=mine[1]) is None  # the study not in the process's cache
    client.get("/api/me/next")
    with app.state.sessionmaker() as s:  # the participant finished: declined (the full path answers 409)
        p = s.get(Participant, alice.participant_id)
        p.finished_at = p.created_at
        s.commit()
    assert fast(query_id=mine[1]) is None
    assert (counters(app, alice.participant_id), label_row(app, mine[0])) == before
    # a study with control pairs: its labels are the full path's (a control's answer is stored on the control)
    ctl = study_body(
        slug="ctl", queries_per_session=3, feedback_budget=3, controls={"gold_rate": 0.5, "gold_margin": 1}
    )
    assert client.post("/api/admin/studies", json=ctl, headers=ADMIN).status_code == 201
    carol_client = TestClient(app)
    r = carol_client.post("/api/studies/ctl/enter", json={"PROLIFIC_PID": "carol", "STUDY_ID": "s", "SESSION_ID": "x"})
    assert r.status_code == 200
    assert carol_client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    carol_run = claim(carol_client, "w3")
    upload_session(carol_client, carol_run, size=3, seed=11)
    q = carol_client.get("/api/me/next").json()["query"]["query_id"]
    carol = cookie_of(carol_client, app)
    assert studies.cached(app.state.engine, study_of(app, carol)) is not None
    assert fast(carol, query_id=q) is None
    with app.state.sessionmaker() as s:
        assert s.scalar(select(Label.id).where(Label.participant_id == carol.participant_id)) is None
    with app.state.sessionmaker() as s:
        assert s.scalar(select(Label.id).where(Label.query_id.in_(mine[1:] + bobs))) is None
