"""Researcher tools: the exports (Table 6 counts, labels, consent) of a study labelled through the real participant
API, on SQLite and PostgreSQL; the admin area's pages, login cookie and run curve; every admin route refuses a
missing or wrong token."""

from __future__ import annotations

import csv
import io
import json
import math
import re

import pandas as pd
import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.admin.auth import ADMIN_COOKIE
from server.admin.exports import CountCell, CountsRow
from server.core.all_models import Label, Participant
from server.core.settings import Settings, get_settings
from server.main import create_app
from tests.server.conftest import ADMIN, study_body
from tests.server.test_api import claim, enter, fake_mp4, upload_session

ANSWERS = ["left", "right", "cant_tell"]


def label_next(pc: TestClient, choice: str, goal: str | None = None, ms: int = 700) -> dict:
    nxt = pc.get("/api/me/next").json()
    assert nxt["state"] == "query", nxt
    body = {"query_id": nxt["query"]["query_id"], "choice": choice, "response_ms": ms}
    if goal is not None:
        body["goal_answer"] = goal
    r = pc.post("/api/me/labels", json=body)
    assert r.status_code == 201, r.text
    return nxt["query"]


def show_behaviour(client, run: dict, index: int, success: list[float] | None, seed: int) -> None:
    """The trainer's recent-behaviour clips for the end of session ``index`` (with whether each reached the goal)."""
    h = {"Authorization": f"Bearer {run['token']}"}
    shas = []
    for k in range(len(success) if success else 1):
        sha, body = fake_mp4(1000 + seed * 10 + k)
        assert client.put(f"/api/trainer/runs/{run['run_id']}/clips/{sha}", content=body, headers=h).status_code == 204
        shas.append(sha)
    body = {"clips": shas} | ({"success": success} if success else {})
    r = client.post(f"/api/trainer/runs/{run['run_id']}/sessions/{index}/behaviour", json=body, headers=h)
    assert r.status_code in (200, 201, 204), r.text


def make_study(client, app) -> dict[str, dict]:
    """Three participants who label through the participant API (alice 4, bob 1, carol 1), one who declines and one
    who never answers the consent form. Returns each labeller's claim (run id and run token)."""
    assert client.post("/api/admin/studies", json=study_body(allowed_answers=ANSWERS), headers=ADMIN).status_code == 201
    runs = {}
    # alice: two sessions of two, a goal answer at each session's last query, then "training is complete"
    alice = TestClient(app)
    enter(alice, "alice")
    run = claim(client, "w1")
    runs["alice"] = run
    upload_session(client, run, index=0, size=2, seed=1)
    show_behaviour(client, run, 0, [0.0, 1.0], seed=1)  # one of the two recent episodes reached the goal
    label_next(alice, "right", ms=812)
    label_next(alice, "left", goal="far", ms=640)
    assert alice.post("/api/me/decision", json={"decision": "continue"}).json()["state"] == "waiting"
    upload_session(client, run, index=1, size=2, seed=2)
    show_behaviour(client, run, 1, [1.0, 1.0], seed=2)  # both did
    label_next(alice, "right")
    label_next(alice, "right", goal="close")
    assert alice.post("/api/me/decision", json={"decision": "complete"}).json()["state"] == "finished"
    # bob: one "can't tell", then he needs to stop; a label after that is refused and not counted
    bob = TestClient(app)
    enter(bob, "bob")
    run = claim(client, "w1")
    runs["bob"] = run
    upload_session(client, run, index=0, size=2, seed=3)
    label_next(bob, "cant_tell", ms=2500)
    late = bob.get("/api/me/next").json()["query"]["query_id"]
    assert bob.post("/api/me/finish", json={"reason": "stop"}).status_code == 200
    assert bob.post("/api/me/labels", json={"query_id": late, "choice": "left", "response_ms": 1}).status_code == 409
    # carol: one label, still training
    carol = TestClient(app)
    enter(carol, "carol")
    run = claim(client, "w1")
    runs["carol"] = run
    upload_session(client, run, index=0, size=2, seed=4)
    show_behaviour(client, run, 0, None, seed=4)  # a clip whose success the trainer did not report
    label_next(carol, "left")
    # dave declines; erin opens the link and stops there
    dave = TestClient(app)
    enter(dave, "dave", consent=False)
    assert dave.post("/api/me/consent", json={"agree": False, "consent_version": "1"}).json()["declined"]
    enter(TestClient(app), "erin", consent=False)
    return runs


def get_export(client, kind: str, fmt: str, slug: str | None = "demo", headers=ADMIN):
    path = f"/api/admin/studies/{slug}/export/{kind}" if slug else f"/api/admin/export/{kind}"
    r = client.get(path, params={"format": fmt}, headers=headers)
    assert r.status_code == 200, r.text
    return r


def test_exports_of_a_study_labelled_through_the_participant_api(client, app):
    runs = make_study(client, app)
    with app.state.sessionmaker() as s:
        in_db = dict(
            s.execute(
                select(Participant.external_id, func.count(Label.id))
                .join(Label, Label.participant_id == Participant.id)
                .group_by(Participant.external_id)
            ).all()
        )
        n_labels = s.scalar(select(func.count()).select_from(Label))
    assert in_db == {"alice": 4, "bob": 1, "carol": 1} and n_labels == 6

    # ---- counts (Table 6): JSON
    counts = get_export(client, "counts", "json").json()
    assert counts["kind"] == "counts" and counts["study"] == "demo" and "ddof=1" in counts["std"]
    assert counts["participants"] == ["alice", "bob", "carol"]  # the decliner and the undecided have no run
    (row,) = counts["rows"]
    assert (row["env"], row["algo"], row["n"]) == ("metaworld/window-open", "adloss", 3)
    assert row["counts"] == in_db  # what the database holds
    # by hand: mean = (4 + 1 + 1) / 3 = 2; deviations 2, -1, -1; squares 4 + 1 + 1 = 6;
    # sample variance 6 / (3 - 1) = 3, std = sqrt(3) = 1.7320508 (population std would be sqrt(6 / 3) = 1.414)
    assert row["mean"] == pytest.approx(2.0)
    assert row["std"] == pytest.approx(math.sqrt(3)) and row["std"] == pytest.approx(1.7320508, abs=1e-6)

    # ---- counts: CSV, with csv and with pandas
    r = get_export(client, "counts", "csv")
    assert r.headers["content-type"].startswith("text/csv") and "charset=utf-8" in r.headers["content-type"]
    assert 'filename="prefstudy-demo-counts.csv"' in r.headers["content-disposition"]
    text = r.content.decode("utf-8")
    assert text.count("\r\n") == text.count("\n") == 2  # header + one row, every record ends in CRLF
    rows = list(csv.reader(io.StringIO(text, newline="")))
    assert rows[0] == ["env", "algo", "alice", "bob", "carol", "mean", "std"]
    assert rows[1][:5] == ["metaworld/window-open", "adloss", "4", "1", "1"]
    assert float(rows[1][5]) == pytest.approx(2.0) and float(rows[1][6]) == pytest.approx(math.sqrt(3))
    df = pd.read_csv(io.BytesIO(r.content))
    assert list(df.columns) == rows[0] and len(df) == 1
    assert df.loc[0, ["alice", "bob", "carol"]].tolist() == [4, 1, 1]
    assert df.loc[0, "std"] == pytest.approx(df[["alice", "bob", "carol"]].iloc[0].std(ddof=1))

    # ---- labels: every label with its context
    r = get_export(client, "labels", "csv")
    df = pd.read_csv(io.BytesIO(r.content))
    assert len(df) == n_labels and df["participant"].value_counts().to_dict() == in_db
    assert set(df.columns) >= {
        "participant",
        "run_id",
        "session_index",
        "query_id",
        "segment0",
        "segment1",
        "choice",
        "y",
        "response_ms",
        "goal_answer",
        "session_decision",
        "label_created_at",
    }
    a = df[df.participant == "alice"].sort_values("label_created_at")
    assert a["run_id"].unique().tolist() == [runs["alice"]["run_id"]]
    assert a["session_index"].tolist() == [0, 0, 1, 1] and a["position"].tolist() == [0, 1, 0, 1]
    assert a["choice"].tolist() == ["right", "left", "right", "right"] and a["y"].tolist() == [1.0, 0.0, 1.0, 1.0]
    assert a["goal_answer"].fillna("").tolist() == ["", "far", "", "close"]
    assert a["session_decision"].tolist() == ["continue", "continue", "complete", "complete"]
    assert a["segment0"].tolist() == ["e1:0", "e1:1", "e1:0", "e1:1"] and a["response_ms"].iloc[0] == 812
    b = df[df.participant == "bob"].iloc[0]
    assert b["choice"] == "cant_tell" and math.isnan(b["y"]) and b["response_ms"] == 2500
    for col in ("label_created_at", "query_created_at"):  # ISO 8601 in UTC, with the zone
        assert df[col].str.endswith("+00:00").all()
        assert str(pd.to_datetime(df[col], format="ISO8601").dt.tz) == "UTC"
    js = get_export(client, "labels", "json").json()
    assert [x["query_id"] for x in js["rows"]] == df["query_id"].tolist()
    assert js["rows"][0]["label_created_at"].endswith("+00:00") and js["columns"] == list(df.columns)

    # ---- consent records
    r = get_export(client, "consent", "csv")
    rows = list(csv.DictReader(io.StringIO(r.content.decode("utf-8"), newline="")))
    by = {x["participant"]: x for x in rows}
    assert list(by) == ["alice", "bob", "carol", "dave", "erin"]
    assert [by[p]["status"] for p in by] == ["consented"] * 3 + ["declined", "pending"]
    assert by["alice"]["consent_version"] == "1" and by["alice"]["consent_at"].endswith("+00:00")
    assert by["alice"]["declined"] == "false" and by["dave"]["declined"] == "true" and by["dave"]["declined_at"]
    assert by["bob"]["finish_reason"] == "stop" and by["alice"]["finish_reason"] == "complete"
    assert by["erin"]["consent_at"] == "" and by["dave"]["consent_at"] == ""
    consent_df = pd.read_csv(io.BytesIO(r.content))
    assert consent_df["declined"].tolist() == [False, False, False, True, False]

    # ---- sessions: one row each, with the labels in it, the behaviour shown at its end and the decision
    r = get_export(client, "sessions", "csv")
    sdf = pd.read_csv(io.BytesIO(r.content), dtype={"behaviour_reached_goal": "Int64"})
    assert sdf["participant"].tolist() == ["alice", "alice", "bob", "carol"]
    assert sdf["run_id"].tolist() == [runs[p]["run_id"] for p in ("alice", "alice", "bob", "carol")]
    assert sdf["session_index"].tolist() == [0, 1, 0, 0] and sdf["size"].tolist() == [2, 2, 2, 2]
    assert sdf["labels"].tolist() == [2, 2, 1, 1] and sdf["labels_so_far"].tolist() == [2, 4, 1, 1]
    assert sdf["status"].tolist() == ["decided", "decided", "open", "open"]
    assert sdf["behaviour_clips"].tolist() == [2, 2, 0, 1]
    assert sdf["behaviour_reached_goal"].tolist() == [1, 2, pd.NA, pd.NA]  # carol's one clip: success unknown
    assert sdf["decision"].fillna("").tolist() == ["continue", "complete", "", ""]
    assert sdf["labels"].sum() == n_labels  # every label in exactly one session
    js = get_export(client, "sessions", "json").json()
    assert js["columns"] == list(sdf.columns) and js["rows"][1]["behaviour_reached_goal"] == 2
    assert js["rows"][3]["behaviour_reached_goal"] is None and js["rows"][0]["created_at"].endswith("+00:00")


def test_counts_across_studies_group_by_env_and_algorithm(client, app):
    make_study(client, app)
    body = study_body(slug="demo2", allowed_answers=ANSWERS)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    body = study_body(slug="pebble-study", algo="pebble", allowed_answers=ANSWERS)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    for slug, pid in (("demo2", "alice"), ("demo2", "frank"), ("pebble-study", "alice")):
        pc = TestClient(app)
        assert pc.post(f"/api/studies/{slug}/enter", json={"pid": pid}).status_code == 200
        assert pc.post("/api/me/consent", json={"agree": True, "consent_version": "1"}).status_code == 200
    out = get_export(client, "counts", "json", slug=None).json()
    assert out["study"] is None
    adloss, pebble = out["rows"]
    # alice has a run in two adloss studies on the same env: a column per study
    assert adloss["counts"] == {"alice@demo": 4, "bob": 1, "carol": 1, "alice@demo2": 0, "frank": 0}
    assert adloss["studies"] == ["demo", "demo2"] and adloss["n"] == 5
    assert adloss["mean"] == pytest.approx(6 / 5)
    assert pebble == {
        "env": "metaworld/window-open",
        "algo": "pebble",
        "counts": {"alice": 0},
        "studies": ["pebble-study"],
        "n": 1,
        "mean": 0.0,
        "std": None,
    }
    df = pd.read_csv(io.BytesIO(get_export(client, "counts", "csv", slug=None).content))
    assert df.columns.tolist() == [
        "env",
        "algo",
        "alice@demo",
        "bob",
        "carol",
        "alice@demo2",
        "frank",
        "alice",
        "mean",
        "std",
    ]
    assert df["algo"].tolist() == ["adloss", "pebble"] and math.isnan(df.loc[1, "std"])  # one participant: no std
    assert math.isnan(df.loc[0, "alice"]) and df.loc[1, "alice"] == 0  # no run there: an empty cell


def test_table6_arithmetic_uses_the_sample_std():
    """The paper's Table 6, PEBBLE on Window Open: 620, 580, 580 -> avg 593.3, std 23.1. By hand: mean 1780 / 3 =
    593.33; deviations 26.67, -13.33, -13.33; squares 711.1 + 177.8 + 177.8 = 1066.7; / (3 - 1) = 533.3;
    sqrt = 23.09. The population std (/ 3) would be 18.86, which is not what the paper reports."""
    row = CountsRow(
        "metaworld/window-open", "pebble", [CountCell(f"h{i}", f"h{i}", "s", n) for i, n in enumerate((620, 580, 580))]
    )
    assert round(row.mean, 1) == 593.3 and round(row.std, 1) == 23.1
    for counts, mean, std in (
        ((340, 360, 310), 336.6, 25.2),
        ((2640, 3000, 2440), 2693.3, 283.8),
        ((180, 180, 160), 173.3, 11.5),
    ):
        row = CountsRow("e", "a", [CountCell(str(i), str(i), "s", n) for i, n in enumerate(counts)])
        assert row.mean == pytest.approx(mean, abs=0.07) and round(row.std, 1) == std
    assert CountsRow("e", "a", [CountCell("x", "x", "s", 5)]).std is None


def test_cli_export_reads_the_database_of_the_settings(client, app, db_url, tmp_path, monkeypatch, capsys):
    from server.cli import main

    make_study(client, app)
    monkeypatch.setenv("PREFSTUDY_DATABASE_URL", db_url)
    get_settings.cache_clear()
    try:
        out = tmp_path / "counts.csv"
        assert main(["export", "counts", "--study", "demo", "--out", str(out)]) == 0
        assert out.read_bytes() == get_export(client, "counts", "csv").content
        capsys.readouterr()
        assert main(["export", "labels", "--format", "json"]) == 0  # all studies, to stdout
        printed = json.loads(capsys.readouterr().out)
        assert len(printed["rows"]) == 6 and printed["study"] is None
        assert main(["export", "consent", "--study", "nope"]) == 2
        assert "no study 'nope'" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()
    monkeypatch.setenv("PREFSTUDY_DATABASE_URL", f"sqlite:///{tmp_path / 'missing.db'}")
    get_settings.cache_clear()
    try:
        assert main(["export", "counts"]) == 2 and "no database" in capsys.readouterr().err
        assert not (tmp_path / "missing.db").exists()  # an export never creates a database
    finally:
        get_settings.cache_clear()


def test_csv_cells_that_a_spreadsheet_would_run_are_defused(client, app):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(TestClient(app), '=HYPERLINK("http://x")')
    enter(TestClient(app), 'zoë, "quoted"')
    rows = list(csv.DictReader(io.StringIO(get_export(client, "consent", "csv").text, newline="")))
    assert [r["participant"] for r in rows] == ['\'=HYPERLINK("http://x")', 'zoë, "quoted"']
    counts = get_export(client, "counts", "json").json()  # JSON carries the ids unchanged
    assert counts["participants"] == ['=HYPERLINK("http://x")', 'zoë, "quoted"']


# ---- the admin area


def walk(routes):
    """The routes of an app, into included routers (which FastAPI may keep as wrappers of the router)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from walk(inner.routes)
        else:
            yield route


def admin_routes(app) -> list[tuple[str, str]]:
    """Every (method, path) of the admin API and the admin pages, path parameters filled in."""
    fill = {"slug": "demo", "kind": "counts", "run_id": "1", "query_id": "1", "pid": "alice", "participant_id": "1"}
    public = {"/admin/login", "/admin/logout", "/admin/static/admin.css"}
    out = []
    for route in walk(app.routes):
        if not isinstance(route, APIRoute) or route.path in public:
            continue
        if route.path.startswith(("/admin", "/api/admin")):
            path = re.sub(r"\{(\w+)\}", lambda m: fill[m.group(1)], route.path)
            out += [(m, path) for m in sorted(route.methods or ()) if m != "HEAD"]
    return out


def test_every_admin_route_refuses_a_missing_or_wrong_token(client, app, settings):
    make_study(client, app)
    routes = admin_routes(app)
    paths = {p for _, p in routes}
    assert {
        "/admin",
        "/admin/runs",
        "/admin/studies/demo",
        "/admin/runs/1",
        "/api/admin/runs/1/success.png",
        "/api/admin/studies/demo/export/counts",
        "/api/admin/export/counts",
        "/api/admin/studies",
        "/api/admin/runs",
    } <= paths
    other = create_app(
        Settings(
            database_url=settings.database_url,
            data_dir=settings.data_dir,
            admin_token="test-admin",
            secret_key="another-secret",
        )
    )
    foreign = TestClient(other)  # a cookie signed with another secret key
    assert foreign.post("/admin/login", data={"token": "test-admin"}, follow_redirects=False).status_code == 303
    forged_cookie = foreign.cookies[ADMIN_COOKIE]
    for method, path in routes:
        anon = TestClient(app)
        r = anon.request(method, path)
        assert r.status_code == 401, (method, path, r.status_code)
        r = anon.request(method, path, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 403, (method, path, r.status_code)
        anon.cookies.set(ADMIN_COOKIE, forged_cookie)
        r = anon.request(method, path)
        assert r.status_code in (401, 403), (method, path, r.status_code)  # the JSON API of workers: bearer only
        if path.startswith("/admin") or "/export/" in path or path.endswith(".png"):
            assert r.status_code == 403, (method, path)  # the cookie-aware routes say "wrong"
        if method == "GET":  # and the right token opens them
            assert anon.get(path, headers=ADMIN).status_code in (200, 404), (method, path)


def test_login_cookie_opens_the_admin_area(client, app, settings):
    make_study(client, app)
    browser = TestClient(app)
    r = browser.get("/admin/studies/demo")
    assert r.status_code == 401 and r.headers["content-type"].startswith("text/html")
    assert 'action="/admin/login"' in r.text and 'value="/admin/studies/demo"' in r.text  # the login form
    assert browser.post("/admin/login", data={"token": "nope"}).status_code == 403
    assert browser.post("/admin/login", data={"token": ""}).status_code == 401
    assert ADMIN_COOKIE not in browser.cookies
    r = browser.post(
        "/admin/login", data={"token": "test-admin", "next": "https://evil.example/"}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == "/admin"  # no open redirect
    r = browser.post(
        "/admin/login", data={"token": "test-admin", "next": "/admin/studies/demo"}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == "/admin/studies/demo"
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "path=/" in cookie
    page = browser.get("/admin/studies/demo")
    assert page.status_code == 200 and page.headers["x-frame-options"] == "DENY"
    for pid in ("alice", "bob", "carol", "dave", "erin"):
        assert pid in page.text
    assert "declined" in page.text and "pending" in page.text and ">1.7<" in page.text  # the std of 4, 1, 1
    assert browser.get("/api/admin/studies/demo/export/labels?format=csv").status_code == 200
    assert browser.get("/api/admin/runs").status_code == 401  # the workers' JSON API stays bearer-only
    # the cookie ends with the admin token it was made for; a tampered cookie is refused
    raw = browser.cookies[ADMIN_COOKIE]
    tampered = TestClient(app, cookies={ADMIN_COOKIE: raw[:-2] + ("AA" if raw[-2:] != "AA" else "BB")})
    assert tampered.get("/admin").status_code == 403
    rotated = create_app(settings.model_copy(update={"admin_token": "new-admin"}))
    assert TestClient(rotated, cookies={ADMIN_COOKIE: raw}).get("/admin").status_code == 403
    r = browser.post("/admin/logout", follow_redirects=False)
    assert r.status_code == 303 and ADMIN_COOKIE not in browser.cookies
    assert browser.get("/admin").status_code == 401


def test_runs_show_live_status_and_a_success_curve(client, app):
    runs = make_study(client, app)
    rid = runs["carol"]["run_id"]
    h = {"Authorization": f"Bearer {runs['carol']['token']}"}
    for step, fb, sr in ((500, 0, 0.0), (1000, 2, 0.1), (1500, 2, 0.4), (2000, 4, 0.7)):
        assert (
            client.post(
                f"/api/trainer/runs/{rid}/metrics",
                headers=h,
                json={"step": step, "feedback_used": fb, "success_rate": sr},
            ).status_code
            == 204
        )
    assert (
        client.post(
            f"/api/trainer/runs/{rid}/heartbeat",
            headers=h,
            json={"phase": "training", "step": 2100, "total_steps": 4000, "feedback_used": 4, "last_success": 0.7},
        ).status_code
        == 200
    )
    page = client.get("/admin/runs", headers=ADMIN)
    assert page.status_code == 200 and 'http-equiv="refresh"' in page.text
    row = re.search(rf'<a href="/admin/runs/{rid}">{rid}</a>.*?</tr>', page.text, re.S)
    assert row is not None
    cells = re.sub(r"<[^>]+>", " ", row.group(0))
    for part in ("carol", "running", "training", "2100 / 4000", "4 / 4", "0.70", "w1"):
        assert part in cells, part
    r = client.get(f"/admin/runs/{rid}", headers=ADMIN)
    assert r.status_code == 200 and f"/api/admin/runs/{rid}/success.png" in r.text and "0.40" in r.text
    png = client.get(f"/api/admin/runs/{rid}/success.png", headers=ADMIN)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    assert matplotlib.image.imread(io.BytesIO(png.content), format="png").shape[:2] == (360, 640)
    empty = client.get(f"/api/admin/runs/{runs['alice']['run_id']}/success.png", headers=ADMIN)  # no evaluation yet
    assert empty.status_code == 200 and empty.content[:4] == b"\x89PNG"
    assert client.get("/api/admin/runs/999/success.png", headers=ADMIN).status_code == 404
    assert client.get("/admin/static/admin.css").headers["content-type"].startswith("text/css")


def test_every_export_kind_is_offered_by_the_api_and_the_cli(capsys):
    import typing

    from server.admin import exports
    from server.admin.researcher import ExportKind
    from server.cli import main

    assert typing.get_args(ExportKind) == exports.KINDS
    with pytest.raises(SystemExit) as e:  # argparse refuses a kind it does not offer and lists those it does
        main(["export", "nope"])
    assert e.value.code == 2
    offered = re.search(r"choose from (.*)\)", capsys.readouterr().err)
    assert offered is not None
    assert tuple(k.strip(" '") for k in offered.group(1).split(",")) == exports.KINDS
