"""The whole platform over real HTTP: `prefstudy serve` + two `prefstudy worker`s + `prefstudy oracle-labeller`
with 2 participants on Meta-World window-open with tiny budgets, on SQLite and on PostgreSQL."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.core.all_models import BehaviourClip, Clip, FeedbackSession, Label, Participant, QueryPair, Run
from tests.server.conftest import study_body

ROOT = Path(__file__).resolve().parents[2]
TINY = dict(
    threads=1,
    seed_steps=500,
    pretrain_steps=500,
    eval_every=500,
    eval_episodes=1,
    hidden=32,
    depth=2,
    batch_size=32,
    reward_epochs=2,
    ad_batch=32,
    reset_updates=5,
    checkpoint_every=500,
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "prefstudy", *args], env=env, cwd=ROOT, stdout=log.open("w"), stderr=subprocess.STDOUT
    )


def serve(
    db_url: str, tmp_path: Path, lease_s: float, port: int | None = None
) -> tuple[subprocess.Popen, str, dict[str, str]]:
    """`prefstudy serve` on a (free) loopback port, once /healthz answers: (process, base URL, its environment)."""
    port = port or free_port()
    env = {
        **os.environ,
        "PREFSTUDY_DATABASE_URL": db_url,
        "PREFSTUDY_DATA_DIR": str(tmp_path / "server"),
        "PREFSTUDY_LEASE_SECONDS": str(lease_s),
        "PYTHONPATH": str(ROOT),
    }
    proc = start(["serve", "--port", str(port)], env, tmp_path / f"server-{time.monotonic_ns()}.log")
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return proc, base, env
        except httpx.TransportError:
            pass
        assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "server.log").read_text()
        time.sleep(0.2)


@pytest.fixture
def platform(db_url, tmp_path):
    server, base, env = serve(db_url, tmp_path, lease_s=10)
    procs = [server]
    r = httpx.post(
        f"{base}/api/admin/studies",
        headers={"Authorization": "Bearer dev-admin-token"},
        json=study_body(
            feedback_budget=4,
            queries_per_session=2,
            feedback_every=500,
            segment_length=10,
            steps=3000,
            trainer_options=TINY,
        ),
    )
    assert r.status_code == 201, r.text
    for w in range(2):
        procs.append(
            start(
                [
                    "worker",
                    "--server",
                    base,
                    "--data-dir",
                    str(tmp_path / "worker"),
                    "--worker-id",
                    f"w{w}",
                    "--render-width",
                    "64",
                    "--render-height",
                    "64",
                    "--render-workers",
                    "1",
                    "--poll-s",
                    "0.5",
                    "--max-idle-s",
                    "120",
                ],
                env,
                tmp_path / f"worker{w}.log",
            )
        )
    yield base, env, tmp_path
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


def test_two_participants_label_through_the_platform(platform, db_url):
    base, env, tmp = platform
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "prefstudy",
            "oracle-labeller",
            "--server",
            base,
            "--study",
            "demo",
            "--participants",
            "2",
            "--first",
            "3",  # plays oracle-3 and oracle-4
            "--timeout-s",
            "400",
        ],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=480,
    )
    logs = "\n".join((tmp / f).read_text() for f in ("worker0.log", "worker1.log") if (tmp / f).exists())
    assert out.returncode == 0, out.stdout + out.stderr + logs
    assert "oracle-3: 4 labels over 2 sessions (finished)" in out.stdout
    assert "oracle-4: 4 labels over 2 sessions (finished)" in out.stdout
    engine = create_engine(db_url)
    with Session(engine) as s:
        runs = s.scalars(select(Run).order_by(Run.id)).all()
        assert len(runs) == 2
        for run in runs:
            assert run.status == "finished" and run.phase == "budget" and run.feedback_used == 4
            p = s.get(Participant, run.participant_id)
            assert p.finish_reason == "budget" and p.consent_at is not None
            assert p.external_id in ("oracle-3", "oracle-4")
            db_labels = {
                (fs.index, qp.position, qp.segment0, qp.segment1): lab.y
                for lab, qp, fs in s.execute(
                    select(Label, QueryPair, FeedbackSession)
                    .join(QueryPair, QueryPair.id == Label.query_id)
                    .join(FeedbackSession, FeedbackSession.id == QueryPair.session_id)
                    .where(QueryPair.run_id == run.id)
                )
            }
            assert len(db_labels) == 4
            # the end page of every session had the agent's recent behaviour to show: the worker uploads those clips
            # before the session's last pair, so they are there before the session can be fully labelled
            for fs in s.scalars(select(FeedbackSession).where(FeedbackSession.run_id == run.id)):
                shown = s.execute(
                    select(BehaviourClip.success, Clip.created_at)
                    .join(Clip, Clip.sha256 == BehaviourClip.clip)
                    .where(BehaviourClip.session_id == fs.id)
                ).all()
                assert len(shown) == 2 and all(success in (0.0, 1.0) for success, _ in shown), shown
                assert fs.completed_at is not None and all(t <= fs.completed_at for _, t in shown)
            # the labels the worker trained on, session by session, with the same segments
            with (tmp / "worker" / "runs" / f"run-{run.id}" / "queries.csv").open() as f:
                trained = {
                    (int(r["round"]), int(r["position"]), r["segment0"], r["segment1"]): float(r["label"])
                    for r in csv.DictReader(f)
                }
            assert trained == db_labels
    engine.dispose()


def test_killed_worker_is_replaced_and_the_run_resumes_without_a_gap(db_url, tmp_path):
    """kill -9 a worker while its participant labels; after the lease expires a second worker claims the run,
    resumes from the checkpoint and the run finishes: every session once, every label the one the participant gave."""
    if not db_url.startswith("sqlite"):
        pytest.skip("the PostgreSQL path is covered by the main end-to-end test")
    server, base, env = serve(db_url, tmp_path, lease_s=4)
    procs = [server]
    try:
        r = httpx.post(f"{base}/api/admin/studies", headers={"Authorization": "Bearer dev-admin-token"},
                       json=study_body(feedback_budget=6, queries_per_session=2, feedback_every=500, segment_length=10,
                                       steps=4000, trainer_options=TINY))  # fmt: skip
        assert r.status_code == 201
        wargs = ["--server", base, "--data-dir", str(tmp_path / "worker"), "--render-width", "64", "--render-height",
                 "64", "--render-workers", "1", "--poll-s", "0.3", "--once"]  # fmt: skip
        first = start(["worker", *wargs, "--worker-id", "first"], env, tmp_path / "w1.log")
        procs.append(first)
        labeller = subprocess.Popen(
            [sys.executable, "-m", "prefstudy", "oracle-labeller", "--server", base, "--study", "demo",
             "--participants", "1", "--timeout-s", "400"], env=env, cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        procs.append(labeller)
        engine = create_engine(db_url)
        # wait until the first session is answered and the worker is training towards the second one
        deadline = time.monotonic() + 300
        while True:
            with Session(engine) as s:
                n = len(s.scalars(select(Label)).all())
            if n >= 2:
                break
            assert time.monotonic() < deadline, (tmp_path / "w1.log").read_text()
            time.sleep(0.2)
        first.kill()  # kill -9: no goodbye, the lease just stops being renewed
        first.wait()
        second = start(["worker", *wargs, "--worker-id", "second"], env, tmp_path / "w2.log")
        procs.append(second)
        out, _ = labeller.communicate(timeout=400)
        assert labeller.returncode == 0, out + (tmp_path / "w2.log").read_text()
        assert second.wait(timeout=120) == 0
        with Session(engine) as s:
            (run,) = s.scalars(select(Run)).all()
            assert run.status == "finished" and run.feedback_used == 6 and run.claims == 2 and run.worker_id == "second"
            sessions = s.scalars(select(FeedbackSession).order_by(FeedbackSession.index)).all()
            assert [fs.index for fs in sessions] == [0, 1, 2]  # no gap, no repeat
            db_labels = {(fs.index, qp.position, qp.segment0, qp.segment1): lab.y for lab, qp, fs in s.execute(
                select(Label, QueryPair, FeedbackSession).join(QueryPair, QueryPair.id == Label.query_id)
                .join(FeedbackSession, FeedbackSession.id == QueryPair.session_id))}  # fmt: skip
        engine.dispose()
        assert len(db_labels) == 6
        with (tmp_path / "worker" / "runs" / f"run-{run.id}" / "queries.csv").open() as f:
            trained = {(int(r["round"]), int(r["position"]), r["segment0"], r["segment1"]): float(r["label"])
                       for r in csv.DictReader(f)}  # fmt: skip
        assert trained == db_labels
        assert "resume=True" in (tmp_path / "w2.log").read_text()
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
