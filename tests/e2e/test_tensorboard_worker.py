"""`prefstudy worker --tensorboard DIR`: a real worker trains a study's run (an oracle-only study, no rendering) and
writes that run's TensorBoard events into DIR/run-<id>, holding the values of the run directory's CSVs."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.core.all_models import Run
from tests.e2e.test_study_e2e import ROOT, TINY, serve, start, stop_all
from tests.server.conftest import study_body
from tests.trainer.test_tensorboard import assert_same, csv_scalars, read_events


def test_the_worker_writes_each_runs_events(db_url, tmp_path):
    if not db_url.startswith("sqlite"):
        pytest.skip("the worker's side does not depend on the database; SQLite is enough")
    server, base, env = serve(db_url, tmp_path, lease_s=10)
    procs = [server]
    tb = tmp_path / "tb"
    try:
        body = study_body(feedback_budget=4, queries_per_session=2, feedback_every=500, segment_length=10, steps=3000,
                          trainer_options=TINY, clips=False)  # fmt: skip
        r = httpx.post(f"{base}/api/admin/studies", headers={"Authorization": "Bearer dev-admin-token"}, json=body)
        assert r.status_code == 201, r.text
        procs.append(start(["worker", "--server", base, "--data-dir", str(tmp_path / "worker"), "--poll-s", "0.3",
                            "--once", "--tensorboard", str(tb)], env, tmp_path / "w.log"))  # fmt: skip
        out = subprocess.run(
            [sys.executable, "-m", "prefstudy", "oracle-labeller", "--server", base, "--study", "demo",
             "--participants", "1", "--timeout-s", "300"], env=env, cwd=ROOT, capture_output=True, text=True,
            timeout=360,
        )  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr + (tmp_path / "w.log").read_text()
        assert procs[1].wait(timeout=60) == 0
        engine = create_engine(db_url)
        with Session(engine) as s:
            (run,) = s.scalars(select(Run)).all()
        engine.dispose()
    finally:
        stop_all(procs)
    run_dir = tmp_path / "worker" / "runs" / f"run-{run.id}"
    want = csv_scalars(run_dir / "metrics.csv", "metrics") | csv_scalars(run_dir / "feedback.csv", "feedback")
    assert [p.name for p in tb.iterdir()] == [f"run-{run.id}"]
    events = read_events(tb / f"run-{run.id}")
    assert_same(events, want)
    assert len(events["feedback/ce_loss"]) == 2  # the run's two sessions
