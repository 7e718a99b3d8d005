"""prefstudy sweep and prefstudy report: spec checks, run ids, the smoke protocol end to end on a local Ray, and a
sweep killed mid-run that resumes without redoing finished runs."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trainer.lab.report import ReportOptions, RunResult, auc_of, feedback_to_reach, paired_diff, report_command
from trainer.lab.sweep import load_spec, plan

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "bench" / "protocols" / "smoke.toml"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('name = "x"\n', "at least one [[grid]]"),
        ('[[grid]]\nalgo = ["sac"]\nenv = ["metaworld/window-open"]\nseed = [0]\n', "needs a name"),
        (
            'name = "x"\n[[grid]]\nalgo = ["sac"]\nenv = ["metaworld/window-open"]\nseed = [0]\nlr_typo = [1]\n',
            "unknown setting 'lr_typo'",
        ),
        (
            'name = "x"\n[defaults]\nout = "here"\n[[grid]]\nalgo = ["sac"]\nenv = ["metaworld/window-open"]\n'
            "seed = [0]\n",
            "'out' is set by the sweep",
        ),
        ('name = "x"\n[[grid]]\nalgo = ["sac"]\nseed = [0]\n', "no env"),
        ('name = "x"\n[[grid]]\nalgo = []\nenv = ["metaworld/window-open"]\nseed = [0]\n', "algo is an empty list"),
        (
            'name = "x"\nfoo = 1\n[[grid]]\nalgo = ["sac"]\nenv = ["metaworld/window-open"]\nseed = [0]\n',
            "unknown top-level keys",
        ),
        ("name = ", "not valid TOML"),
    ],
)
def test_bad_specs_say_what_is_wrong(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=None) as e:
        plan(load_spec(write(tmp_path, text)), tmp_path / "out")
    assert message in str(e.value)


def test_bad_values_are_refused_at_plan_time(tmp_path: Path) -> None:
    spec = load_spec(
        write(tmp_path, 'name = "x"\n[[grid]]\nalgo = ["pebbel"]\nenv = ["metaworld/window-open"]\nseed = [0]\n')
    )
    with pytest.raises(ValueError, match="run window-open/pebbel/seed0: --algo must be one of"):
        plan(spec, tmp_path / "out")


def test_run_ids_variants_and_dedup(tmp_path: Path) -> None:
    spec = load_spec(
        write(
            tmp_path,
            """
name = "x"
[defaults]
steps = 3000
seed_steps = 500
pretrain_steps = 500
[[grid]]
env = ["metaworld/window-open", "metaworld/drawer-open"]
algo = ["sac", "adloss"]
seed = [0, 1]
[[grid]]
env = ["metaworld/window-open"]
algo = ["adloss"]
ad_target = ["raw", "normalized"]
seed = [0]
[[grid]]
env = ["metaworld/window-open"]
algo = ["adloss", "sac"]
teacher = ["mistake"]
seed = [0]
""",
        )
    )
    runs = plan(spec, tmp_path / "out")
    ids = [r.run_id for r in runs]
    # 8 from the first grid; ad_target=raw is the default and the same run as window-open/adloss/seed0; the mistake
    # oracle does not apply to SAC, so its SAC run is window-open/sac/seed0 again.
    assert len(ids) == len(set(ids)) == 10
    assert "window-open/adloss-ad_target=normalized/seed0" in ids
    assert "window-open/adloss-mistake/seed0" in ids
    assert "window-open/sac-mistake/seed0" not in ids
    assert ids[:6] == sorted(ids[:6], key=lambda i: (i.split("/")[0], i.split("/")[1]))  # seed 0 first
    assert all(r.config["seed"] == 0 for r in runs[:6])
    run = next(r for r in runs if r.run_id == "window-open/adloss-ad_target=normalized/seed0")
    assert run.config["ad_target"] == "normalized" and run.config["steps"] == 3000
    assert run.config["out"] == str(tmp_path / "out" / "runs" / run.run_id)


def test_report_measures_by_hand() -> None:
    step = np.array([1000, 2000, 3000, 4000])
    success = np.array([0.0, 20.0, 60.0, 40.0])
    # trapezoid: (0+20)/2 + (20+60)/2 + (60+40)/2 = 10 + 40 + 50 = 100 per 1000 steps over 3000 steps -> 33.33
    assert auc_of(step, success) == pytest.approx(100 / 3)
    r = RunResult(
        Path("."), "t", "adloss", "adloss", 0, True, 4000, 80, 40.0, 0.0, step, np.array([10, 30, 60, 80]), success
    )
    assert feedback_to_reach(r, 50.0) == 60  # first evaluation at or above 50% is step 3000, after 60 queries
    assert feedback_to_reach(r, 20.0) == 30
    assert feedback_to_reach(r, 61.0) is None


def test_paired_difference_by_hand() -> None:
    # differences 10-5, 20-25, 30-20 = 5, -5, 10: mean 10/3; sample sd sqrt(((5/3)^2 + (25/3)^2 + (20/3)^2) / 2)
    # = sqrt(58.333) = 7.6376; se = 7.6376 / sqrt(3) = 4.4096; t(0.975, df=2) = 4.3027 -> half width 18.973
    p = paired_diff([10.0, 20.0, 30.0], [5.0, 25.0, 20.0])
    assert (p.n, p.ahead) == (3, 2)
    assert p.mean == pytest.approx(10 / 3)
    assert p.low == pytest.approx(10 / 3 - 18.973, abs=1e-3)
    assert p.high == pytest.approx(10 / 3 + 18.973, abs=1e-3)
    one = paired_diff([4.0], [1.0])  # one pair: no interval
    assert (one.n, one.mean, one.ahead) == (1, 3.0, 1) and np.isnan(one.low)


def fake_run(
    d: Path, algo: str, seed: int, rows: list[tuple[int, int, float, float]], steps: int = 4000, **extra: object
) -> None:
    d.mkdir(parents=True)
    cfg = {"algo": algo, "env": "metaworld/window-open", "seed": seed, "steps": steps, **extra}
    (d / "config.json").write_text(json.dumps(cfg))
    lines = ["step,feedback_used,success_rate,true_return", *(f"{a},{b},{c},{e}" for a, b, c, e in rows)]
    (d / "metrics.csv").write_text("\n".join(lines) + "\n")
    if rows and rows[-1][0] == steps:
        (d / "summary.json").write_text(json.dumps({"step": steps}))


def test_report_pairs_seeds_and_lists_a_run_without_evaluations(tmp_path: Path) -> None:
    res = tmp_path / "res"
    for seed, (p_final, a_final) in enumerate([(100.0, 150.0), (200.0, 190.0), (50.0, 80.0)]):
        fake_run(res / f"pebble/seed{seed}", "pebble", seed, [(2000, 20, 0.0, 0.0), (4000, 40, 0.0, p_final)])
        fake_run(res / f"adloss/seed{seed}", "adloss", seed, [(2000, 20, 0.0, 0.0), (4000, 40, 0.0, a_final)])
    fake_run(res / "adloss/seed3", "adloss", 3, [])  # started, no evaluation yet
    text = report_command(res, ReportOptions(out=str(tmp_path / "rep"))).read_text()
    # final-return differences 50, -10, 30: mean +23.3, 2 of 3 seeds ahead; the AUC halves them (trapezoid from 0)
    row = next(line for line in text.splitlines() if line.startswith("| ADLoss | 3 (0, 1, 2) | +23.3 ["))
    assert "| 2/3 | +11.7 [" in row
    assert "Runs not finished (1, left out of the tables and curves): `adloss/seed3`" in text


def test_report_against_pairs_two_directories_run_by_run(tmp_path: Path) -> None:
    here, there = tmp_path / "bf16", tmp_path / "fp32"
    for seed, (h, t) in enumerate([(120.0, 100.0), (180.0, 200.0), (60.0, 50.0)]):
        rows_h = [(2000, 20, 0.0, 0.0), (4000, 40, 10.0 * seed, h)]
        fake_run(here / f"pebble/seed{seed}", "pebble", seed, rows_h, precision="bfloat16", threads=1)
        fake_run(there / f"pebble/seed{seed}", "pebble", seed, [(2000, 20, 0.0, 0.0), (4000, 40, 0.0, t)], threads=2)
    fake_run(there / "pebble/seed3", "pebble", 3, [(2000, 20, 0.0, 0.0), (4000, 40, 0.0, 75.0)])  # no partner here
    out = tmp_path / "rep"
    text = report_command(here, ReportOptions(out=str(out), against=str(there))).read_text()
    section = text[text.index("## Paired against") :]
    # return differences 20, -20, 10 over seeds 0-2 (seed 3 has no partner): mean +3.33, sd 20.82, t(0.975, 2) 4.303
    # -> half width 51.71: [-48.4, +55.0], 2 of 3 ahead; the AUC (trapezoid from 0 at 2000 to 4000) halves them
    ret = next(line for line in section.splitlines() if line.startswith("| PEBBLE | return |"))
    assert ret == "| PEBBLE | return | 3 (0, 1, 2) | +3.3 [-48.4, +55.0] | 2/3 | +1.7 [-24.2, +27.5] | 2/3 |"
    # success 0, 10, 20 here against 0 there: mean +10.0, sd 10, half 24.8
    suc = next(line for line in section.splitlines() if line.startswith("| PEBBLE | success |"))
    assert suc.startswith("| PEBBLE | success | 3 (0, 1, 2) | +10.0 [-14.8, +34.8] | 2/3 |")
    # what the pairs differ in is named; threads never changes what a run learns, so it is left out
    assert "- `precision`: 'bfloat16' here, None there" in section
    assert "`threads`" not in section
    assert (out / "curves-against-window-open.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def sweep_cmd(out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "prefstudy.cli",
        "sweep",
        str(SMOKE),
        "--out",
        str(out),
        "--slots",
        "1",
        "--progress-every",
        "5",
    ]


def test_smoke_protocol_sweep_killed_resumes_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "smoke"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    log = (tmp_path / "first.log").open("w")
    first = subprocess.Popen(
        sweep_cmd(out), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
    )
    sweep_log = out / "sweep-log.csv"
    deadline = time.monotonic() + 240
    while not sweep_log.exists() and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.5)
    assert sweep_log.exists(), (tmp_path / "first.log").read_text()
    time.sleep(3)  # into the second run
    os.killpg(first.pid, signal.SIGKILL)  # the whole sweep: driver, Ray and the run it was training
    first.wait()
    with sweep_log.open() as f:
        done_first = [r["run_id"] for r in csv.DictReader(f) if r["status"] == "finished"]
    assert done_first
    finished_before = {rid: (out / "runs" / rid / "metrics.csv").stat().st_mtime_ns for rid in done_first}

    second = subprocess.run(sweep_cmd(out), cwd=ROOT, capture_output=True, text=True, env=env, timeout=400)
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"({len(done_first)} finished, skipped;" in second.stdout
    for rid, mtime in finished_before.items():  # not redone
        assert (out / "runs" / rid / "metrics.csv").stat().st_mtime_ns == mtime
    with sweep_log.open() as f:
        rows = list(csv.DictReader(f))
    ids = [r["run_id"] for r in rows]
    assert sorted(ids) == sorted(f"window-open/{a}/seed0" for a in ("sac", "pebble", "surf", "adloss"))  # once each
    for rid in ids:
        d = out / "runs" / rid
        assert json.loads((d / "summary.json").read_text())["step"] == 1500
        with (d / "metrics.csv").open() as f:
            assert [int(r["step"]) for r in csv.DictReader(f)] == [750, 1500]  # no evaluation lost or repeated
        assert json.loads((d / "run.json").read_text())["run_id"] == rid

    third = subprocess.run(sweep_cmd(out), cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert third.returncode == 0 and "(4 finished, skipped; 0 to resume; 0 new)" in third.stdout

    rep = subprocess.run(
        [sys.executable, "-m", "prefstudy.cli", "report", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rep.returncode == 0, rep.stderr
    text = (out / "report.md").read_text()
    assert "### window-open" in text and "#### window-open: success" in text and "#### window-open: return" in text
    for name in ("| SAC | 1 |", "| PEBBLE | 1 |", "| SURF | 1 |", "| ADLoss | 1 |"):
        assert name in text
    for png in ("curves-window-open.png", "curves-window-open-return.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "summary.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 4


def test_cli_errors_exit_2(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy.cli", "sweep", str(tmp_path / "missing.toml")],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "no such spec file" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy.cli", "report", str(tmp_path)], cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 2 and "no run directories" in r.stderr


def test_shipped_protocols_plan(tmp_path: Path) -> None:
    paper = plan(load_spec(ROOT / "bench" / "protocols" / "paper.toml"), tmp_path)
    assert len(paper) == 6 * 4 * 5
    by_id = {r.run_id: r for r in paper}
    # a per-task budget is not a variant: the ids stay <task>/<algo>/seed<k>
    assert by_id["button-press/adloss/seed4"].config["feedback_budget"] == 2000
    assert by_id["hammer/pebble/seed0"].config["queries_per_session"] == 50
    assert by_id["window-open/surf/seed2"].config["steps"] == 1_000_000
    cpu = plan(load_spec(ROOT / "bench" / "protocols" / "cpu.toml"), tmp_path)
    assert len(cpu) == 33
    assert {r.variant for r in cpu if r.task == "window-open"} == {
        "sac",
        "pebble",
        "surf",
        "adloss",
        "adloss-ad_target=normalized",
        "pebble-mistake",
        "adloss-mistake",
    }
    assert {r.variant for r in cpu if r.task == "drawer-open"} == {"sac", "pebble", "surf", "adloss"}
    assert len(plan(load_spec(SMOKE), tmp_path)) == 4
