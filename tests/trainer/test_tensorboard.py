"""--tensorboard DIR: a tiny real run's event files, read back with tensorboard's own event reader, hold exactly the
values of metrics.csv and feedback.csv; a stopped run resumed (the CSVs truncated to its checkpoint) rewrites them from
the CSVs, never holding a lost row or a row twice; a directory is one run's (another is refused); a failing writer
never ends a run and is closed however the run ends; sweeps and the worker give each run a directory of its own."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from trainer.config import TrainConfig
from trainer.lab.sweep import PlannedRun, SweepOptions, task_config
from trainer.options import parser_for
from trainer.pebble import train
from trainer.rundir import (
    FEEDBACK_COLUMNS,
    METRIC_COLUMNS,
    TB_MARKER,
    CsvLog,
    TensorBoardMirror,
    check_run_dir,
    read_csv,
    scalars,
)
from trainer.study.worker import WorkerConfig

from .test_pebble import tiny


def read_events(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def csv_scalars(path: Path, name: str) -> dict[str, list[tuple[int, float]]]:
    """What the CSV holds, as (step, value) per tag: every number, and each key of an aux_losses JSON."""
    out: dict[str, list[tuple[int, float]]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            step = int(row["step"])
            for col, text in row.items():
                if col == "step" or not text:
                    continue
                if text.startswith("{"):
                    for k, v in json.loads(text).items():
                        out.setdefault(f"{name}/{col}/{k}", []).append((step, float(v)))
                    continue
                try:
                    value = float(text)
                except ValueError:
                    continue  # text columns (sampling, loop)
                out.setdefault(f"{name}/{col}", []).append((step, value))
    return out


def assert_same(events: dict[str, list[tuple[int, float]]], want: dict[str, list[tuple[int, float]]]) -> None:
    assert sorted(events) == sorted(want)
    for tag, rows in want.items():
        got = events[tag]
        assert [s for s, _ in got] == [s for s, _ in rows], tag
        # event files store float32: the CSV's value, rounded to float32
        assert [v for _, v in got] == [float(np.float32(v)) for _, v in rows], tag


def stop_at(step: int):
    """A stop= callback ending the run when it polls at env step ``step`` (train polls once per step, from 0)."""
    calls = iter(range(10**9))
    return lambda: next(calls) >= step


def test_event_files_hold_the_csv_values_and_follow_a_resume(tmp_path):
    """Stopped at step 1100 (its last checkpoint at 1000, before that step's evaluation and session), then resumed:
    the resume truncates the CSVs to the checkpoint, and the events, rewritten, hold exactly the CSVs' rows, none
    of the stopped process's rows after the checkpoint (its evaluation at 1000 and 1100, its session at 1000)."""
    tb = tmp_path / "tb"
    run = train(tiny("adloss", tmp_path / "run", tensorboard=str(tb)), stop=stop_at(1100))
    stopped = read_events(tb)
    assert [s for s, _ in stopped["metrics/success_rate"]] == [500, 1000, 1100]
    assert [s for s, _ in stopped["feedback/ce_loss"]] == [1000]
    train(tiny("adloss", tmp_path / "run", tensorboard=str(tb), resume=True))
    want = csv_scalars(run / "metrics.csv", "metrics") | csv_scalars(run / "feedback.csv", "feedback")
    events = read_events(tb)
    assert len(list(tb.glob("events.out.tfevents.*"))) == 1
    assert_same(events, want)
    assert [s for s, _ in events["metrics/success_rate"]] == [500, 1000, 1500]  # 1100 is gone, 1000 written once
    assert [s for s, _ in events["feedback/ce_loss"]] == [1000, 1200, 1400]
    assert "feedback/aux_losses/ad" in events and "metrics/critic_loss" in events
    # reopened (a finished run resumed): the events are written again from the CSVs, not added a second time
    train(tiny("adloss", tmp_path / "run", tensorboard=str(tb), resume=True))
    assert len(list(tb.glob("events.out.tfevents.*"))) == 1
    assert_same(read_events(tb), want)


def logs_in(d: Path) -> dict[str, CsvLog]:
    d.mkdir(parents=True, exist_ok=True)
    return {
        "metrics": CsvLog(d / "metrics.csv", METRIC_COLUMNS),
        "feedback": CsvLog(d / "feedback.csv", FEEDBACK_COLUMNS),
    }


def test_a_tensorboard_directory_of_another_run_is_refused(tmp_path):
    """--tensorboard DIR is one run's: another run given the same DIR is refused (exit 2, a clear line) and the first
    run's event files stay; so is a DIR with prefstudy event files of an unknown run. The same run reopens it."""
    tb = tmp_path / "tb"
    mirror = TensorBoardMirror(tb, logs_in(tmp_path / "a"), tmp_path / "a")
    mirror.logs["metrics"].write({"step": 10, "success_rate": 50.0})
    mirror.close()
    files = sorted(tb.glob("events.out.tfevents.*"))
    assert len(files) == 1 and json.loads((tb / TB_MARKER).read_text()) == {"run_dir": str((tmp_path / "a").resolve())}
    with pytest.raises(ValueError, match=r"holds the event files of the run .*/a; give this run"):
        check_run_dir(TrainConfig(out=str(tmp_path / "b"), tensorboard=str(tb)), None)
    check_run_dir(TrainConfig(out=str(tmp_path / "a"), tensorboard=str(tb)), None)  # its own: fine
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy", "train", "--out", str(tmp_path / "b"), "--tensorboard", str(tb)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 2 and "prefstudy train: error: --tensorboard" in r.stderr and "holds the event" in r.stderr
    assert sorted(tb.glob("events.out.tfevents.*")) == files and not (tmp_path / "b").exists()
    assert read_events(tb) == {"metrics/success_rate": [(10, 50.0)]}
    (tb / TB_MARKER).unlink()  # event files of prefstudy without a marker: an unknown run's, refused too
    with pytest.raises(ValueError, match="event files without"):
        check_run_dir(TrainConfig(out=str(tmp_path / "a"), tensorboard=str(tb)), None)


def test_a_failing_event_write_warns_and_the_run_goes_on(tmp_path):
    """An event write that raises (a full disk) does not reach the training loop: a warning, the mirror off, the CSV
    row written, and the next rows written to the CSV without a call to the broken writer."""
    logs = logs_in(tmp_path / "run")
    mirror = TensorBoardMirror(tmp_path / "tb", logs, tmp_path / "run")
    calls = []

    def broken(*args, **kwargs):
        calls.append(args)
        raise OSError(28, "No space left on device")

    mirror.writer.add_scalar = broken
    with pytest.warns(RuntimeWarning, match="No space left on device.*TensorBoard logging is off"):
        logs["metrics"].write({"step": 10, "success_rate": 50.0})
    logs["metrics"].write({"step": 20, "success_rate": 60.0})
    logs["feedback"].write({"step": 20, "round": 1})
    assert len(calls) == 1 and logs["metrics"].on_row is None and logs["feedback"].on_row is None
    assert [r["step"] for r in read_csv(tmp_path / "run/metrics.csv")] == ["10", "20"]
    mirror.close()


def test_the_event_writer_is_closed_when_a_run_fails(tmp_path, monkeypatch):
    closed = []
    monkeypatch.setattr(TensorBoardMirror, "close", lambda self: closed.append(self))

    def boom() -> bool:
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        train(tiny("pebble", tmp_path / "run", tensorboard=str(tmp_path / "tb")), stop=boom)
    assert len(closed) == 1


def test_csv_cells_as_scalars():
    assert scalars("metrics/success_rate", "40") == [("metrics/success_rate", 40.0)]
    assert scalars("metrics/ce_loss", "") == []
    assert scalars("feedback/sampling", "disagreement") == []
    assert scalars("feedback/aux_losses", '{"ad": 0.25, "surf": 1}') == [
        ("feedback/aux_losses/ad", 0.25),
        ("feedback/aux_losses/surf", 1.0),
    ]


def test_train_sweeps_and_the_worker_take_the_option(tmp_path):
    ns = parser_for(TrainConfig, "prefstudy train").parse_args(["--tensorboard", str(tmp_path)])
    assert ns.tensorboard == str(tmp_path)
    assert parser_for(WorkerConfig, "prefstudy worker").parse_args(["--tensorboard", "tb"]).tensorboard == "tb"
    run = PlannedRun("window-open/adloss/seed0", "window-open", "adloss", {"algo": "adloss", "tensorboard": None})
    assert task_config(run, SweepOptions(tensorboard=str(tmp_path)))["tensorboard"] == str(
        tmp_path / "window-open/adloss/seed0"
    )
    assert task_config(run, SweepOptions())["tensorboard"] is None
