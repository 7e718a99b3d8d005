"""A finished participant is sent to the study's completion URL with Prolific's completion code."""

from tests.server.conftest import ADMIN, study_body


def test_completion_page_redirects_with_the_completion_code(client):
    body = study_body(completion_url="https://app.prolific.com/submissions/complete", completion_code="C0DE42")
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    client.post("/api/studies/demo/enter", json={"PROLIFIC_PID": "p1"})
    client.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
    assert client.post("/api/me/finish", json={"reason": "stop"}).status_code == 200
    page = client.get("/study/demo?PROLIFIC_PID=p1")
    assert page.status_code == 200
    assert 'href="https://app.prolific.com/submissions/complete?cc=C0DE42"' in page.text
    assert client.get("/api/admin/studies", headers=ADMIN).json()[0]["completion_code"] == "C0DE42"
