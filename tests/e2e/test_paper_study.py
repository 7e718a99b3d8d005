"""examples/paper-human-study.toml end to end: `prefstudy serve` + two `prefstudy worker`s + `prefstudy
oracle-labeller` with two scripted participants, over the study's window-open arms (PEBBLE and ADLoss, within-subject,
counterbalanced) at tiny budgets, with randomised placement, control pairs and the comprehension check; the counts
export is Table 6 per arm with each participant's control-pair agreement beside their count. SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import re
import subprocess
import sys
from pathlib import Path

import httpx
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.cli import load_study_file
from server.core.all_models import ControlPair, Label, Participant, QueryPair, Run
from tests.e2e.test_study_e2e import ROOT, TINY, serve, start, stop_all

ADMIN = {"Authorization": "Bearer dev-admin-token"}
STUDY_FILE = ROOT / "examples" / "paper-human-study.toml"


def test_every_arm_of_the_paper_study_resolves_to_a_trainer_config(db_url, tmp_path):
    """The file as published: it creates a study, and every arm's claim config is one `prefstudy train` accepts."""
    from fastapi.testclient import TestClient

    from server.core.settings import Settings
    from server.main import create_app

    settings = Settings(
        database_url=db_url, data_dir=tmp_path / "data", admin_token="test-admin", secret_key="test-secret"
    )
    client = TestClient(create_app(settings))
    from server.core.all_models import Study
    from server.runs.service import run_config
    from trainer.config import TrainConfig, resolve
    from trainer.study.worker import TRAIN_FIELDS, WORKER_OPTIONS

    body = load_study_file(STUDY_FILE)
    r = client.post("/api/admin/studies", json=body, headers={"Authorization": "Bearer test-admin"})
    assert r.status_code == 201, r.text
    study = Study(**{k: v for k, v in r.json().items() if k in Study.__table__.columns})
    envs = set()
    for arm in body["arms"]:
        cfg = run_config(study, Run(id=1, arm=arm["name"], sequence=0))
        assert set(cfg) - TRAIN_FIELDS - WORKER_OPTIONS == set(), cfg
        tcfg = resolve(TrainConfig(**cfg))
        assert (tcfg.algo, tcfg.env) == (arm["algo"], arm["env_id"])
        assert (tcfg.feedback_budget, tcfg.queries_per_session) == (
            arm["trainer_options"]["feedback_budget"],
            arm["trainer_options"]["queries_per_session"],
        )
        envs.add(tcfg.env)
    assert envs == {"metaworld/window-open", "metaworld/door-open", "dmc/quadruped-lift-front-right-leg"}


def test_study_check_prints_every_arm_and_create_refuses_an_unknown_env(db_url, tmp_path, capsys, monkeypatch):
    """`prefstudy study check FILE` resolves each arm as a worker would (the trainer's own checks: env ids among
    them) and prints it; a file with an env id no worker has is refused by `study check` and by `study create`
    (which then never opens the database)."""
    from prefstudy.cli import main

    assert main(["study", "check", str(STUDY_FILE)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == [a["name"] for a in load_study_file(STUDY_FILE)["arms"]]
    assert lines[0].startswith("window-open-pebble: pebble on metaworld/window-open, feedback budget 2000, 10 per")
    assert "dmc/quadruped-lift-front-right-leg" in lines[-1] and "feedback every 30000 steps" in lines[-1]

    text = STUDY_FILE.read_text().replace('env_id = "metaworld/door-open"', 'env_id = "metaworld/door-opne"', 1)
    assert text != STUDY_FILE.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert main(["study", "check", str(bad)]) == 1
    out = capsys.readouterr()
    assert "door-open-pebble: error: unknown env id 'metaworld/door-opne'" in out.out
    assert "arm 'door-open-pebble'" in out.err and "window-open-pebble: pebble" in out.out
    db = tmp_path / "never.db"
    monkeypatch.setenv("PREFSTUDY_DATABASE_URL", f"sqlite:///{db}")
    assert main(["study", "create", str(bad)]) == 1
    assert "prefstudy study create:" in capsys.readouterr().err and not db.exists()


def tiny_paper_study() -> dict:
    body = load_study_file(STUDY_FILE)
    arms = [a for a in body["arms"] if a["env_id"] == "metaworld/window-open"]
    assert [a["algo"] for a in arms] == ["pebble", "adloss"]
    for a in arms:
        a["trainer_options"] = {**TINY, "feedback_budget": 4, "queries_per_session": 2, "feedback_every": 500}
        a["gold_margin"] = 0.5
    body.update(
        arms=arms,
        steps=3000,
        segment_length=10,
        feedback_budget=4,
        queries_per_session=2,
        feedback_every=500,
        trainer_options={},
        controls={**body["controls"], "gold_rate": 0.5, "repeat_rate": 0.5, "flag_min_answers": 1},
        require_signed_links=True,
    )
    return body


def test_the_paper_study_runs_end_to_end_and_exports_table6_per_arm(db_url, tmp_path: Path):
    server, base, env = serve(db_url, tmp_path, lease_s=10)
    procs = [server]
    try:
        r = httpx.post(f"{base}/api/admin/studies", headers=ADMIN, json=tiny_paper_study())
        assert r.status_code == 201, r.text
        study_hash = r.json()["definition_hash"]
        wargs = ["--server", base, "--data-dir", str(tmp_path / "worker"), "--render-width", "64",
                 "--render-height", "64", "--render-workers", "1", "--poll-s", "0.5",
                 "--max-idle-s", "120"]  # fmt: skip
        for w in range(2):
            procs.append(start(["worker", *wargs, "--worker-id", f"w{w}"], env, tmp_path / f"worker{w}.log"))
        out = subprocess.run(
            [sys.executable, "-m", "prefstudy", "oracle-labeller", "--server", base, "--study", "paper-human-study",
             "--participants", "2", "--timeout-s", "500"],
            env=env, cwd=ROOT, capture_output=True, text=True, timeout=560,
        )  # fmt: skip
        logs = "\n".join((tmp_path / f).read_text() for f in ("worker0.log", "worker1.log") if (tmp_path / f).exists())
        assert out.returncode == 0, out.stdout + out.stderr + logs
        # each participant trained both arms: 4 labels per arm; the control pairs they answered are counted apart
        printed = {
            m[1]: int(m[2] or 0)
            for m in re.finditer(r"^(oracle-[12]): 8 labels over 4 sessions(?:, (\d+) control pairs)? \(finished\)$",
                                 out.stdout, re.M)
        }  # fmt: skip
        assert set(printed) == {"oracle-1", "oracle-2"}, out.stdout + logs

        engine = create_engine(db_url)
        with Session(engine) as s:
            orders = set()
            for p in s.scalars(select(Participant)):
                assert p.comprehension_passed and p.finish_reason == "budget"
                runs = s.scalars(select(Run).where(Run.participant_id == p.id).order_by(Run.sequence)).all()
                assert [r.arm for r in runs] == p.arm_order and len(runs) == 2
                assert all(r.status == "finished" and r.phase == "budget" and r.feedback_used == 4 for r in runs)
                orders.add(tuple(p.arm_order))
                # the labels each worker trained on are the labels as meant (placement mapped back), pair by pair
                for run in runs:
                    db = {
                        (qp.segment0, qp.segment1): lab.y
                        for lab, qp in s.execute(
                            select(Label, QueryPair)
                            .join(QueryPair, QueryPair.id == Label.query_id)
                            .where(QueryPair.run_id == run.id)
                        )
                    }
                    with (tmp_path / "worker" / "runs" / f"run-{run.id}" / "queries.csv").open() as f:
                        trained = {(r["segment0"], r["segment1"]): float(r["label"]) for r in csv.DictReader(f)}
                    assert trained == db and len(db) == 4
                    # against the truth, not the server's own mapping: the oracle prefers the higher true return
                    truth = [
                        (lab.y, qp.true_return0, qp.true_return1)
                        for lab, qp in s.execute(
                            select(Label, QueryPair)
                            .join(QueryPair, QueryPair.id == Label.query_id)
                            .where(QueryPair.run_id == run.id)
                        )
                    ]
                    for y, r0, r1 in truth:
                        if r0 != r1:
                            assert y == float(r1 > r0), (y, r0, r1)
            assert orders == {
                ("window-open-pebble", "window-open-adloss"),
                ("window-open-adloss", "window-open-pebble"),
            }
            swapped = s.scalars(select(QueryPair.swapped)).all()
            assert any(swapped) and not all(swapped)  # placement was randomised
            n_controls = len(s.scalars(select(ControlPair.id).where(ControlPair.answered_at.is_not(None))).all())
            assert n_controls > 0 and sum(printed.values()) == n_controls
            assert {h for (h,) in s.execute(select(Label.definition_hash))} == {study_hash}
        engine.dispose()

        # Table 6 per arm, each participant's control-pair agreement beside their count
        counts = httpx.get(
            f"{base}/api/admin/studies/paper-human-study/export/counts", params={"format": "json"}, headers=ADMIN
        ).json()
        rows = {r["arm"]: r for r in counts["rows"]}
        assert set(rows) == {"window-open-pebble", "window-open-adloss"}
        for arm, row in rows.items():
            assert (row["env"], row["algo"]) == ("metaworld/window-open", arm.rsplit("-", 1)[1])
            assert row["counts"] == {"oracle-1": 4, "oracle-2": 4} and row["mean"] == 4.0 and row["std"] == 0.0
            for q in row["quality"].values():
                # the oracle answers by the true returns: every gold pair agrees, every repeat is consistent
                assert q["gold_agreement"] in (None, 1.0) and q["consistency"] in (None, 1.0) and not q["flagged"]
        gold = [q["gold_answered"] for row in rows.values() for q in row["quality"].values()]
        assert sum(gold) > 0  # gold pairs were shown and answered, so the 1.0 above was measured
        text = httpx.get(f"{base}/api/admin/studies/paper-human-study/export/counts", headers=ADMIN).text
        header = next(csv.reader(io.StringIO(text)))
        # (the two simulated participants consent at once: their columns come in consent order)
        assert header[:3] == ["env", "algo", "arm"] and header[5:] == ["mean", "std"]
        assert sorted(header[3:5]) == ["oracle-1", "oracle-2"]
        labels = list(
            csv.DictReader(
                io.StringIO(httpx.get(f"{base}/api/admin/studies/paper-human-study/export/labels", headers=ADMIN).text)
            )
        )
        assert len(labels) == 16 and {r["arm"] for r in labels} == set(rows)
        for r in labels:  # what was shown, what was meant, and y (what the trainer read) agree
            flip = {"left": "right", "right": "left"}
            assert r["choice_meant"] == (flip[r["choice"]] if r["swapped"] == "true" else r["choice"])
            assert r["y"] == {"left": "0.0", "right": "1.0"}[r["choice_meant"]]
    finally:
        stop_all(procs)
