"""Cross-site form posts are refused; label posts are rate-limited per participant. Each refusal changes nothing."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.core.all_models import Label, Participant
from server.main import create_app
from tests.server.test_api import setup_one


def consented(app) -> int:
    with app.state.sessionmaker() as s:
        return s.scalar(select(func.count()).select_from(Participant).where(Participant.consent_at.is_not(None)))


def test_cross_site_writes_are_refused(client, app):
    from tests.server.conftest import ADMIN, study_body

    client.post("/api/admin/studies", json=study_body(), headers=ADMIN)
    client.post("/api/studies/demo/enter", json={"pid": "zoe"})
    body = {"agree": True, "consent_version": "1"}
    for headers in ({"Origin": "https://evil.example"}, {"Origin": "null"}, {"Sec-Fetch-Site": "cross-site"}):
        r = client.post("/api/me/consent", json=body, headers=headers)
        assert r.status_code == 403 and r.json()["detail"] == "cross-site request refused"
        r = client.post("/study/demo/consent", data={"answer": "agree", "consent_version": "1"}, headers=headers)
        assert r.status_code == 403
    assert consented(app) == 0
    # the same site (the page's own fetch) and clients that send no Origin (workers, scripts) pass
    r = client.post(
        "/api/me/consent", json=body, headers={"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
    )
    assert r.status_code == 200 and consented(app) == 1


@pytest.fixture
def slow_client(settings):
    app = create_app(settings.model_copy(update={"label_burst": 3, "label_rate_per_s": 0.01}))
    with TestClient(app) as c:
        yield c, app


def test_label_posts_are_rate_limited(slow_client):
    client, app = slow_client
    setup_one(client)
    q = client.get("/api/me/next").json()["query"]["query_id"]
    codes = [client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 5}).status_code
             for _ in range(5)]  # fmt: skip
    assert codes == [201, 200, 200, 429, 429]
    r = client.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 5})
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1 and "slow down" in r.json()["detail"]
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(Label)) == 1
