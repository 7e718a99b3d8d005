"""Versioned study definitions: every label records the hash of the definition it was given under; changing the
wording of a running study makes a new version (old labels keep their hash); changing its design is refused.
SQLite and PostgreSQL, real HTTP semantics (TestClient)."""

from __future__ import annotations

import hashlib
import json

from sqlalchemy import select

from server.core.all_models import Label, StudyVersion
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, upload_session


def label_next(client) -> int:
    q = client.get("/api/me/next").json()["query"]
    r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": "left", "response_ms": 800})
    assert r.status_code == 201, r.text
    return q["query_id"]


def hashes(app) -> dict[int, str | None]:
    with app.state.sessionmaker() as s:
        return {lab.query_id: lab.definition_hash for lab in s.scalars(select(Label))}


def test_a_wording_change_makes_a_new_version_and_old_labels_keep_their_hash(client, app):
    body = study_body(wording={"question": "Which clip is better?"})
    created = client.post("/api/admin/studies", json=body, headers=ADMIN).json()
    h1 = created["definition_hash"]
    assert created["definition_version"] == 1 and len(h1) == 64
    enter(client, "alice")
    upload_session(client, claim(client), size=2)
    q0 = label_next(client)
    assert hashes(app) == {q0: h1}

    # the same definition again: nothing changes
    r = client.put("/api/admin/studies/demo", json=body, headers=ADMIN)
    assert r.status_code == 200 and r.json() == {
        "slug": "demo",
        "definition_version": 1,
        "definition_hash": h1,
        "new_version": False,
    }
    # new wording: version 2, a new hash; the label given before keeps version 1's
    reworded = {**body, "task_text": "Open the window all the way.", "wording": {"question": "Which is closer?"}}
    r = client.put("/api/admin/studies/demo", json=reworded, headers=ADMIN)
    assert r.status_code == 200, r.text
    v2 = r.json()
    assert v2["new_version"] and v2["definition_version"] == 2 and v2["definition_hash"] not in (None, h1)
    assert client.get("/api/studies/demo").json()["task_text"] == "Open the window all the way."
    q1 = label_next(client)
    assert hashes(app) == {q0: h1, q1: v2["definition_hash"]}
    with app.state.sessionmaker() as s:
        versions = s.scalars(select(StudyVersion).order_by(StudyVersion.version)).all()
        assert [(v.version, v.definition_hash) for v in versions] == [(1, h1), (2, v2["definition_hash"])]
        assert versions[0].definition["task_text"] == "Open the window." and versions[0].definition["wording"] == {
            **versions[0].definition["wording"],
            "question": "Which clip is better?",
        }
        # the hash is the SHA-256 of the stored definition as canonical JSON (sorted keys, no spaces)
        text = json.dumps(versions[1].definition, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        assert hashlib.sha256(text.encode()).hexdigest() == v2["definition_hash"]
    # the labels export carries each label's hash
    csv_text = client.get("/api/admin/studies/demo/export/labels", headers=ADMIN).text
    assert h1 in csv_text and v2["definition_hash"] in csv_text


def test_a_design_change_of_a_running_study_is_refused_and_changes_nothing(client, app):
    body = study_body()
    h1 = client.post("/api/admin/studies", json=body, headers=ADMIN).json()["definition_hash"]
    enter(client, "bob")
    for change in ({"feedback_budget": 99}, {"algo": "pebble"}, {"arms": [{"name": "a", "algo": "pebble"}]}):
        r = client.put("/api/admin/studies/demo", json={**body, **change}, headers=ADMIN)
        assert r.status_code == 409 and "only its wording may change" in r.json()["detail"], r.text
        assert next(iter(change)) in r.json()["detail"]
    (study,) = client.get("/api/admin/studies", headers=ADMIN).json()
    assert (study["definition_version"], study["definition_hash"], study["feedback_budget"]) == (1, h1, 4)
    r = client.put("/api/admin/studies/demo", json={**body, "slug": "other"}, headers=ADMIN)
    assert r.status_code == 422
    assert client.put("/api/admin/studies/nope", json={**body, "slug": "nope"}, headers=ADMIN).status_code == 404


def test_a_study_nobody_entered_may_change_its_design(client):
    body = study_body()
    client.post("/api/admin/studies", json=body, headers=ADMIN)
    r = client.put("/api/admin/studies/demo", json={**body, "feedback_budget": 10}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["definition_version"] == 2
    assert client.get("/api/admin/studies", headers=ADMIN).json()[0]["feedback_budget"] == 10


def test_prefstudy_study_update_applies_a_changed_file(client, db_url, tmp_path, monkeypatch, capsys):
    from server.cli import main
    from server.core.settings import get_settings

    def write(**kw) -> str:
        lines = [f"{k} = {json.dumps(v)}" for k, v in study_body(**kw).items()]
        path = tmp_path / "study.toml"
        path.write_text("\n".join(lines) + "\n")
        return str(path)

    monkeypatch.setenv("PREFSTUDY_DATABASE_URL", db_url)
    get_settings.cache_clear()
    try:
        assert main(["study", "create", write()]) == 0
        enter(client, "carol")
        assert main(["study", "update", write()]) == 0 and "unchanged (version 1)" in capsys.readouterr().out
        assert main(["study", "update", write(task_text="Open it wide.")]) == 0
        assert "new version 2" in capsys.readouterr().out
        assert main(["study", "update", write(task_text="Open it wide.", steps=5)]) == 2
        assert "only its wording may change, not steps" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()
    (study,) = client.get("/api/admin/studies", headers=ADMIN).json()
    assert (study["definition_version"], study["task_text"], study["steps"]) == (2, "Open it wide.", 2000)


def page_hash(client) -> str:
    """The definition hash in the study page's config (what the page sends back with each label)."""
    page = client.get("/study/demo")
    assert page.status_code == 200, page.text
    config = json.loads(page.text.split('id="study-config">')[1].split("</script>")[0])
    return config["definition_hash"]


def test_a_label_records_the_wording_its_page_showed_not_the_current_one(client, app):
    body = study_body(wording={"question": "Which clip is better?"})
    h1 = client.post("/api/admin/studies", json=body, headers=ADMIN).json()["definition_hash"]
    enter(client, "bea")
    upload_session(client, claim(client), size=3)
    shown = page_hash(client)
    assert shown == h1
    # the wording changes while the page (rendered with version 1) is open
    reworded = {**body, "wording": {"question": "Which is closer?"}}
    h2 = client.put("/api/admin/studies/demo", json=reworded, headers=ADMIN).json()["definition_hash"]
    assert h2 != h1 and page_hash(client) == h2  # the cache forgot the old row: a new page shows version 2
    q = client.get("/api/me/next").json()["query"]["query_id"]
    # a hash that is no version of this study: refused, nothing stored
    bad = {"query_id": q, "choice": "left", "response_ms": 800, "definition_hash": "0" * 64}
    r = client.post("/api/me/labels", json=bad)
    assert r.status_code == 422 and "not a version of study 'demo'" in r.json()["detail"]
    assert hashes(app) == {}
    r = client.post("/api/me/labels", json={**bad, "definition_hash": "not-hex"})
    assert r.status_code == 422 and hashes(app) == {}
    # the open page's hash: the label keeps the wording it was given under
    assert client.post("/api/me/labels", json={**bad, "definition_hash": shown}).status_code == 201
    # a label without one (an older page or a script): the current version
    q2 = label_next(client)
    assert hashes(app) == {q: h1, q2: h2}
