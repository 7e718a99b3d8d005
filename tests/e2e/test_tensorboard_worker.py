"""`prefstudy worker --tensorboard DIR`: a real worker trains a study's run (an oracle-only study, no rendering) and
writes that run's TensorBoard events into DIR/run-<id>, holding the values of the run directory's CSVs."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.core.all_models import Run
from tests.e2e.test_study_e2e import oracle_study
from tests.trainer.test_tensorboard import assert_same, csv_scalars, read_events


def test_the_worker_writes_each_runs_events(db_url, tmp_path):
    if not db_url.startswith("sqlite"):
        pytest.skip("the worker's side does not depend on the database; SQLite is enough")
    tb = tmp_path / "tb"
    with oracle_study(db_url, tmp_path, worker_args=("--once", "--tensorboard", str(tb))):
        engine = create_engine(db_url)
        with Session(engine) as s:
            (run,) = s.scalars(select(Run)).all()
        engine.dispose()
    run_dir = tmp_path / "worker" / "runs" / f"run-{run.id}"
    want = csv_scalars(run_dir / "metrics.csv", "metrics") | csv_scalars(run_dir / "feedback.csv", "feedback")
    assert [p.name for p in tb.iterdir()] == [f"run-{run.id}"]
    events = read_events(tb / f"run-{run.id}")
    assert_same(events, want)
    assert len(events["feedback/ce_loss"]) == 2  # the run's two sessions
