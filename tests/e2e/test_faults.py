"""kill -9 the study server while a participant labels: after a restart every acknowledged label is there, once."""

from __future__ import annotations

import threading
import time

import httpx
from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session

from server.core.all_models import Label
from tests.e2e.test_study_e2e import serve
from tests.server.conftest import fake_mp4, study_body

ADMIN = {"Authorization": "Bearer dev-admin-token"}
WORKER = {"Authorization": "Bearer dev-worker-token"}


def test_server_killed_mid_labelling_loses_and_repeats_nothing(db_url, tmp_path, monkeypatch):
    monkeypatch.setenv("PREFSTUDY_LABEL_RATE_PER_S", "1000")  # this participant labels as fast as the server answers
    server, base, _ = serve(db_url, tmp_path, lease_s=30)
    try:
        assert httpx.post(f"{base}/api/admin/studies", headers=ADMIN, json=study_body(
            feedback_budget=400, queries_per_session=400)).status_code == 201  # fmt: skip
        participant = httpx.Client(base_url=base, timeout=10)
        participant.post("/api/studies/demo/enter", json={"pid": "kim"}).raise_for_status()
        participant.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).raise_for_status()
        claim = httpx.post(f"{base}/api/trainer/claim", headers=WORKER, json={"worker_id": "w"}).json()
        h = {"Authorization": f"Bearer {claim['token']}"}
        rid = claim["run_id"]
        clips = [fake_mp4(k) for k in range(2)]
        for sha, body in clips:
            httpx.put(f"{base}/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h).raise_for_status()
        httpx.post(f"{base}/api/trainer/runs/{rid}/sessions", json={"index": 0, "step": 0, "size": 400},
                   headers=h).raise_for_status()  # fmt: skip
        with httpx.Client(base_url=base, headers=h) as trainer:
            for pos in range(400):
                trainer.post(f"/api/trainer/runs/{rid}/sessions/0/pairs", json={
                    "position": pos, "segment0": f"a{pos}", "segment1": f"b{pos}", "clip0": clips[0][0],
                    "clip1": clips[1][0]}).raise_for_status()  # fmt: skip

        acked: list[int] = []
        stop = threading.Event()

        def label_forever() -> None:
            # a participant who retries whatever did not get an answer, as the page does
            while not stop.is_set():
                try:
                    nxt = participant.get("/api/me/next").json()
                    if nxt["state"] != "query":
                        return
                    q = nxt["query"]["query_id"]
                    r = participant.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 9})
                    if r.status_code in (200, 201):
                        acked.append(q)
                except (httpx.TransportError, ValueError):
                    time.sleep(0.05)

        t = threading.Thread(target=label_forever)
        t.start()
        while len(acked) < 40:
            time.sleep(0.01)
        server.kill()  # kill -9 in the middle of the labelling
        server.wait()
        before = len(set(acked))
        server, _, _ = serve_again(db_url, tmp_path, base)
        while len(set(acked)) < before + 40:
            time.sleep(0.05)
        stop.set()
        t.join(timeout=30)
        engine = create_engine(db_url)
        with Session(engine) as s:
            stored = s.scalars(select(Label.query_id)).all()
            assert s.scalar(select(func.count()).select_from(Label)) == len(set(stored))  # nothing twice
        engine.dispose()
        assert set(acked) <= set(stored)  # every acknowledged label survived
        assert len(stored) - len(set(acked)) <= 1  # at most the one in flight when the server died
    finally:
        server.kill()
        server.wait()


def serve_again(db_url, tmp_path, base):
    """Restart the server on the same port and database."""
    port = int(base.rsplit(":", 1)[1])
    return serve(db_url, tmp_path, lease_s=30, port=port)
