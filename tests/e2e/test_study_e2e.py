"""The whole platform over real HTTP: `prefstudy serve` + two `prefstudy worker`s + `prefstudy oracle-labeller`
with 2 participants on Meta-World window-open with tiny budgets, on SQLite and on PostgreSQL."""

from __future__ import annotations

import contextlib
import csv
import itertools
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import httpx
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.cli import wait_healthy
from server.core.all_models import (
    BehaviourClip,
    Clip,
    FeedbackSession,
    Label,
    PairSegments,
    Participant,
    QueryPair,
    Run,
)
from tests.server.conftest import study_body

ROOT = Path(__file__).resolve().parents[2]
DEV_WORKER = {"Authorization": "Bearer dev-worker-token"}  # the token a server started without secrets takes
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
    log = tmp_path / f"server-{time.monotonic_ns()}.log"
    proc = start(["serve", "--port", str(port)], env, log)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, proc, timeout_s=60)
    except RuntimeError as e:
        raise AssertionError(f"{e}\n{log.read_text()}") from None
    return proc, base, env


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every process still running, then wait for each (SIGKILL after 20 s)."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


class SimulatedStudy(NamedTuple):
    base: str
    env: dict[str, str]
    """The server's environment (its database and data directory): CLI commands run with it read the same data."""
    stdout: str
    """What `prefstudy oracle-labeller` printed."""


@contextlib.contextmanager
def oracle_study(
    db_url: str, tmp_path: Path, *, participants: int = 1, worker_args: tuple[str, ...] = ("--once",), **study: object
) -> Iterator[SimulatedStudy]:
    """A simulated study run to its end: `prefstudy serve`, a tiny clip-less study (4 labels, 2 a session, a session
    every 500 steps; ``study`` overrides), one `prefstudy worker` (``worker_args`` added) and `prefstudy
    oracle-labeller` with ``participants``; yields the server's URL and environment and the labeller's stdout once
    the labeller has finished and the worker has exited 0, with the server still up; every process is stopped on
    exit."""
    server, base, env = serve(db_url, tmp_path, lease_s=10)
    procs = [server]
    try:
        tiny = {"feedback_budget": 4, "queries_per_session": 2, "feedback_every": 500, "segment_length": 10,
                "steps": 3000, "trainer_options": TINY, "clips": False}  # fmt: skip
        body = study_body(**(tiny | study))
        r = httpx.post(f"{base}/api/admin/studies", headers={"Authorization": "Bearer dev-admin-token"}, json=body)
        assert r.status_code == 201, r.text
        procs.append(start(["worker", "--server", base, "--data-dir", str(tmp_path / "worker"), "--poll-s", "0.3",
                            *worker_args], env, tmp_path / "w.log"))  # fmt: skip
        timeout_s = 200 + 100 * participants
        out = subprocess.run(
            [sys.executable, "-m", "prefstudy", "oracle-labeller", "--server", base, "--study", "demo",
             "--participants", str(participants), "--timeout-s", str(timeout_s)], env=env, cwd=ROOT,
            capture_output=True, text=True, timeout=timeout_s + 60,
        )  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr + (tmp_path / "w.log").read_text()
        assert procs[1].wait(timeout=90) == 0
        yield SimulatedStudy(base, env, out.stdout)
    finally:
        stop_all(procs)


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
    stop_all(procs)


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
            "--answer-s",
            "0.3,0.6",  # people take a moment per pair: the pipelined agent trains meanwhile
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
            # new studies run the pipelined loop: the agent stepped on while each session was open, within the cap
            # (max_steps_ahead = feedback_every), and the server knows when each session was trained on
            sessions = s.scalars(select(FeedbackSession).where(FeedbackSession.run_id == run.id)).all()
            for fs in sessions:
                assert fs.loop == "pipelined", fs.loop
                assert fs.step < fs.answered_step <= fs.trained_step <= fs.step + 500, vars(fs)
            asked = sorted(fs.step for fs in sessions)
            assert asked[0] == 1000 and all(b - a >= 500 and b % 500 == 0 for a, b in itertools.pairwise(asked))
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
            # the kill lost no pair's segments: each uploaded before its pair, once (issue 18)
            segs = {(sg.session_id, sg.position): (sg.segment0, sg.segment1) for sg in s.scalars(select(PairSegments))}
            assert segs == {
                (qp.session_id, qp.position): (qp.segment0, qp.segment1) for qp in s.scalars(select(QueryPair))
            }
        engine.dispose()
        assert len(db_labels) == 6
        with (tmp_path / "worker" / "runs" / f"run-{run.id}" / "queries.csv").open() as f:
            trained = {(int(r["round"]), int(r["position"]), r["segment0"], r["segment1"]): float(r["label"])
                       for r in csv.DictReader(f)}  # fmt: skip
        assert trained == db_labels
        assert "resume=True" in (tmp_path / "w2.log").read_text()
    finally:
        stop_all(procs)


def test_both_succeed_rule_ends_training_only_when_both_behaviour_clips_reach_the_goal(db_url, tmp_path):
    """The simulated participant's stop rule, over real HTTP with this test as the worker: a session whose
    end page shows one goal-reaching episode of two continues; the next one, where both reach it, completes
    training. The labeller gives 2 + 2 labels and the participant ends with finish_reason 'complete'."""
    if not db_url.startswith("sqlite"):
        pytest.skip("the rule reads the admin API only; one database is enough")
    from tests.server.conftest import fake_mp4
    from trainer.study.labeller import LabellerConfig, run_labeller

    server, base, _ = serve(db_url, tmp_path, lease_s=30)
    try:
        admin = {"Authorization": "Bearer dev-admin-token"}
        body = study_body(feedback_budget=10, queries_per_session=2, feedback_every=500, segment_length=10, steps=9000)
        assert httpx.post(f"{base}/api/admin/studies", headers=admin, json=body).status_code == 201
        cfg = LabellerConfig(server=base, study="demo", stop_rule="both-succeed", timeout_s=120, poll_s=0.1)
        done: list = []
        labeller = threading.Thread(target=lambda: done.extend(run_labeller(cfg)))
        labeller.start()
        with httpx.Client(base_url=base, timeout=30) as w:
            deadline = time.monotonic() + 60
            while (r := w.post("/api/trainer/claim", json={"worker_id": "t"}, headers=DEV_WORKER)).status_code != 200:
                assert time.monotonic() < deadline, r.text  # until the participant has consented
                time.sleep(0.2)
            claim = r.json()
            h, rid = {"Authorization": f"Bearer {claim['token']}"}, claim["run_id"]
            for index, success in enumerate(([1.0, 0.0], [1.0, 1.0])):
                w.post(f"/api/trainer/runs/{rid}/sessions", json={"index": index, "step": 500 * (index + 1),
                       "size": 2}, headers=h).raise_for_status()  # fmt: skip
                clips = []
                for k in range(6):
                    sha, mp4 = fake_mp4(100 * index + k)
                    w.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=mp4, headers=h).raise_for_status()
                    clips.append(sha)
                # as the worker does: the behaviour clips before the session's last pair
                w.post(f"/api/trainer/runs/{rid}/sessions/{index}/pairs", headers=h, json={"position": 0,
                       "segment0": "a", "segment1": "b", "clip0": clips[0], "clip1": clips[1], "true_return0": 1.0,
                       "true_return1": 2.0}).raise_for_status()  # fmt: skip
                w.post(f"/api/trainer/runs/{rid}/sessions/{index}/behaviour", headers=h,
                       json={"clips": clips[4:6], "success": success}).raise_for_status()  # fmt: skip
                w.post(f"/api/trainer/runs/{rid}/sessions/{index}/pairs", headers=h, json={"position": 1,
                       "segment0": "c", "segment1": "d", "clip0": clips[2], "clip1": clips[3], "true_return0": 3.0,
                       "true_return1": 0.0}).raise_for_status()  # fmt: skip
                labels = w.get(f"/api/trainer/runs/{rid}/sessions/{index}/labels", params={"wait": 20}, headers=h)
                assert labels.json()["complete"], labels.text
                deadline = time.monotonic() + 30  # the participant's decision at the session's end
                while (got := w.get(f"/api/trainer/runs/{rid}/sessions/{index}/labels", headers=h).json())[
                    "decision"
                ] is None and not got["participant_finished"]:
                    assert time.monotonic() < deadline, got
                    time.sleep(0.1)
                assert got["decision"] == ("continue" if index == 0 else "complete"), got
        labeller.join(timeout=60)
        assert [(r.labels, r.sessions, r.finish) for r in done] == [(4, 2, "finished")]
        consent = httpx.get(f"{base}/api/admin/studies/demo/export/consent", params={"format": "json"}, headers=admin)
        assert consent.json()["rows"][0]["finish_reason"] == "complete"
    finally:
        server.terminate()
        server.wait(timeout=20)


def test_oracle_only_study_renders_nothing(db_url, tmp_path):
    """A study with clips = false (a simulated study): the worker renders no clip, every pair and end page shows one
    placeholder clip stored once, and the oracle labeller still finishes the run, learning from every label."""
    if not db_url.startswith("sqlite"):
        pytest.skip("the worker's side does not depend on the database; SQLite is enough")
    with oracle_study(db_url, tmp_path) as study:
        assert "oracle-1: 4 labels over 2 sessions (finished)" in study.stdout
        engine = create_engine(db_url)
        with Session(engine) as s:
            (run,) = s.scalars(select(Run)).all()
            assert run.status == "finished" and run.feedback_used == 4
            clips = {sha for pair in s.scalars(select(QueryPair)) for sha in (pair.clip0, pair.clip1)}
            clips |= {b.clip for b in s.scalars(select(BehaviourClip))}
            assert len(clips) == 1 and len(s.scalars(select(Clip)).all()) == 1
            assert {b.success for b in s.scalars(select(BehaviourClip))} <= {0.0, 1.0}
        engine.dispose()
        run_dir = tmp_path / "worker" / "runs" / f"run-{run.id}"
        assert [p.name for p in (run_dir / "clips").iterdir()] == ["placeholder.mp4"]
        with (run_dir / "queries.csv").open() as f:
            assert len(list(csv.DictReader(f))) == 4
