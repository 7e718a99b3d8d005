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
