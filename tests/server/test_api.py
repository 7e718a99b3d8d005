"""The participant and trainer APIs over real HTTP semantics (TestClient) on SQLite and PostgreSQL: every rule a
clear 4xx that changes nothing; leases; idempotent uploads; clips only for their owner."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.core.all_models import Clip, FeedbackSession, Label, Participant, QueryPair, Run
from tests.server.conftest import ADMIN, WORKER, fake_mp4, study_body


def counts(app) -> dict[str, int]:
    with app.state.sessionmaker() as s:
        return {
            m.__tablename__: s.scalar(select(func.count()).select_from(m))
            for m in (Participant, Run, FeedbackSession, QueryPair, Label, Clip)
        }


def enter(client: TestClient, pid: str, consent: bool = True) -> None:
    r = client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": pid, "STUDY_ID": "s1", "SESSION_ID": "x"})
    assert r.status_code == 200, r.text
    if consent:
        r = client.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
        assert r.status_code == 200 and r.json()["has_run"]


def claim(client: TestClient, worker: str = "w1") -> dict:
    r = client.post("/api/trainer/claim", json={"worker_id": worker}, headers=WORKER)
    assert r.status_code == 200, r.text
    return r.json()


def upload_session(client: TestClient, run: dict, index: int = 0, size: int = 2, seed: int = 0) -> list[str]:
    h = {"Authorization": f"Bearer {run['token']}"}
    rid = run["run_id"]
    r = client.post(f"/api/trainer/runs/{rid}/sessions", json={"index": index, "step": 1000, "size": size}, headers=h)
    assert r.status_code in (200, 201), r.text
    shas = []
    for pos in range(size):
        pair = []
        for k in range(2):
            sha, body = fake_mp4(seed * 100 + pos * 2 + k)
            assert client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).status_code == 204
            pair.append(sha)
        shas += pair
        r = client.post(
            f"/api/trainer/runs/{rid}/sessions/{index}/pairs",
            headers=h,
            json={
                "position": pos,
                "segment0": f"e1:{pos}",
                "segment1": f"e2:{pos}",
                "clip0": pair[0],
                "clip1": pair[1],
                "true_return0": 1.0 + pos,
                "true_return1": 5.0,
            },
        )
        assert r.status_code == 204, r.text
    return shas


def setup_one(client):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "alice")
    run = claim(client)
    shas = upload_session(client, run)
    return run, shas


def test_participant_flow_and_labels_reach_the_worker(client, app):
    run, _ = setup_one(client)
    nxt = client.get("/api/me/next").json()
    assert nxt["state"] == "query" and nxt["query"]["position"] == 0 and nxt["next_query"]["position"] == 1
    assert "true_return" not in str(nxt)  # never in a participant-facing body
    q0 = nxt["query"]["query_id"]
    r = client.post("/api/me/labels", json={"query_id": q0, "choice": "right", "response_ms": 812})
    assert r.status_code == 201 and not r.json()["duplicate"]
    # a repeated key press: the same label again is acknowledged, nothing new is stored
    r = client.post("/api/me/labels", json={"query_id": q0, "choice": "right", "response_ms": 900})
    assert r.status_code == 200 and r.json()["duplicate"]
    assert counts(app)["labels"] == 1
    nxt = client.get("/api/me/next").json()
    assert nxt["query"]["position"] == 1 and nxt["query"]["ask_goal"] and nxt["labels_given"] == 1
    h = {"Authorization": f"Bearer {run['token']}"}
    part = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels", headers=h).json()
    assert not part["complete"] and [lab["y"] for lab in part["labels"]] == [1.0]
    r = client.post(
        "/api/me/labels",
        json={"query_id": nxt["query"]["query_id"], "choice": "left", "response_ms": 400, "goal_answer": "far"},
    )
    assert r.status_code == 201
    t0 = time.monotonic()
    done = client.get(f"/api/trainer/runs/{run['run_id']}/sessions/0/labels?wait=5", headers=h).json()
    assert done["complete"] and [lab["y"] for lab in done["labels"]] == [1.0, 0.0]
    assert time.monotonic() - t0 < 2  # complete sessions return at once
    assert client.get("/api/me/next").json()["state"] == "session_end"
    assert client.post("/api/me/decision", json={"decision": "continue"}).json()["state"] == "waiting"
    assert client.post("/api/me/decision", json={"decision": "continue"}).status_code == 409


def test_every_participant_rule_is_a_clear_4xx_that_changes_nothing(client, app):
    _, shas = setup_one(client)
    q = client.get("/api/me/next").json()["query"]["query_id"]
    before = counts(app)
    bad = [
        ({"query_id": 99999, "choice": "left", "response_ms": 1}, 404),  # unknown query
        ({"query_id": q, "choice": "equal", "response_ms": 1}, 422),  # not allowed in this study
        ({"query_id": q, "choice": "up", "response_ms": 1}, 422),  # not a choice at all
        ({"query_id": q, "choice": "left", "response_ms": -5}, 422),
        ({"query_id": q, "choice": "left"}, 422),  # missing response time
        ({"query_id": q, "choice": "left", "response_ms": 1, "true_return0": 3}, 422),  # unknown field
    ]
    for body, code in bad:
        r = client.post("/api/me/labels", json=body)
        assert r.status_code == code, (body, r.text)
        assert r.json()["detail"]
    r = client.post("/api/me/labels", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert counts(app) == before
    # someone else's query and clips: bob sees neither
    bob = TestClient(app)
    bob.post("/api/studies/demo/enter", json={"pid": "bob"})
    assert bob.get("/api/me/next").status_code == 403  # nothing before consent
    assert bob.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 1}).status_code == 403
    bob.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
    assert bob.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 1}).status_code == 404
    assert bob.get(f"/api/clips/{shas[0]}.mp4").status_code == 404
    assert client.get(f"/api/clips/{shas[0]}.mp4").status_code == 200
    assert TestClient(app).get("/api/me/next").status_code == 401  # no cookie
    forged = TestClient(app, cookies={"prefstudy_participant": "eyJwIjoxfQ.forged"})
    assert forged.get("/api/me").status_code == 401
    # a different label for an answered query is refused; the first stands
    client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 5})
    r = client.post("/api/me/labels", json={"query_id": q, "choice": "right", "response_ms": 5})
    assert r.status_code == 409
    with app.state.sessionmaker() as s:
        assert [lab.choice for lab in s.scalars(select(Label))] == ["left"]


def test_consent_rules(client, app):
    client.post("/api/admin/studies", json=study_body(), headers=ADMIN)
    assert client.post("/api/studies/demo/enter", json={}).status_code == 422
    assert client.post("/api/studies/nope/enter", json={"pid": "a"}).status_code == 404
    client.post("/api/studies/demo/enter", json={"pid": "carol"})
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "0"}).status_code == 409
    r = client.post("/api/me/consent", json={"agree": False, "consent_version": "1"})
    assert r.status_code == 200 and r.json()["declined"] and not r.json()["has_run"]
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 409
    assert counts(app)["runs"] == 0
    # a returning participant (any tab) is the same participant with one run
    enter(client, "dave")
    enter(client, "dave")
    assert counts(app)["runs"] == 1 and counts(app)["participants"] == 2


def test_trainer_auth_lease_and_idempotent_uploads(client, app, settings):
    client.post("/api/admin/studies", json=study_body(), headers=ADMIN)
    assert client.post("/api/trainer/claim", json={"worker_id": "w"}).status_code == 401
    assert (
        client.post("/api/trainer/claim", json={"worker_id": "w"}, headers={"Authorization": "Bearer nope"}).status_code
        == 403
    )
    assert client.post("/api/trainer/claim", json={"worker_id": "w"}, headers=WORKER).status_code == 204
    enter(client, "erin")
    first = claim(client, "w1")
    assert first["config"]["env"] == "metaworld/window-open" and not first["resume"]
    assert client.post("/api/trainer/claim", json={"worker_id": "w2"}, headers=WORKER).status_code == 204
    h1 = {"Authorization": f"Bearer {first['token']}"}
    hb = client.post(
        f"/api/trainer/runs/{first['run_id']}/heartbeat", json={"phase": "pretraining", "step": 5}, headers=h1
    )
    assert hb.status_code == 200 and not hb.json()["stop"]
    # uploads: bad names, wrong bytes, not an mp4, too large -> 4xx, nothing stored
    sha, body = fake_mp4(1)
    url = f"/api/trainer/runs/{first['run_id']}/clips"
    assert client.put(f"{url}/xyz", content=body, headers=h1).status_code == 422
    assert client.put(f"{url}/{'0' * 64}", content=body, headers=h1).status_code == 422
    import hashlib

    junk = b"not a video at all"
    assert client.put(f"{url}/{hashlib.sha256(junk).hexdigest()}", content=junk, headers=h1).status_code == 415
    big = b"\x00\x00\x00\x18ftyp" + b"0" * settings.max_clip_bytes
    assert client.put(f"{url}/{hashlib.sha256(big).hexdigest()}", content=big, headers=h1).status_code == 413
    assert counts(app)["clips"] == 0
    # a pair whose clip was never uploaded is refused: no half-made query
    client.post(f"/api/trainer/runs/{first['run_id']}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h1)
    r = client.post(
        f"/api/trainer/runs/{first['run_id']}/sessions/0/pairs",
        headers=h1,
        json={"position": 0, "segment0": "a", "segment1": "b", "clip0": sha, "clip1": sha},
    )
    assert r.status_code == 422 and counts(app)["query_pairs"] == 0
    assert (
        client.post(
            f"/api/trainer/runs/{first['run_id']}/sessions", json={"index": 5, "step": 1, "size": 1}, headers=h1
        ).status_code
        == 409
    )  # sessions come in order
    # the lease expires: another worker claims the run and resumes; the first worker's token is refused
    with app.state.sessionmaker() as s:
        run = s.get(Run, first["run_id"])
        from datetime import timedelta

        run.lease_expires_at = run.lease_expires_at - timedelta(seconds=60)
        s.commit()
    second = claim(client, "w2")
    assert second["run_id"] == first["run_id"] and second["resume"]
    assert client.post(f"/api/trainer/runs/{first['run_id']}/heartbeat", json={}, headers=h1).status_code == 403
    h2 = {"Authorization": f"Bearer {second['token']}"}
    r = client.post(
        f"/api/trainer/runs/{first['run_id']}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h2
    )
    assert r.status_code == 200 and not r.json()["created"]  # the resumed worker gets session 0 back


def test_admin_routes_need_the_admin_token(client):
    for method, path in (
        ("get", "/api/admin/studies"),
        ("get", "/api/admin/runs"),
        ("get", "/api/admin/export/labels"),
        ("get", "/api/admin/queries/1/truth"),
        ("post", "/api/admin/studies"),
    ):
        assert getattr(client, method)(path).status_code == 401
        assert getattr(client, method)(path, headers={"Authorization": "Bearer wrong"}).status_code == 403
    assert client.get("/api/admin/studies", headers=ADMIN).status_code == 200
    assert client.get("/healthz").json() == {"status": "ok"}


def test_a_failed_clip_write_leaves_no_half_made_query(client, app, settings, monkeypatch):
    """The disk fills up while a clip is written: the upload is a 507 that records nothing and leaves no partial file,
    a pair naming that clip is refused, and the retried upload (what the worker's client does on a 5xx) completes it."""
    import errno
    import os

    import server.queries.service as service

    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "p-disk")
    run = claim(client)
    h = {"Authorization": f"Bearer {run['token']}"}
    rid = run["run_id"]
    client.post(f"/api/trainer/runs/{rid}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h)
    shas = []
    for k in range(2):
        sha, body = fake_mp4(900 + k)
        shas.append(sha)
        if k == 1:
            real_fsync = os.fsync

            def full(fd: int) -> None:
                raise OSError(errno.ENOSPC, "No space left on device")

            monkeypatch.setattr(service.os, "fsync", full)
            r = client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h)
            assert r.status_code == 507 and "No space left on device" in r.json()["detail"]
            files = sorted(p.name for p in settings.clip_dir.rglob("*") if p.is_file())
            assert len(files) == 1 and not any(f.endswith(".part") for f in files)  # only the first clip
            assert counts(app)["clips"] == 1
            pair = {"position": 0, "segment0": "a", "segment1": "b", "clip0": shas[0], "clip1": sha}
            r = client.post(f"/api/trainer/runs/{rid}/sessions/0/pairs", json=pair, headers=h)
            assert r.status_code == 422 and counts(app)["query_pairs"] == 0
            monkeypatch.setattr(service.os, "fsync", real_fsync)
        assert client.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).status_code == 204
    pair = {"position": 0, "segment0": "a", "segment1": "b", "clip0": shas[0], "clip1": shas[1]}
    assert client.post(f"/api/trainer/runs/{rid}/sessions/0/pairs", json=pair, headers=h).status_code == 204
    assert counts(app)["clips"] == 2 and counts(app)["query_pairs"] == 1
