"""A simulated study through the whole platform, then released: `prefstudy serve` + `prefstudy worker` on a real
Meta-World env (an oracle-only study, clips = false, as the simulated Table 6 study runs) + `prefstudy
oracle-labeller` with two scripted participants; the worker uploads every queried pair's segments; `prefstudy
release` makes the dataset from the server's database alone. SQLite and PostgreSQL."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.core.all_models import PairSegments, QueryPair
from tests.e2e.test_study_e2e import ROOT, oracle_study
from tests.server.test_release import decoded_text


def test_a_simulated_study_released_from_the_server_alone(db_url, tmp_path):
    with oracle_study(db_url, tmp_path, participants=2, worker_args=("--max-idle-s", "15"), licence="CC0-1.0") as study:
        env = study.env

    # the worker uploaded every queried pair's segments, with the true rewards that sum to the pair's true returns
    engine = create_engine(db_url)
    with Session(engine) as s:
        pairs = s.execute(
            select(QueryPair, PairSegments).outerjoin(
                PairSegments,
                (PairSegments.session_id == QueryPair.session_id) & (PairSegments.position == QueryPair.position),
            )
        ).all()
        assert len(pairs) == 8
        for qp, seg in pairs:
            assert seg is not None and (seg.segment0, seg.segment1) == (qp.segment0, qp.segment1)
            assert (seg.length, seg.obs_dim, seg.act_dim) == (10, 39, 4)
        returns = {qp.id: (qp.true_return0, qp.true_return1) for qp, _ in pairs}
    engine.dispose()

    rel = tmp_path / "release"
    run = subprocess.run([sys.executable, "-m", "prefstudy", "release", "--study", "demo", "--out", str(rel)],
                         env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    assert "prefstudy release: pairs: 8/8" in run.stderr
    labels = subprocess.run([sys.executable, "-m", "prefstudy", "export", "labels", "--study", "demo", "--format",
                             "json"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    exported = json.loads(labels.stdout)["rows"]

    df = pd.read_parquet(rel / "pairs.parquet")
    assert len(df) == len(exported) == 8
    assert list(df.pair_id) == [r["query_id"] for r in exported]
    assert list(df.choice) == [r["choice_meant"] for r in exported]
    assert df.has_segments.all() and (df.segment_length == 10).all()
    for row in df.itertuples():
        for col, dim in (("segment0_obs", 39), ("segment1_obs", 39), ("segment0_act", 4), ("segment1_act", 4)):
            got = np.stack(getattr(row, col))
            assert got.shape == (10, dim) and got.dtype == np.float32 and np.isfinite(got).all()
        # the per-step rewards are the env's: their float32 sum is the true return the worker sent with the pair
        r0, r1 = returns[row.pair_id]
        assert np.float32(np.asarray(row.privileged_reward0, np.float32).sum()) == pytest.approx(r0, rel=1e-6)
        assert np.asarray(row.privileged_reward1).sum() == pytest.approx(row.privileged_return1)
        assert row.privileged_return1 == pytest.approx(r1, rel=1e-5, abs=1e-5)
        # the oracle answers by the true returns: the label is the higher return's segment
        if r0 != r1:
            assert row.y == float(r1 > r0)
    assert df.participant.nunique() == 2 and df.participant.str.fullmatch(r"p-[0-9a-f]{16}").all()
    meta = json.loads((rel / "release.json").read_text())
    assert meta["licence"] == "CC0-1.0" and meta["minari"][0]["episodes"] == len(
        {(r.run_id, s) for r in df.itertuples() for s in (r.segment0_id, r.segment1_id)}
    )
    card = (rel / "README.md").read_text()
    assert "CC0-1.0" in card and "8 labelled pairs (8 with segment arrays; without: 0 not uploaded, 0 with" in card
    # the worker reported its feedback margin with each session (B-Pref's: positive returns on window-open)
    assert df.margin.notna().all() and (df.margin > 0).all()
    for f in rel.rglob("*"):
        if f.is_file():
            data = f.read_bytes()
            assert b"oracle-1" not in data and b"oracle-2" not in data, f  # the labeller's pids
    decoded = decoded_text(rel)  # the cells of every Parquet file (zstd hides strings from a byte scan)
    assert any(p.name == "episodes.parquet" for p in decoded) and len(decoded) == 4
    for f, text in decoded.items():
        assert "oracle-1" not in text and "oracle-2" not in text, f
