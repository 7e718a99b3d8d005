"""What the trainer reports about a session once it has learned from it (the loop, and the env steps at which it was
asked, answered and trained on), the segment ids carried with each label, the study's loop setting, and the admin's
signed links, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.core.all_models import FeedbackSession, Run, Study
from server.core.models_base import utcnow
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


@pytest.fixture(autouse=True)
def demo(client: TestClient) -> None:
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201


def test_new_studies_run_the_pipelined_loop_unless_they_choose_the_synchronous_one(client: TestClient, app):
    r = client.post("/api/admin/studies", json=study_body(slug="sync", loop="synchronous", max_steps_ahead=1000),
                    headers=ADMIN)  # fmt: skip
    assert r.status_code == 201, r.text
    r = client.post("/api/admin/studies", json=study_body(slug="bad", loop="sideways"), headers=ADMIN)
    assert r.status_code == 422 and "loop" in r.text
    with app.state.sessionmaker() as s:
        by_slug = {st.slug: st.trainer_options for st in s.query(Study)}
    assert by_slug["demo"]["loop"] == "pipelined" and "max_steps_ahead" not in by_slug["demo"]
    assert by_slug["sync"]["loop"] == "synchronous" and by_slug["sync"]["max_steps_ahead"] == 1000
    assert "bad" not in by_slug
    enter(client, "p1")
    assert claim(client)["config"]["loop"] == "pipelined"  # the worker gets it with the trainer options


def test_trained_report_is_stored_checked_and_exported(client: TestClient, app):
    enter(client, "p1")
    run = claim(client)
    upload_session(client, run)
    h = {"Authorization": f"Bearer {run['token']}"}
    url = f"/api/trainer/runs/{run['run_id']}/sessions/0/trained"
    body = {"loop": "pipelined", "asked_step": 1000, "answered_step": 1400, "trained_step": 1410}
    # wrong asked step: 409; steps out of order: 422; an unknown loop: 422; nothing stored by any of them
    assert client.post(url, json={**body, "asked_step": 999}, headers=h).status_code == 409
    assert client.post(url, json={**body, "answered_step": 1500}, headers=h).status_code == 422
    assert client.post(url, json={**body, "loop": "eager"}, headers=h).status_code == 422
    with app.state.sessionmaker() as s:
        assert s.query(FeedbackSession).one().trained_step is None
    assert client.post(url, json=body, headers=h).status_code == 204
    assert client.post(url, json=body, headers=h).status_code == 204  # a resumed worker may report it again
    with app.state.sessionmaker() as s:
        fs = s.query(FeedbackSession).one()
        assert (fs.loop, fs.step, fs.answered_step, fs.trained_step) == ("pipelined", 1000, 1400, 1410)
    r = client.get("/api/admin/export/sessions?format=json", headers=ADMIN)
    assert r.status_code == 200, r.text
    (row,) = r.json()["rows"]
    assert (row["loop"], row["session_step"], row["answered_step"], row["trained_step"]) == (
        "pipelined",
        1000,
        1400,
        1410,
    )


def test_labels_carry_the_segments_they_are_for(client: TestClient):
    enter(client, "p1")
    run = claim(client)
    upload_session(client, run, size=2)
    q = client.get("/api/me/next").json()["query"]
    assert (
        client.post(
            "/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 500}
        ).status_code
        == 201
    )
    h = {"Authorization": f"Bearer {run['token']}"}
    got = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", headers=h).json()
    (lab,) = got["labels"]
    assert (lab["position"], lab["segment0"], lab["segment1"]) == (0, "e1:0", "e2:0")


def test_admin_makes_signed_links_that_enter(client: TestClient):
    assert client.post("/api/admin/studies", json=study_body(slug="signed", require_signed_links=True),
                       headers=ADMIN).status_code == 201  # fmt: skip
    assert client.get("/api/admin/studies/signed/links/p9").status_code == 401  # admin only
    assert client.get("/api/admin/studies/nope/links/p9", headers=ADMIN).status_code == 404
    link = client.get("/api/admin/studies/signed/links/p9", headers=ADMIN).json()
    assert link["path"].startswith("/study/signed?pid=p9&sig=")
    assert client.post("/api/studies/signed/enter", json={"pid": "p9"}).status_code == 403
    assert client.post("/api/studies/signed/enter", json={"pid": "p9", "sig": "0" * 64}).status_code == 403
    assert client.post("/api/studies/signed/enter", json={"pid": "p9", "sig": link["sig"]}).status_code == 200


def test_waiting_page_shows_the_place_in_the_queue_and_an_estimate(app):
    """More consented participants than free workers: each waiting page says where it stands in line, with an
    estimate from how many runs ended in the last hour (none: no estimate rather than a made-up one)."""
    clients = [TestClient(app) for _ in range(3)]
    for i, c in enumerate(clients):
        enter(c, f"q{i}")
    views = [c.get("/api/me/next").json() for c in clients]
    assert [v["state"] for v in views] == ["waiting"] * 3
    assert [v["progress"]["queue_place"] for v in views] == [1, 2, 3]
    assert all(v["progress"]["queue_eta_s"] is None for v in views)
    with app.state.sessionmaker() as s:  # the first run ends (as a finished run would): 1 run per hour
        first = s.query(Run).order_by(Run.id).first()
        first.status, first.finished_at = "finished", utcnow()
        s.commit()
    views = [c.get("/api/me/next").json() for c in clients[1:]]
    assert [v["progress"]["queue_place"] for v in views] == [1, 2]
    assert [v["progress"]["queue_eta_s"] for v in views] == [3600.0, 7200.0]
    claim(clients[0])  # a worker takes the next in line: it is no longer queued, the other moves up
    views = [c.get("/api/me/next").json() for c in clients[1:]]
    assert [v["progress"]["queue_place"] for v in views] == [None, 1]
    for c in clients:
        c.close()
