"""Participants who walk away: one who owes an answer (or a session's decision) for longer than the study's
``inactive_after_s`` is marked abandoned at the worker's next heartbeat, the run ends, the worker is told to stop,
and the export says so; one who owes nothing (the agent is training) is never abandoned. SQLite and PostgreSQL."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from server.core.all_models import Participant, Run
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


def beat(client: TestClient, run: dict) -> dict:
    h = {"Authorization": f"Bearer {run['token']}"}
    r = client.post(f"/api/trainer/runs/{run['run_id']}/heartbeat", json={"phase": "training", "step": 10}, headers=h)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_participant_who_walks_away_is_abandoned_and_frees_the_worker(client: TestClient, app):
    assert client.post("/api/admin/studies", json=study_body(inactive_after_s=1), headers=ADMIN).status_code == 201
    enter(client, "p1")
    run = claim(client)
    time.sleep(1.2)  # exploring and pre-training: the participant owes nothing yet
    assert beat(client, run)["stop"] is False
    upload_session(client, run, size=2)
    q = client.get("/api/me/next").json()["query"]
    r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 500})
    assert r.status_code == 201
    assert beat(client, run)["stop"] is False  # answered a moment ago
    time.sleep(1.2)  # the second pair waits for an answer that does not come
    assert beat(client, run)["stop"] is True
    with app.state.sessionmaker() as s:
        p = s.query(Participant).one()
        run_row = s.query(Run).one()
        assert (p.finish_reason, run_row.status, run_row.phase) == ("abandoned", "finished", "abandoned")
    assert client.get("/api/me/next").json()["state"] == "finished"
    export = client.get("/api/admin/export/consent?format=json", headers=ADMIN).json()["rows"]
    assert [row["finish_reason"] for row in export] == ["abandoned"]
    # the worker's last word (its final counts) is still taken; its labels are refused from now on
    h = {"Authorization": f"Bearer {run['token']}"}
    r = client.post(f"/api/trainer/runs/{run['run_id']}/finish", json={"reason": "participant ended"}, headers=h)
    assert r.status_code == 204, r.text


def test_no_abandonment_while_the_agent_trains_or_when_the_study_says_never(client: TestClient, app):
    assert client.post("/api/admin/studies", json=study_body(inactive_after_s=1), headers=ADMIN).status_code == 201
    assert client.post("/api/admin/studies", json=study_body(slug="never", inactive_after_s=0),
                       headers=ADMIN).status_code == 201  # fmt: skip
    enter(client, "p1")
    run = claim(client)
    upload_session(client, run, size=1)
    q = client.get("/api/me/next").json()["query"]
    body = {"query_id": q["query_id"], "choice": "left", "response_ms": 500, "goal_answer": "far"}
    assert client.post("/api/me/labels", json=body).status_code == 201
    assert client.post("/api/me/decision", json={"decision": "continue"}).status_code in (200, 204)
    time.sleep(1.2)  # the session is decided: the participant waits for the agent, which is not walking away
    assert beat(client, run)["stop"] is False
    other = TestClient(app)
    r = other.post("/api/studies/never/enter", json={"PROLIFIC_PID": "p2", "STUDY_ID": "s", "SESSION_ID": "x"})
    assert r.status_code == 200, r.text
    assert other.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    run2 = claim(other, "w2")
    upload_session(other, run2, size=1, seed=5)
    time.sleep(1.2)
    assert beat(other, run2)["stop"] is False  # inactive_after_s = 0: never
    other.close()
    with app.state.sessionmaker() as s:
        assert {p.finish_reason for p in s.query(Participant)} == {None}
