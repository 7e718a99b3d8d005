"""Control pairs (study setting ``controls``): gold pairs built by the server from the run's uploaded pairs and
repeated pairs (sides swapped) mixed into sessions at the set rate; never reaching the worker, never counted against
the budget or in Table 6; per-participant agreement and consistency in the exports, with a flag (never a drop).
SQLite and PostgreSQL, real HTTP semantics (TestClient)."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.core.all_models import ControlPair, Label, QueryPair
from server.main import create_app
from tests.server.conftest import ADMIN, fake_mp4, study_body
from tests.server.test_api import claim
from trainer.teachers import make_teacher


def consent(app, pid: str) -> TestClient:
    c = TestClient(app)
    r = c.post("/api/studies/demo/enter", json={"PROLIFIC_PID": pid, "STUDY_ID": "s", "SESSION_ID": f"x-{pid}"})
    assert r.status_code == 200, r.text
    assert c.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    return c


def upload(client: TestClient, run: dict, index: int, returns: list[tuple[float, float]], seed: int) -> None:
    h = {"Authorization": f"Bearer {run['token']}"}
    rid = run["run_id"]
    r = client.post(
        f"/api/trainer/runs/{rid}/sessions", json={"index": index, "step": 100 * index, "size": len(returns)}, headers=h
    )
    assert r.status_code in (200, 201), r.text
    for pos, (r0, r1) in enumerate(returns):
        shas = []
        for k in range(2):
            sha, body = fake_mp4(seed * 1000 + pos * 2 + k)
            assert client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).status_code == 204
            shas.append(sha)
        pair = {
            "position": pos,
            "segment0": f"s{index}a{pos}",
            "segment1": f"s{index}b{pos}",
            "clip0": shas[0],
            "clip1": shas[1],
            "true_return0": r0,
            "true_return1": r1,
        }
        assert client.post(f"/api/trainer/runs/{rid}/sessions/{index}/pairs", json=pair, headers=h).status_code == 204


def truth(client: TestClient, query_id: int) -> dict:
    """What the admin truth endpoint says of the pair a view showed as ``query_id`` (``control``: its kind for a
    control pair, None for a pair)."""
    r = client.get(f"/api/admin/queries/{query_id}/truth", headers=ADMIN)
    assert r.status_code == 200, r.text
    return r.json()


def answer(c: TestClient, q: dict, choice: str) -> None:
    r = c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": choice, "response_ms": 5})
    assert r.is_success, r.text


CONTROLS = {"gold_rate": 0.5, "repeat_rate": 0.25, "gold_margin": 10.0, "flag_below": 0.75, "flag_min_answers": 2}


def test_controls_are_mixed_in_at_the_rate_and_never_reach_the_worker(client, app):
    body = study_body(queries_per_session=4, feedback_budget=8, controls=CONTROLS, randomise_placement=True)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "alice")
    run = claim(client)
    # returns 0, 20, 40, ...: any two clips from different pairs' segments 0 differ by at least the margin of 10
    upload(client, run, 0, [(20.0 * i, 20.0 * i + 5.0) for i in range(4)], seed=1)
    seen: list[tuple[str, int]] = []  # (kind, position) in the order the page showed them
    pair_ids: list[int] = []
    control_ids: list[int] = []
    keys: set[str] = set()
    while True:
        nxt = c.get("/api/me/next").json()
        if nxt["state"] != "query":
            break
        q = nxt["query"]
        # a control pair's view is any pair's: the same keys, an id of the same space, the same answer endpoint
        keys = keys or set(q)  # the first view is a pair's
        assert set(q) == keys and "true_return" not in str(nxt) and "control" not in str(nxt)
        assert 0 <= q["position"] < q["session_size"] == 4  # the counter never passes the session's size
        t = truth(client, q["query_id"])
        if t["control"]:
            seen.append((t["control"], q["position"]))
            if t["control"] == "gold":  # the right answer: the side, as shown, with the higher true return
                assert abs(t["true_return_left"] - t["true_return_right"]) >= 10.0
                choice = "left" if t["true_return_left"] > t["true_return_right"] else "right"
                assert t["expected"] == choice
            else:
                choice = "left"
            body = {"query_id": q["query_id"], "choice": choice, "response_ms": 700}
            r = c.post("/api/me/labels", json=body)
            assert r.status_code == 201 and not r.json()["duplicate"], r.text
            again = c.post("/api/me/labels", json=body)
            assert again.status_code == 200 and again.json()["duplicate"]
            other = "right" if choice == "left" else "left"
            assert c.post("/api/me/labels", json={**body, "choice": other}).status_code == 409
            control_ids.append(q["query_id"])
            continue
        pair_ids.append(q["query_id"])
        seen.append(("pair", q["position"]))
        r = c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "right", "response_ms": 900})
        assert r.status_code == 201, r.text
    assert nxt["state"] == "session_end"
    # by hand: after label n of the session, gold due when floor(n / 2) exceeds the golds so far (n = 2, 4), a repeat
    # when floor(n / 4) does (n = 4); each is shown before the next pair (or the end page), at the next pair's place
    # (the last pair's after the last label)
    assert seen == [("pair", 0), ("pair", 1), ("gold", 2), ("pair", 2), ("pair", 3), ("gold", 3), ("repeat", 3)]
    # the controls' ids are of the pairs' space and no pair's: taken from its counter, so the next pair's id follows
    assert len(set(pair_ids + control_ids)) == 7 and min(control_ids) > min(pair_ids)
    with app.state.sessionmaker() as s:
        repeat = s.scalar(select(ControlPair).where(ControlPair.kind == "repeat"))
        assert repeat is not None and repeat.source_query_id == pair_ids[0]  # not one of the last three answered
    upload(client, run, 1, [(1.0, 2.0)], seed=2)
    with app.state.sessionmaker() as s:
        newest = s.scalar(select(func.max(QueryPair.id)))
    assert newest > max(control_ids)
    # the worker sees the four labels of its four pairs, nothing else
    h = {"Authorization": f"Bearer {run['token']}"}
    got = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", headers=h).json()
    assert got["complete"] and [lab["position"] for lab in got["labels"]] == [0, 1, 2, 3]
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Label)) == 4
        assert s.scalar(select(func.count()).select_from(ControlPair)) == 3
    me = c.get("/api/me/next").json()
    assert me["labels_given"] == 4  # what counts against the budget and in Table 6: labels only
    counts = client.get("/api/admin/studies/demo/export/counts", params={"format": "json"}, headers=ADMIN).json()
    (row,) = counts["rows"]
    assert row["counts"] == {"alice": 4}
    assert row["quality"]["alice"] == {
        "gold_answered": 2,
        "gold_agreement": 1.0,
        "repeat_answered": 1,
        "consistency": 1.0,  # the repeat showed an earlier 'right' with its sides swapped: 'left' is consistent
        "flagged": False,
    }


def test_a_participant_below_the_threshold_is_flagged_and_kept(client, app):
    body = study_body(queries_per_session=4, feedback_budget=8, controls={**CONTROLS, "repeat_rate": 0.0})
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    for pid, wrong in (("good", False), ("bad", True)):
        c = consent(app, pid)
        run = claim(client)
        upload(client, run, 0, [(20.0 * i, 20.0 * i + 5.0) for i in range(4)], seed=7 if wrong else 3)
        while (nxt := c.get("/api/me/next").json())["state"] == "query":
            q = nxt["query"]
            t = truth(client, q["query_id"])
            if t["control"]:
                best = "left" if t["true_return_left"] > t["true_return_right"] else "right"
                answer(c, q, {"left": "right", "right": "left"}[best] if wrong else best)
            else:
                c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
    text = client.get("/api/admin/studies/demo/export/quality", headers=ADMIN).text
    rows = {r["participant"]: r for r in csv.DictReader(io.StringIO(text))}
    assert (rows["good"]["gold_agreement"], rows["good"]["flagged"]) == ("1.0", "false")
    assert (rows["bad"]["gold_agreement"], rows["bad"]["flagged"]) == ("0.0", "true")
    assert rows["bad"]["labels"] == "4"  # flagged, never dropped
    labels = client.get("/api/admin/studies/demo/export/labels", headers=ADMIN).text
    assert sum(r["participant"] == "bad" for r in csv.DictReader(io.StringIO(labels))) == 4
    # the admin area shows both figures and the flag beside each participant
    page = client.get("/admin/studies/demo", headers=ADMIN)
    assert page.status_code == 200, page.text
    assert page.text.count("status-flagged") == 1 and "1.00 of 2" in page.text and "0.00 of 2" in page.text


def test_the_mistake_teacher_agrees_with_gold_about_nine_times_in_ten(settings):
    """A scripted participant answering through the mistake teacher (eps 0.1: each answer flipped with probability
    0.1) on 96 gold pairs (gold_rate 1: one after every label): its agreement is 1 - 0.1 = 0.9 in expectation,
    binomial sd sqrt(0.9 * 0.1 / 96) = 0.031; the range 0.78-0.98 is about -3.9 to +2.6 sd (the seed is fixed, so
    the figure is the same every run)."""
    # 192 answers at test speed: gold answers go through the labels endpoint and its rate limit like any answer
    app = create_app(settings.model_copy(update={"label_burst": 10**9}))
    with TestClient(app) as client:
        mistake_teacher_study(client, app)


def mistake_teacher_study(client: TestClient, app) -> None:
    body = study_body(queries_per_session=12, feedback_budget=96, controls={"gold_rate": 1.0, "gold_margin": 10.0})
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "scripted")
    run = claim(client)
    teacher = make_teacher("mistake", np.random.default_rng(0))
    gold = 0
    for index in range(8):
        upload(client, run, index, [(20.0 * i + index, 20.0 * i + index + 5.0) for i in range(12)], seed=index + 10)
        while (nxt := c.get("/api/me/next").json())["state"] == "query":
            q = nxt["query"]
            t = truth(client, q["query_id"])
            if t["control"]:
                ans = teacher.label(np.array([[t["true_return_left"]]]), np.array([[t["true_return_right"]]]))
                answer(c, q, "right" if float(ans.labels[0]) == 1.0 else "left")
                gold += 1
            else:
                c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
        assert c.post("/api/me/decision", json={"decision": "continue"}).status_code == 200
    assert gold == 96
    text = client.get("/api/admin/studies/demo/export/quality", headers=ADMIN).text
    (row,) = csv.DictReader(io.StringIO(text))
    assert row["gold_answered"] == "96"
    assert 0.78 <= float(row["gold_agreement"]) <= 0.98
    assert float(row["gold_agreement"]) < 1.0  # mistakes were made: the figure measures them


def test_bad_controls_are_refused(client):
    for controls, words in (
        ({"gold_rate": 1.5}, "less than or equal to 1"),
        ({"gold_margin": 0}, "greater than 0"),
        ({"flag_below": 2}, "less than or equal to 1"),
        ({"surprise": 1}, "surprise"),
    ):
        r = client.post("/api/admin/studies", json=study_body(controls=controls), headers=ADMIN)
        assert r.status_code == 422 and words in r.text, r.text


@pytest.mark.parametrize("kind", ["gold", "repeat", "tie"])
def test_no_control_is_made_without_material(client, app, kind):
    """A gold pair needs two clips whose returns differ by the margin; a repeat needs an answered left/right pair,
    not one of the last three answered, whose two segments' true returns differ (of a tie no answer is more right
    than the other)."""
    rate = {"gold_rate": 1.0} if kind == "gold" else {"repeat_rate": 1.0}
    body = study_body(
        queries_per_session=5,
        controls={**rate, "gold_margin": 1000.0},
        allowed_answers=["left", "right", "equal", "cant_tell"],
    )
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "x")
    run = claim(client)
    returns = [(2.0 + i, 2.0 + i) for i in range(5)] if kind == "tie" else [(1.0 + i, 2.0 + i) for i in range(5)]
    upload(client, run, 0, returns, seed=5)
    choices = iter(["equal", "left", "left", "left", "left"] if kind == "repeat" else ["left"] * 5)
    while (nxt := c.get("/api/me/next").json())["state"] == "query":
        q = nxt["query"]
        if truth(client, q["query_id"])["control"]:
            answer(c, q, "left")
            continue
        answer(c, q, next(choices))
    with app.state.sessionmaker() as s:
        made = [k for (k,) in s.execute(select(ControlPair.kind))]
    # gold: no two clips 1000 apart, none made; repeat: the first answer was 'equal' (not repeatable) and the last
    # three answered pairs are never repeated, so only after the fifth label is there one (the second pair); ties:
    # never
    assert made == (["repeat"] if kind == "repeat" else [])
