"""Clips are content-addressed: their ETag is their hash, they are cached as immutable, and a conditional GET gets a
304 without the bytes, only for the clip's owner (anyone else still gets 404). SQLite and PostgreSQL."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


def test_clip_responses_are_immutable_and_revalidate_with_304(client: TestClient, app):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "p1")
    run = claim(client)
    upload_session(client, run, size=1)
    sha = client.get("/api/me/next").json()["query"]["left_clip"]
    r = client.get(f"/api/clips/{sha}.mp4")
    assert r.status_code == 200 and r.content[4:8] == b"ftyp"
    assert r.headers["etag"] == f'"{sha}"'
    assert "immutable" in r.headers["cache-control"] and "private" in r.headers["cache-control"]
    again = client.get(f"/api/clips/{sha}.mp4", headers={"If-None-Match": f'"{sha}"'})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == f'"{sha}"'
    other = client.get(f"/api/clips/{sha}.mp4", headers={"If-None-Match": '"something-else"'})
    assert other.status_code == 200 and other.content == r.content
    stranger = TestClient(app)
    enter(stranger, "p2")
    assert stranger.get(f"/api/clips/{sha}.mp4", headers={"If-None-Match": f'"{sha}"'}).status_code == 404
    stranger.close()
