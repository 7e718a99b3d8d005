"""No participant-facing response carries true returns or teacher answers: every participant route's response
schema in the OpenAPI document, and the bodies of a participant's whole way through a session."""

from __future__ import annotations

import json

from tests.server.test_api import setup_one

SECRET_WORDS = ("true_return", "truth", "oracle", "teacher", "success", "token")


def participant_paths(schema: dict) -> list[str]:
    return [p for p in schema["paths"] if not p.startswith(("/api/admin", "/api/trainer", "/admin"))]


def refs(node, schema: dict, seen: set[str]) -> set[str]:
    """Every property name reachable from a schema node."""
    names: set[str] = set()
    if isinstance(node, dict):
        ref = node.get("$ref")
        if ref and ref not in seen:
            seen.add(ref)
            names |= refs(schema["components"]["schemas"][ref.rsplit("/", 1)[1]], schema, seen)
        names |= set(node.get("properties", {}))
        for v in node.values():
            names |= refs(v, schema, seen)
    elif isinstance(node, list):
        for v in node:
            names |= refs(v, schema, seen)
    return names


def test_participant_response_schemas_hold_no_secret(app):
    schema = app.openapi()
    paths = participant_paths(schema)
    assert "/api/me/next" in paths and "/api/me/labels" in paths
    for path in paths:
        for method, op in schema["paths"][path].items():
            names = refs(op.get("responses", {}), schema, set())
            bad = sorted(n for n in names if any(w in n.lower() for w in SECRET_WORDS))
            assert not bad, f"{method.upper()} {path} responds with {bad}"


def test_participant_bodies_hold_no_secret(client):
    run, _ = setup_one(client)  # true returns 1.0, 2.0 and 5.0 were uploaded with the pairs
    bodies = [client.get("/api/me").text, client.get("/api/studies/demo").text]
    for _ in range(2):
        nxt = client.get("/api/me/next")
        bodies.append(nxt.text)
        q = nxt.json()["query"]["query_id"]
        bodies.append(client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 3}).text)
    bodies.append(client.get("/api/me/next").text)  # the end of the session
    bodies.append(client.get("/study/demo").text)  # the page itself
    for body in bodies:
        low = body.lower()
        assert not any(w in low for w in ("true_return", "truth", run["token"].lower())), body[:200]
    # the uploaded true returns appear nowhere as values either
    values = json.dumps([client.get("/api/me/next").json()])
    assert "5.0" not in values


def test_segment_arrays_and_true_rewards_reach_no_participant(client):
    """A pair's uploaded segment arrays (observations, actions, per-step true rewards) are privileged: no
    participant-facing body carries them (a reward value that would be unmistakable), and no participant route's
    schema names them."""
    import io

    import numpy as np

    from tests.server.conftest import ADMIN, WORKER, fake_mp4, study_body

    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    assert client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "zed"}).status_code == 200
    assert client.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    run = client.post("/api/trainer/claim", json={"worker_id": "w"}, headers=WORKER).json()
    h, base = {"Authorization": f"Bearer {run['token']}"}, f"/api/trainer/runs/{run['run_id']}"
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h).status_code == 201
    marker = np.float32(8765.4321)
    arrays = {f"{k}{i}": np.full((10, 3), marker, np.float32) for k in ("obs", "act") for i in (0, 1)}
    arrays |= {f"reward{i}": np.full(10, marker, np.float32) for i in (0, 1)}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    ids = {"segment0": "e1:t0", "segment1": "e2:t0"}
    r = client.put(f"{base}/sessions/0/pairs/0/segments", params=ids, content=buf.getvalue(), headers=h)
    assert r.status_code == 201, r.text
    clips = []
    for k in range(2):
        sha, body = fake_mp4(k)
        assert client.put(f"{base}/clips/{sha}", content=body, headers=h).status_code == 204
        clips.append(sha)
    pair = {"position": 0, **ids, "clip0": clips[0], "clip1": clips[1]}
    assert client.post(f"{base}/sessions/0/pairs", json=pair, headers=h).status_code == 204
    bodies = [client.get("/api/me").text, client.get("/api/me/next").text, client.get("/study/demo").text]
    q = client.get("/api/me/next").json()["query"]["query_id"]
    bodies.append(client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 3}).text)
    bodies.append(client.get("/api/me/next").text)
    for body in bodies:
        assert "8765.4" not in body and "reward" not in body.lower() and "segment" not in body.lower(), body[:300]
    schema = client.app.openapi()
    for path in participant_paths(schema):
        for op in schema["paths"][path].values():
            names = refs(op.get("responses", {}), schema, set())
            assert not {n for n in names if "reward" in n.lower() or n.startswith(("obs", "act"))}, path
