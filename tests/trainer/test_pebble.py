"""Tiny real runs of every algorithm on Meta-World: feedback is asked for and used, seeds fix the metrics, a
killed run resumes with the same counts, bad configs are refused."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from trainer.config import TrainConfig, resolve
from trainer.pebble import train


def tiny(algo: str, out: Path, **kw) -> TrainConfig:
    base = dict(
        algo=algo,
        env="metaworld/window-open",
        steps=1500,
        seed_steps=500,
        pretrain_steps=500,
        feedback_every=200,
        queries_per_session=5,
        feedback_budget=13,
        eval_every=500,
        eval_episodes=1,
        hidden=32,
        depth=2,
        batch_size=32,
        segment_length=10,
        reward_epochs=2,
        ad_batch=32,
        reset_updates=5,
        checkpoint_every=500,
        progress=False,
        out=str(out),
        seed=3,
        threads=1,
    )
    base.update(kw)
    return TrainConfig(**base)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo", ["sac", "pebble", "adloss"])
def test_tiny_run_asks_for_and_uses_feedback(algo, tmp_path):
    run = train(tiny(algo, tmp_path / algo))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == algo and cfg["lambda_ad"] == 20.0
    m = rows(run / "metrics.csv")
    assert [int(r["step"]) for r in m] == [500, 1000, 1500]
    assert (run / "checkpoint.pt").exists()
    if algo == "sac":
        assert all(r["feedback_used"] == "0" for r in m)
        assert not rows(run / "feedback.csv")
        return
    fb = rows(run / "feedback.csv")
    # first session at seed + pretrain = 1000 (uniform), then every 200 steps until the budget of 13 is spent;
    # the last session is cut to fit (3 queries)
    assert [(int(r["step"]), r["sampling"], int(r["queries"]), int(r["feedback_used"])) for r in fb] == [
        (1000, "uniform", 5, 5),
        (1200, "disagreement", 5, 10),
        (1400, "disagreement", 3, 13),
    ]
    assert int(m[-1]["feedback_used"]) == 13 and int(m[-1]["labels"]) == 13
    assert float(m[-1]["reward_accuracy"]) >= 0
    if algo == "adloss":
        assert all(json.loads(r["aux_losses"])["ad"] > 0 for r in fb)
    else:
        assert all("ad" not in json.loads(r["aux_losses"]) for r in fb)


def test_same_seed_same_metrics(tmp_path):
    a = train(tiny("adloss", tmp_path / "a", steps=1250))
    b = train(tiny("adloss", tmp_path / "b", steps=1250))
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()
    assert (a / "feedback.csv").read_text() == (b / "feedback.csv").read_text()


def test_killed_run_resumes_with_the_same_counts(tmp_path):
    ref = train(tiny("pebble", tmp_path / "ref", steps=2000))
    out = tmp_path / "killed"
    cfg = tiny("pebble", out, steps=2000)
    args = [sys.executable, "-m", "prefstudy", "train"]
    for k, v in vars(cfg).items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            args.append(flag if v else "--no-" + flag[2:])
        elif v is not None:
            args += [flag, str(v)]
    proc = subprocess.Popen(
        args,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    # kill -9 once a checkpoint past the first feedback session exists, mid-way through the run
    deadline = time.time() + 120
    while time.time() < deadline:
        fb = out / "feedback.csv"
        if (out / "checkpoint.pt").exists() and fb.exists() and len(rows(fb)) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(rows(out / "metrics.csv")) < 4  # it really was cut short
    train(replace(cfg, resume=True))
    # the same evaluations, feedback sessions and counts as the uninterrupted run
    assert (out / "feedback.csv").read_text() == (ref / "feedback.csv").read_text()
    assert (out / "metrics.csv").read_text() == (ref / "metrics.csv").read_text()


def test_bad_config_is_refused_with_reasons():
    with pytest.raises(ValueError, match="--algo must be one of sac, pebble, adloss"):
        resolve(TrainConfig(algo="ppo"))
    with pytest.raises(ValueError, match="--teacher must be one of"):
        resolve(TrainConfig(teacher="wizard"))
    with pytest.raises(ValueError, match="unknown env id"):
        resolve(TrainConfig(env="atari/pong"))
    with pytest.raises(ValueError, match="leave no steps"):
        resolve(TrainConfig(steps=5000))
    c = resolve(TrainConfig(env="dmc/quadruped-lift-front-right-leg"))
    assert (c.hidden, c.depth, c.batch_size, c.lr, c.feedback_every) == (1024, 2, 1024, 1e-4, 30000)


def test_cli_reports_bad_input(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy", "train", "--algo", "ppo", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 2 and "--algo must be one of" in r.stderr
    assert not (tmp_path / "config.json").exists()


def test_resume_with_options_the_checkpoint_cannot_take_is_refused_naming_them(tmp_path):
    """A resume that changes what the checkpoint's arrays were built from (segment length, widths), or leaves it too
    small a budget or too few steps, is refused before anything is restored, naming the options and the values to
    use; the run directory is left as it was, and the run still resumes with its own options."""
    out = tmp_path / "run"
    cfg = tiny("pebble", out, steps=2000)
    train(cfg)  # checkpointed at its end, step 2000, with the budget's 13 labels (5 + 5 + 3 from the first sessions)
    before = {f: (out / f).read_bytes() for f in ("config.json", "metrics.csv", "feedback.csv", "checkpoint.pt")}
    cases = [
        (dict(segment_length=12), r"--resume: .* was trained with --segment-length 10 \(now 12\); "),
        (dict(hidden=64, depth=3), r"with --hidden 32 \(now 64\), --depth 2 \(now 3\); "),
        (dict(algo="adloss"), r"with --algo pebble \(now adloss\); "),
        (dict(feedback_budget=4), r"holds 13 labels, more than --feedback-budget allows \(4\): .*at least 13$"),
        (dict(steps=1500), r"is at env step 2000, past --steps 1500: resume with --steps of at least 2000$"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            train(replace(cfg, resume=True, **change))
        assert {f: (out / f).read_bytes() for f in before} == before
    train(replace(cfg, resume=True, steps=2200, feedback_budget=20))  # what may change on a resume
    assert json.loads((out / "config.json").read_text())["steps"] == 2200
