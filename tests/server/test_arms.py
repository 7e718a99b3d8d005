"""Study conditions (arms): blocked randomisation at consent (balanced, seeded, recorded, the same after a restart),
per-arm caps, within-subject orders counterbalanced across participants with a second run after the first; and
left/right placement randomised per pair, mapped back to what was meant before a worker reads the label. SQLite and
PostgreSQL, real HTTP semantics (TestClient)."""

from __future__ import annotations

import csv
import io
import json
from collections import Counter

from fastapi.testclient import TestClient
from sqlalchemy import select

from server.core.all_models import Participant, Run
from server.main import create_app
from tests.server.conftest import ADMIN, WORKER, study_body
from tests.server.test_api import claim, upload_session

TWO_ARMS = [
    {"name": "pebble", "algo": "pebble"},
    {"name": "adloss", "algo": "adloss", "trainer_options": {"lambda_ad": 0.5}},
]


def consent(app, pid: str, slug: str = "demo") -> TestClient:
    c = TestClient(app)
    r = c.post(f"/api/studies/{slug}/enter", json={"PROLIFIC_PID": pid, "STUDY_ID": "s", "SESSION_ID": f"x-{pid}"})
    assert r.status_code == 200, r.text
    r = c.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
    assert r.status_code == 200, r.text
    return c


def assignments(app, slug: str = "demo") -> dict[str, tuple[int | None, str | None, list[str] | None]]:
    with app.state.sessionmaker() as s:
        from server.core.all_models import Study

        study = s.scalar(select(Study).where(Study.slug == slug))
        return {
            p.external_id: (p.assignment_slot, p.arm, p.arm_order)
            for p in s.scalars(select(Participant).where(Participant.study_id == study.id))
        }


def test_blocked_assignment_is_balanced_seeded_and_survives_a_restart(settings):
    app = create_app(settings)
    with TestClient(app) as admin:
        body = study_body(arms=TWO_ARMS, assignment_seed=7, block_size=4)
        assert admin.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
        for i in range(20):
            consent(app, f"p{i:02d}")
    first = assignments(app)
    # a new server process on the same database (the assignment lives in the database, not in memory)
    app2 = create_app(settings)
    with TestClient(app2):
        for i in range(20, 40):
            consent(app2, f"p{i:02d}")
        consent(app2, "p03")  # a returning participant keeps their slot and arm
    after = assignments(app2)
    assert {k: after[k] for k in first} == first
    arms = Counter(arm for _, arm, _ in after.values())
    assert arms == {"pebble": 20, "adloss": 20}
    slots = sorted(slot for slot, _, _ in after.values())
    assert slots == list(range(40))  # every slot once, in consent order
    by_slot = {slot: arm for slot, arm, _ in after.values()}
    for b in range(10):  # each block of 4 holds each arm twice
        assert Counter(by_slot[b * 4 + k] for k in range(4)) == {"pebble": 2, "adloss": 2}
    assert len({tuple(by_slot[b * 4 + k] for k in range(4)) for b in range(10)}) > 1  # blocks are shuffled
    # the arm is on the run, and the run's config trains the arm's algo with the arm's options
    with app2.state.sessionmaker() as s:
        runs = {r.participant_id: r for r in s.scalars(select(Run))}
        parts = {p.id: p for p in s.scalars(select(Participant))}
        assert all(r.arm == parts[pid].arm and r.sequence == 0 for pid, r in runs.items())
    with TestClient(app2) as w:
        page = w.get("/admin/studies/demo", headers=ADMIN).text  # the admin area shows the design and each arm
        assert (
            "blocked randomisation" in page
            and "<code>pebble</code>" in page
            and page.count("<td>adloss</td>") == 20 + 1
        )  # 20 participants' arms, and the counts table's adloss row
        got = w.post("/api/trainer/claim", json={"worker_id": "w"}, headers=WORKER).json()
        arm = parts[runs_by_id(app2)[got["run_id"]]].arm
        assert got["config"]["algo"] == arm
        assert ("lambda_ad" in got["config"]) == (arm == "adloss")


def runs_by_id(app) -> dict[int, int]:
    with app.state.sessionmaker() as s:
        return {r.id: r.participant_id for r in s.scalars(select(Run))}


def test_the_same_seed_gives_the_same_sequence_and_another_seed_another(client, app):
    for slug, seed in (("a", 3), ("b", 3), ("c", 4)):
        body = study_body(slug=slug, arms=TWO_ARMS, assignment_seed=seed)
        assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
        for i in range(12):
            consent(app, f"x{i}", slug)
    seq = {slug: [arm for _, arm, _ in sorted(assignments(app, slug).values(), key=lambda t: t[0])] for slug in "abc"}
    assert seq["a"] == seq["b"] and seq["a"] != seq["c"]
    assert all(Counter(s[i : i + 4]) == {"pebble": 2, "adloss": 2} for s in seq.values() for i in (0, 4, 8))


def test_an_arm_at_its_cap_is_skipped_and_consent_is_refused_when_all_are_full(client, app):
    arms = [{"name": "pebble", "algo": "pebble", "cap": 2}, {"name": "adloss", "algo": "adloss", "cap": 3}]
    assert client.post("/api/admin/studies", json=study_body(arms=arms), headers=ADMIN).status_code == 201
    for i in range(5):
        consent(app, f"c{i}")
    assert Counter(arm for _, arm, _ in assignments(app).values()) == {"pebble": 2, "adloss": 3}
    c = TestClient(app)
    assert c.post("/api/studies/demo/enter", json={"pid": "late"}).status_code == 200
    r = c.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
    assert r.status_code == 409 and "full" in r.json()["detail"]
    late = assignments(app)["late"]
    assert late == (None, None, None)  # nothing recorded for the refused consent
    assert not c.get("/api/me").json()["has_run"]


def test_within_subject_orders_are_counterbalanced_and_the_second_arm_follows_the_first(client, app):
    body = study_body(arms=TWO_ARMS, assignment="within", assignment_seed=1)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    clients = {f"w{i}": consent(app, f"w{i}") for i in range(8)}
    got = assignments(app)
    orders = Counter(tuple(order) for _, _, order in got.values())
    assert orders == {("pebble", "adloss"): 4, ("adloss", "pebble"): 4}
    assert all(arm == order[0] for _, arm, order in got.values())

    # one participant through both arms: the first run's budget is spent -> their second arm's run is created
    run = claim(client)
    pid = runs_by_id(app)[run["run_id"]]
    with app.state.sessionmaker() as s:
        p = s.get(Participant, pid)
        order, ext = list(p.arm_order), p.external_id
    assert run["config"]["algo"] == order[0]
    h = {"Authorization": f"Bearer {run['token']}"}
    r = client.post(f"/api/trainer/runs/{run['run_id']}/finish", json={"reason": "budget"}, headers=h)
    assert r.status_code in (200, 204), r.text
    me = clients[ext].get("/api/me").json()
    assert not me["finished"] and clients[ext].get("/api/me/next").json()["state"] == "waiting"
    with app.state.sessionmaker() as s:
        mine = list(s.scalars(select(Run).where(Run.participant_id == pid).order_by(Run.sequence)))
        assert [(r.arm, r.sequence, r.status) for r in mine] == [
            (order[0], 0, "finished"),
            (order[1], 1, "pending"),
        ]
    # the other seven are claimed first (older runs); then the second arm's run, with the other algo
    seen = [claim(client, f"w{k}") for k in range(7)]
    second = claim(client, "w-last")
    assert second["run_id"] == mine[1].id and second["config"]["algo"] == order[1]
    assert all(runs_by_id(app)[c["run_id"]] != pid for c in seen)
    h2 = {"Authorization": f"Bearer {second['token']}"}
    upload_session(client, second, size=2, seed=9)
    nxt = clients[ext].get("/api/me/next").json()
    assert nxt["state"] == "query"  # the participant labels the second arm's pairs
    r = client.post(f"/api/trainer/runs/{second['run_id']}/finish", json={"reason": "budget"}, headers=h2)
    assert r.status_code in (200, 204)
    me = clients[ext].get("/api/me").json()
    assert me["finished"] and me["finish_reason"] == "budget"


def test_stop_ends_every_arm_of_a_within_subject_participant(client, app):
    body = study_body(arms=TWO_ARMS, assignment="within")
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "s1")
    assert c.post("/api/me/finish", json={"reason": "stop"}).json()["finished"]
    with app.state.sessionmaker() as s:
        assert [r.sequence for r in s.scalars(select(Run))] == [0]


def test_design_refusals_are_clear_and_change_nothing(client):
    bad = [
        (dict(arms=[TWO_ARMS[0], TWO_ARMS[0]]), "distinct"),
        (dict(arms=[TWO_ARMS[0]], assignment="within"), "at least two arms"),
        (dict(arms=TWO_ARMS, block_size=3), "multiple of 2"),
        (dict(arms=[{"name": "x", "algo": "sac"}]), "pebble or adloss"),
        (dict(arms=[{"name": "bad name", "algo": "pebble"}]), "letters"),
        (dict(arms=[{"name": "x", "algo": "pebble", "env_id": "gym/cartpole"}]), "metaworld/<task>"),
        (dict(arms=[{**a, "cap": 3} for a in TWO_ARMS], assignment="within"), "caps"),
        # the arm's algo and env are its own: trainer_options may not bypass their checks
        (dict(arms=[TWO_ARMS[0], {**TWO_ARMS[1], "trainer_options": {"algo": "sac"}}]), "may not set algo"),
        (dict(arms=[{"name": "x", "algo": "pebble", "trainer_options": {"env": "gym/cartpole"}}]), "may not set env"),
        (dict(arms=[{"name": "x", "algo": "pebble", "trainer_options": {"env_id": "a/b"}}]), "may not set env_id"),
    ]
    for kw, words in bad:
        r = client.post("/api/admin/studies", json=study_body(**kw), headers=ADMIN)
        assert r.status_code == 422 and words in r.text, (kw, r.text)
    assert client.get("/api/admin/studies", headers=ADMIN).json() == []


# ---- placement


def test_left_on_a_swapped_pair_trains_the_right_segment_and_the_export_shows_both(client, app):
    body = study_body(randomise_placement=True, assignment_seed=5, queries_per_session=8)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "alice")
    run = claim(client)
    shas = upload_session(client, run, size=8)
    shown = []
    for _ in range(8):
        q = c.get("/api/me/next").json()["query"]
        pos = q["position"]
        seg_clips = (shas[2 * pos], shas[2 * pos + 1])  # segment 0's clip, segment 1's clip
        swapped = (q["left_clip"], q["right_clip"]) == (seg_clips[1], seg_clips[0])
        assert swapped or (q["left_clip"], q["right_clip"]) == seg_clips
        shown.append(swapped)
        r = c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 900})
        assert r.status_code == 201, r.text
    assert any(shown) and not all(shown)  # the seed shows some pairs swapped, some not
    # the worker reads what was meant: Left on a swapped pair prefers segment 1 (y = 1), else segment 0 (y = 0)
    h = {"Authorization": f"Bearer {run['token']}"}
    got = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", headers=h).json()
    assert [lab["y"] for lab in got["labels"]] == [1.0 if s else 0.0 for s in shown]
    # the same participant and seed give the same placement; recorded on the pair
    with app.state.sessionmaker() as s:
        from server.core.all_models import QueryPair

        assert [qp.swapped for qp in s.scalars(select(QueryPair).order_by(QueryPair.position))] == shown
    rows = list(csv.DictReader(io.StringIO(client.get("/api/admin/studies/demo/export/labels", headers=ADMIN).text)))
    assert [r["choice"] for r in rows] == ["left"] * 8
    assert [r["swapped"] for r in rows] == ["true" if s else "false" for s in shown]
    assert [r["choice_meant"] for r in rows] == ["right" if s else "left" for s in shown]
    assert [r["y"] for r in rows] == ["1.0" if s else "0.0" for s in shown]
    # the oracle's truth endpoint gives the returns as shown, so a simulated participant answers the right side
    truth = client.get(f"/api/admin/queries/{got['labels'][shown.index(True)]['query_id']}/truth", headers=ADMIN)
    t = truth.json()
    assert t["swapped"] and (t["true_return_left"], t["true_return_right"]) == (t["true_return1"], t["true_return0"])


def test_placement_is_off_unless_the_study_asks(client, app):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    c = consent(app, "bob")
    run = claim(client)
    shas = upload_session(client, run, size=2)
    q = c.get("/api/me/next").json()["query"]
    assert (q["left_clip"], q["right_clip"]) == (shas[0], shas[1])


def test_williams_orders_by_hand():
    """Row 0 is 0, 1, n-1, 2, n-2, ...; row i adds i (mod n); odd n adds the mirror images. By hand for n = 4:
    0 1 3 2 / 1 2 0 3 / 2 3 1 0 / 3 0 2 1: each arm once in each place, and each ordered pair (a, b) adjacent once."""
    from server.studies.arms import williams_orders

    assert williams_orders(2) == [[0, 1], [1, 0]]
    assert williams_orders(4) == [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]]
    three = williams_orders(3)
    assert sorted(map(tuple, three)) == sorted([(0, 1, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0), (0, 2, 1), (1, 0, 2)])
    for n in (4, 6):
        rows = williams_orders(n)
        adjacent = Counter((r[k], r[k + 1]) for r in rows for k in range(n - 1))
        assert len(adjacent) == n * (n - 1) and set(adjacent.values()) == {1}
        assert all(Counter(r[k] for r in rows) == Counter(range(n)) for k in range(n))


def test_concurrent_consents_take_distinct_slots_and_stay_balanced(client, app):
    """16 participants consenting at once (threads, each its own client): every slot once, 8 and 8 (on PostgreSQL
    the study's row lock orders them; on SQLite the write lock)."""
    import threading

    body = study_body(arms=TWO_ARMS, assignment_seed=11, block_size=4, max_pending_runs=100)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    clients = []
    for i in range(16):
        c = TestClient(app)
        r = c.post("/api/studies/demo/enter", json={"PROLIFIC_PID": f"t{i}", "STUDY_ID": "s", "SESSION_ID": f"x{i}"})
        assert r.status_code == 200
        clients.append(c)
    codes: list[int] = []
    gate = threading.Barrier(len(clients))

    def go(c: TestClient) -> None:
        gate.wait()
        codes.append(c.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code)

    threads = [threading.Thread(target=go, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == [200] * 16
    got = assignments(app)
    assert sorted(slot for slot, _, _ in got.values()) == list(range(16))
    assert Counter(arm for _, arm, _ in got.values()) == {"pebble": 8, "adloss": 8}
    with app.state.sessionmaker() as s:
        assert len(s.scalars(select(Run)).all()) == 16


def test_training_is_complete_moves_a_within_subject_participant_to_the_next_arm(client, app):
    body = study_body(arms=TWO_ARMS, assignment="within", queries_per_session=2)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "d1")
    run = claim(client)
    upload_session(client, run, size=2)
    for _ in range(2):
        q = c.get("/api/me/next").json()["query"]
        assert c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5}).is_success
    assert c.get("/api/me/next").json()["state"] == "session_end"
    r = c.post("/api/me/decision", json={"decision": "complete"})
    assert r.status_code == 200 and r.json()["state"] == "waiting"  # the next arm's run, waiting for a worker
    me = c.get("/api/me").json()
    assert not me["finished"]
    with app.state.sessionmaker() as s:
        runs = s.scalars(select(Run).order_by(Run.sequence)).all()
        assert [(r.sequence, r.status, r.phase) for r in runs] == [
            (0, "finished", "ended by participant"),
            (1, "pending", "queued"),
        ]
        assert runs[0].arm != runs[1].arm
    # the first run's worker is told to stop; the second arm is claimed with its own algo
    h = {"Authorization": f"Bearer {run['token']}"}
    assert client.post(f"/api/trainer/runs/{run['run_id']}/heartbeat", json={"phase": "x"}, headers=h).json()["stop"]
    second = claim(client, "w2")
    assert second["run_id"] == runs[1].id and second["config"]["algo"] == runs[1].arm
    # the labels of the first arm still count for it
    counts = client.get("/api/admin/studies/demo/export/counts", params={"format": "json"}, headers=ADMIN).json()
    assert {r["arm"]: r["counts"] for r in counts["rows"]} == {runs[0].arm: {"d1": 2}, runs[1].arm: {"d1": 0}}


def test_behaviour_truth_reads_the_current_runs_latest_session_not_an_earlier_arms(client, app):
    """Within-subject: arm 1 reached session 1; arm 2's session 0 is the participant's latest session, so the
    simulated participant's stopping rule must judge arm 2's behaviour clips."""
    from tests.server.test_researcher import show_behaviour

    body = study_body(arms=TWO_ARMS, assignment="within", queries_per_session=2)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "b1")
    run = claim(client)
    for index in (0, 1):
        upload_session(client, run, index=index, size=2, seed=index)
        show_behaviour(client, run, index, [0.0, 0.0], seed=index)
        for _ in range(2):
            q = c.get("/api/me/next").json()["query"]
            r = c.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 5})
            assert r.is_success, r.text
        if index == 0:
            assert c.post("/api/me/decision", json={"decision": "continue"}).is_success
    assert c.post("/api/me/decision", json={"decision": "complete"}).json()["state"] == "waiting"
    url = "/api/admin/studies/demo/participants/b1/behaviour"
    assert client.get(url, headers=ADMIN).json() == {"session_index": None, "success": []}  # arm 2: nothing yet
    second = claim(client, "w2")
    upload_session(client, second, index=0, size=2, seed=5)
    show_behaviour(client, second, 0, [1.0, 0.0, 1.0], seed=5)
    assert client.get(url, headers=ADMIN).json() == {"session_index": 0, "success": [1.0, 0.0, 1.0]}


def test_the_pages_show_the_current_arms_task_session_size_and_budget(client, app):
    arms_ = [
        {"name": "pebble", "algo": "pebble", "task_text": "Open the window.",
         "trainer_options": {"queries_per_session": 2, "feedback_budget": 6}},
        {"name": "adloss", "algo": "adloss", "task_text": "Open the door.",
         "trainer_options": {"queries_per_session": 3, "feedback_budget": 9}},
    ]  # fmt: skip
    body = study_body(arms=arms_, assignment="within", task_text="The study's own task.")
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    c = consent(app, "t1")
    with app.state.sessionmaker() as s:
        order = list(s.scalar(select(Participant.arm_order)))
    by_name = {a["name"]: a for a in arms_}

    def shows(arm: dict) -> None:
        page = c.get("/study/demo").text
        config = json.loads(page.split('id="study-config">')[1].split("</script>")[0])
        n, budget = arm["trainer_options"]["queries_per_session"], arm["trainer_options"]["feedback_budget"]
        assert (config["queries_per_session"], config["feedback_budget"]) == (n, budget)
        assert f"<span>{arm['task_text']}</span>" in page and f"Pair 1 of {n} in this session" in page
        task = c.get("/study/demo/task").text
        assert arm["task_text"] in task and f"sessions of {n} pairs" in task
        assert "The study's own task." not in page + task

    shows(by_name[order[0]])
    run = claim(client)
    upload_session(client, run, size=by_name[order[0]]["trainer_options"]["queries_per_session"])
    while (nxt := c.get("/api/me/next").json())["state"] == "query":
        r = c.post("/api/me/labels", json={"query_id": nxt["query"]["query_id"], "choice": "left", "response_ms": 5})
        assert r.is_success, r.text
    assert c.post("/api/me/decision", json={"decision": "complete"}).json()["state"] == "waiting"
    shows(by_name[order[1]])  # the second arm's run is current now
