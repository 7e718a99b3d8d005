"""``prefstudy plot`` on tiny real run directories (two seeds of PEBBLE), and the seed statistics by hand on run
directories written here."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from prefstudy.cli import main
from tests.trainer.test_pebble import tiny
from trainer.lab.plot import count_lines, load_run, over_feedback, over_steps, plot_runs
from trainer.pebble import train
from trainer.rundir import METRIC_COLUMNS

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("runs")
    return [
        train(tiny("pebble", root / f"pebble-s{seed}", seed=seed, threads=1, steps=1400, eval_every=200))
        for seed in (1, 2)
    ]


def labels(ax) -> list[str]:
    return [line.get_label() for line in ax.get_lines() if not line.get_label().startswith("_")]


def test_plot_two_real_seeds_writes_a_png_with_one_line_per_algorithm(two_seeds, tmp_path, capsys):
    out = tmp_path / "curves.png"
    assert main(["plot", *map(str, two_seeds), "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert out.read_bytes()[:8] == PNG
    h, w = matplotlib.image.imread(out).shape[:2]
    assert w > h > 100  # two panels side by side

    fig = plot_runs(two_seeds)  # the figure the command saved
    steps_ax, feedback_ax = fig.axes
    assert count_lines(fig) == [1, 1]  # two seeds of one algorithm: one line per panel
    assert labels(steps_ax) == labels(feedback_ax) == ["PEBBLE (2 seeds)"]
    assert steps_ax.get_xlabel() == "environment steps" and feedback_ax.get_xlabel() == "feedback used (queries)"
    assert steps_ax.get_title() == "window-open / 13 feedback"
    assert steps_ax.collections and feedback_ax.collections  # the shaded standard deviation
    # the steps line is the mean over the seeds of their evaluations
    runs = [load_run(d) for d in two_seeds]
    x, y = steps_ax.get_lines()[0].get_data()
    assert list(x) == [200, 400, 600, 800, 1000, 1200, 1400]
    assert np.allclose(y, (runs[0].value + runs[1].value) / 2)
    # feedback: 0 before the first session (step 1000), then 5 and 10 queries
    assert list(feedback_ax.get_lines()[0].get_xdata()) == [0, 5, 10]

    one = tmp_path / "returns.png"
    assert main(["plot", *map(str, two_seeds), "--out", str(one), "--x", "steps", "--metric", "true_return"]) == 0
    fig = plot_runs(two_seeds, x="steps", metric="true_return")
    assert count_lines(fig) == [1] and fig.axes[0].get_ylabel() == "return (true reward)"
    assert main(["plot", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]) == 2
    assert main(["plot", *map(str, two_seeds), "--x", "episodes", "--out", str(tmp_path / "x.png")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def write_run(path: Path, algo: str, seed: int, rows: list[tuple[int, int, float]], budget: int = 20) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(
        json.dumps({"algo": algo, "env": "metaworld/door-open", "seed": seed, "feedback_budget": budget})
    )
    with (path / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        w.writeheader()
        for step, fb, sr in rows:
            w.writerow({"step": step, "feedback_used": fb, "success_rate": sr, "true_return": 10 * sr})
    return path


def test_mean_and_std_over_seeds_by_hand(tmp_path):
    a = write_run(tmp_path / "a", "adloss", 0, [(100, 0, 0.0), (200, 10, 0.5), (300, 20, 1.0)])
    b = write_run(tmp_path / "b", "adloss", 1, [(100, 0, 0.2), (200, 10, 0.3), (300, 20, 0.6)])
    sac = write_run(tmp_path / "sac", "sac", 0, [(100, 0, 0.1), (200, 0, 0.9)])
    # mean of (0, .2), (.5, .3), (1, .6) = .1, .4, .8; sample std of two values is |a - b| / sqrt(2)
    curve = over_steps([load_run(a), load_run(b)])
    assert list(curve.x) == [100, 200, 300] and np.allclose(curve.mean, [0.1, 0.4, 0.8])
    assert np.allclose(curve.std, np.array([0.2, 0.2, 0.4]) / np.sqrt(2)) and curve.seeds == 2
    # a seed that stops early: linear interpolation inside its range, no band where one seed is left
    c = write_run(tmp_path / "c", "adloss", 2, [(100, 0, 0.4), (300, 20, 0.0)])
    short = write_run(tmp_path / "short", "adloss", 3, [(100, 0, 0.0), (200, 10, 0.2)])
    curve = over_steps([load_run(c), load_run(short)])
    assert np.allclose(curve.mean, [0.2, (0.2 + 0.2) / 2, 0.0]) and np.isnan(curve.std[2])
    # feedback: the last evaluation at each amount (0 -> .3, 10 -> .5), held until the next amount
    d = write_run(tmp_path / "d", "pebble", 0, [(100, 0, 0.1), (200, 0, 0.3), (300, 10, 0.5)])
    fb = over_feedback([load_run(d)])
    assert fb is not None and list(fb.x) == [0, 10] and np.allclose(fb.mean, [0.3, 0.5]) and np.isnan(fb.std).all()
    assert over_feedback([load_run(sac)]) is None  # SAC uses no feedback

    fig = plot_runs([a, b, sac])
    assert count_lines(fig) == [2, 1]  # steps: ADLoss and SAC; feedback: ADLoss only
    assert labels(fig.axes[0]) == ["ADLoss (2 seeds)", "SAC (1 seed)"]
    fig = plot_runs([a, b, sac, d])  # same env: one row; four dirs, three algorithms
    assert count_lines(fig) == [3, 2]
    assert fig.axes[0].get_title() == "door-open / 20 feedback"
