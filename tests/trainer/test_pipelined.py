"""The pipelined loop with a teacher that answers later (people, here scripted with a delay): the agent trains on
while a session is open, the schedule and the cap on running ahead hold, and every label is learned from once.
Also the device option: cpu and auto are the same run on a machine without CUDA, and cuda is refused up front."""

import csv
import itertools
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.trainer.test_pebble import tiny as pebble_tiny
from trainer.config import TrainConfig, resolve
from trainer.pebble import train
from trainer.queries import QuerySession
from trainer.teachers import AsyncTeacher, TeacherAnswer, make_teacher

T = 500  # Meta-World episode length: with people, sessions start at episode ends


class DelayedPeople:
    """An :class:`AsyncTeacher` whose answers (the oracle's) arrive ``delay_s`` seconds after a session is asked."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.oracle = make_teacher("oracle", np.random.default_rng(0))
        self.submitted: list[tuple[int, int]] = []
        self.collected: list[int] = []
        self.trained_calls: list[dict] = []
        self.threads: set[str] = set()

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        return None

    def submit(self, session: QuerySession) -> None:
        self.submitted.append((session.index, session.step))
        self.threads.add(threading.current_thread().name)
        self._asked_at = time.monotonic()

    def collect(self, session: QuerySession) -> TeacherAnswer:
        time.sleep(max(0.0, self._asked_at + self.delay_s - time.monotonic()))
        self.collected.append(session.index)
        return self.oracle.label(session.pairs.seg0.true_reward, session.pairs.seg1.true_reward)

    def trained(self, session: QuerySession, **steps: int | str) -> None:
        self.trained_calls.append({"index": session.index, **steps})


def tiny(out: Path, **kw) -> TrainConfig:
    """test_pebble's tiny ADLoss run, with sessions at episode ends (as with people) and the pipelined loop."""
    base = dict(steps=3000, feedback_every=T, feedback_budget=15, eval_every=1000, loop="pipelined")
    return pebble_tiny("adloss", out, **{**base, **kw})


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_delayed_people_satisfy_the_async_protocol():
    assert isinstance(DelayedPeople(0.0), AsyncTeacher)


def test_pipelined_agent_trains_while_a_session_is_open(tmp_path):
    people = DelayedPeople(delay_s=0.6)
    run = train(tiny(tmp_path / "run"), teacher=people)
    fb = rows(run / "feedback.csv")
    asked = [int(r["asked_step"]) for r in fb]
    answered = [int(r["answered_step"]) for r in fb]
    trained = [int(r["trained_step"]) for r in fb]
    assert {r["loop"] for r in fb} == {"pipelined"}
    # the paper's schedule: the first session ends pre-training, then one is due every K steps after the last ask
    assert asked[0] == 1000 and all(a % T == 0 for a in asked)
    assert all(b - a >= T for a, b in itertools.pairwise(asked))
    # the agent kept stepping while each session was open, within the cap (max_steps_ahead = K by default)
    assert all(an > a for a, an in zip(asked, answered, strict=True)), (asked, answered)
    assert all(a <= an <= tr <= a + T for a, an, tr in zip(asked, answered, trained, strict=True))
    # uploads and waits ran off the training thread
    assert people.threads and threading.main_thread().name not in people.threads
    # every session asked once, learned from once, and reported once
    assert [i for i, _ in people.submitted] == list(range(len(fb))) == people.collected
    assert [c["index"] for c in people.trained_calls] == list(range(len(fb)))
    q = rows(run / "queries.csv")
    assert len(q) == int(fb[-1]["feedback_used"]) == 15
    assert sorted({int(r["round"]) for r in q}) == list(range(len(fb)))


def test_agent_waits_at_the_cap_for_a_slow_participant(tmp_path):
    people = DelayedPeople(delay_s=2.5)
    run = train(tiny(tmp_path / "run", steps=2000, max_steps_ahead=100), teacher=people)
    fb = rows(run / "feedback.csv")
    assert len(fb) >= 2
    for r in fb:
        # the agent ran exactly max_steps_ahead steps past the ask, then waited for the labels
        assert int(r["answered_step"]) == int(r["trained_step"]) == int(r["asked_step"]) + 100, r


def test_synchronous_loop_stops_the_agent_while_people_label(tmp_path):
    people = DelayedPeople(delay_s=0.2)
    run = train(tiny(tmp_path / "run", steps=2000, loop="synchronous"), teacher=people)
    fb = rows(run / "feedback.csv")
    assert {r["loop"] for r in fb} == {"synchronous"}
    for r in fb:
        assert r["asked_step"] == r["answered_step"] == r["trained_step"] == r["step"]


def test_device_cpu_and_auto_give_identical_metrics(tmp_path):
    common = dict(loop="synchronous", steps=1500, feedback_budget=10)
    a = train(tiny(tmp_path / "cpu", device="cpu", **common))
    b = train(tiny(tmp_path / "auto", device="auto", **common))
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()
    assert (a / "feedback.csv").read_text() == (b / "feedback.csv").read_text()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA")
def test_device_cuda_without_a_gpu_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="--device cuda: no CUDA device"):
        resolve(TrainConfig(device="cuda"))
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy", "train", "--device", "cuda", "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 2 and "prefstudy train: error: --device cuda" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "run").exists()


def test_refusals_are_one_line_not_a_traceback(tmp_path):
    """A value only the run's set-up can refuse (pre-training shorter than an episode) is one line, exit 2."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "prefstudy",
            "train",
            "--seed-steps",
            "100",
            "--pretrain-steps",
            "100",
            "--steps",
            "1000",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("prefstudy train: error: --seed-steps + --pretrain-steps (200) must cover")
    assert "Traceback" not in r.stderr


def test_a_zero_budget_for_a_preference_algorithm_is_refused():
    with pytest.raises(ValueError, match="--feedback-budget 0 with a preference algorithm"):
        resolve(TrainConfig(algo="pebble", feedback_budget=0))
    resolve(TrainConfig(algo="sac", feedback_budget=0))  # SAC asks nothing
