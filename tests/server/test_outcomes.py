"""Prolific outcomes and the comprehension check: every ending maps to one outcome and its completion code; a
failed check screens the participant out; pairs wait for the check. SQLite and PostgreSQL (TestClient)."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.core.all_models import Label, Participant, Run, Study
from server.studies.outcomes import code_for, outcome_of, redirect_url
from tests.server.conftest import ADMIN, WORKER, study_body
from tests.server.test_api import claim, upload_session

CODES = {"completed": "C1", "stopped": "C2", "screened_out": "C3", "technical": "C4"}
CHECK = {"question": "Which key means right?", "options": ["left arrow", "right arrow"], "answer": "right arrow"}
NOW = datetime(2026, 1, 1, tzinfo=UTC)


@pytest.mark.parametrize(
    ("reason", "run_status", "labels", "outcome"),
    [
        ("budget", "finished", 40, "completed"),
        ("steps", "finished", 40, "completed"),
        ("complete", "finished", 12, "completed"),
        ("stop", "finished", 3, "stopped"),
        ("abandoned", "finished", 3, "stopped"),
        ("stop", "finished", 0, None),  # no label given: no code (they return the study)
        ("declined", None, 0, "screened_out"),
        ("failed_check", "finished", 0, "screened_out"),
        ("bad config: x", "failed", 0, "technical"),
        ("cancelled", "finished", 5, "technical"),
        (None, "running", 5, None),  # still taking part
    ],
)
def test_each_ending_is_one_outcome(reason, run_status, labels, outcome):
    p = Participant(finished_at=NOW if reason else None, finish_reason=reason)
    run = Run(status=run_status) if run_status else None
    assert outcome_of(participant=p, run=run, labels_given=labels) == outcome


def test_codes_per_outcome_and_the_one_code_of_a_study_without_them():
    coded = Study(outcome_codes=CODES, completion_code="OLD", completion_url="https://x.test/done?a=1")
    assert {o: code_for(coded, o) for o in CODES} == CODES
    assert redirect_url(coded, "stopped") == "https://x.test/done?a=1&cc=C2"
    assert redirect_url(coded, None) is None  # a stop without labels
    partial = Study(outcome_codes={"stopped": "S"}, completion_code="OLD", completion_url="https://x.test/done")
    assert code_for(partial, "completed") == "OLD" and code_for(partial, "technical") is None
    assert redirect_url(partial, "technical") == "https://x.test/done"  # back, without a code
    legacy = Study(outcome_codes=None, completion_code="OLD", completion_url="https://x.test/done")
    assert [code_for(legacy, o) for o in ("completed", "stopped", "technical", None)] == ["OLD"] * 4
    assert code_for(legacy, "screened_out") is None and redirect_url(legacy, "screened_out") is None
    assert redirect_url(Study(outcome_codes=CODES, completion_url="javascript:alert(1)"), "completed") is None


def test_pairs_wait_for_the_check_and_a_wrong_answer_screens_out(client, app):
    body = study_body(comprehension=CHECK, outcome_codes=CODES, completion_url="https://app.prolific.com/done")
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    assert client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "p1"}).status_code == 200
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    # no run before the check: nothing for a worker to claim, the page waits, a label has no pair to name
    assert client.get("/api/me/next").json()["state"] == "waiting"
    assert client.post("/api/trainer/claim", json={"worker_id": "w1"}, headers=WORKER).status_code == 204
    r = client.post("/api/me/labels", json={"query_id": 1, "choice": "left", "response_ms": 5})
    assert r.status_code == 404
    r = client.post("/api/me/comprehension", json={"answer": "the space bar"})
    assert r.status_code == 422 and "not one of" in r.json()["detail"]
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Label)) == 0
        assert s.scalar(select(Participant.comprehension_passed)) is None
    r = client.post("/api/me/comprehension", json={"answer": "left arrow"})
    assert r.json() == {"passed": False, "redirect_url": "https://app.prolific.com/done?cc=C3"}
    # the first answer counts: asking again says the same, and the participant's part has ended
    assert client.post("/api/me/comprehension", json={"answer": "right arrow"}).json()["passed"] is False
    me = client.get("/api/me").json()
    assert me["finished"] and me["finish_reason"] == "failed_check" and not me["has_run"]
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Run)) == 0
    page = client.get("/study/demo")
    assert 'href="https://app.prolific.com/done?cc=C3"' in page.text and "not for you this time" in page.text


def test_the_screened_out_take_no_slot_and_are_not_counted(client, app):
    """Blocked arms with a check: a participant who fails it takes no assignment slot and no run, the next one who
    passes takes slot 0; the counts export (Table 6) has no cell for the screened out, not even one that has a run
    (made at consent before the check moved the run's creation)."""
    arms = [{"name": "pebble", "algo": "pebble"}, {"name": "adloss", "algo": "adloss"}]
    body = study_body(comprehension=CHECK, arms=arms, block_size=2)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    answers = {"f1": "left arrow", "ok1": "right arrow", "f2": "left arrow", "ok2": "right arrow"}
    for pid, answer in answers.items():
        c = TestClient(app)
        assert c.post("/api/studies/demo/enter", json={"PROLIFIC_PID": pid}).status_code == 200
        assert c.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
        assert c.post("/api/me/comprehension", json={"answer": answer}).status_code == 200
    with app.state.sessionmaker() as s:
        got = {p.external_id: (p.assignment_slot, p.arm) for p in s.scalars(select(Participant))}
        runs = {p: n for p, n in s.execute(select(Run.participant_id, func.count(Run.id)).group_by(Run.participant_id))}
        ids = {p.external_id: p.id for p in s.scalars(select(Participant))}
    assert got["f1"] == (None, None) and got["f2"] == (None, None)
    assert {got["ok1"][0], got["ok2"][0]} == {0, 1} and {got["ok1"][1], got["ok2"][1]} == {"pebble", "adloss"}
    assert runs == {ids["ok1"]: 1, ids["ok2"]: 1}

    def counted() -> set[str]:
        j = client.get("/api/admin/studies/demo/export/counts", params={"format": "json"}, headers=ADMIN).json()
        return {pid for row in j["rows"] for pid in row["counts"]}

    assert counted() == {"ok1", "ok2"}
    # a screened-out participant who has a run (consent made it, before the check did): still no cell
    with app.state.sessionmaker() as s:
        p = s.get(Participant, ids["ok2"])
        p.finished_at, p.finish_reason = NOW, "failed_check"
        s.commit()
    assert counted() == {"ok1"}


def test_a_right_answer_lets_the_participant_label(client):
    body = study_body(comprehension=CHECK)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    assert client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "p2"}).status_code == 200
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    page = client.get("/study/demo")
    assert CHECK["question"] in page.text and CHECK["answer"] in page.text  # the options, never marked as the answer
    assert '"answer"' not in page.text.split('id="study-config">')[1].split("</script>")[0]
    assert client.post("/api/me/comprehension", json={"answer": "right arrow"}).json() == {
        "passed": True,
        "redirect_url": None,
    }
    upload_session(client, claim(client), size=2)
    q = client.get("/api/me/next").json()["query"]
    r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
    assert r.status_code == 201
    assert "study-config" in client.get("/study/demo").text
    assert CHECK["question"] not in client.get("/study/demo").text  # asked once


def test_declining_sends_the_screened_out_code(client):
    body = study_body(outcome_codes=CODES, completion_url="https://app.prolific.com/done")
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    assert client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "p3"}).status_code == 200
    assert client.post("/api/me/consent", json={"agree": False, "consent_version": "1"}).status_code == 200
    page = client.get("/study/demo")
    assert 'data-page="declined"' in page.text and 'href="https://app.prolific.com/done?cc=C3"' in page.text


def test_a_study_without_a_check_answers_409(client):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    assert client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "p4"}).status_code == 200
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    r = client.post("/api/me/comprehension", json={"answer": "x"})
    assert r.status_code == 409 and "no comprehension check" in r.json()["detail"]
