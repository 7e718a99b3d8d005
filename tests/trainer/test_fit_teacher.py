"""prefstudy fit-teacher: the likelihood is the scripted teacher's (hand-computed values, and the sampler's own
frequencies); known B-Pref teachers are fitted back within their intervals, whose ends are where an independently
computed profile drops by 1.92; thresholds are honest about inconsistent labels; an estimated margin is reported; a
fitted teacher file drives a tiny real `prefstudy train` with its label statistics, is recorded by the run (and a
changed file refused), and reproduces its participant's statistics on held-out pairs; bad inputs are refused."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trainer.config import TrainConfig, resolve
from trainer.lab.fit_teacher import FitTeacherOptions, fit_teacher_command
from trainer.lab.sweep import plan, state_of
from trainer.lab.teacher_likelihood import (
    Pairs,
    best_eps,
    fit,
    fit_threshold,
    label_probabilities,
    lapse_profile,
    log_likelihood,
)
from trainer.pebble import train
from trainer.rundir import check_run_dir, run_config
from trainer.teachers import ScriptedTeacher, TeacherParams, load_fitted, load_fitted_teacher, make_teacher

from .test_pebble import tiny

SESSION = 25
"""Pairs per synthetic feedback session (each session's margin is its mean segment return)."""


def synthetic_pairs(
    params: TeacherParams, n: int, seed: int, horizon: int = 10, margin_factor: float = 1.0
) -> tuple[Pairs, pd.DataFrame]:
    """n pairs of random per-step rewards labelled by a B-Pref teacher, session by session, with the margin of each
    session set to its mean segment return (what fit-teacher estimates from a release without a margin column) times
    ``margin_factor`` (a trainer's margin differs from that estimate: the labels then need a margin column)."""
    rng = np.random.default_rng(seed)
    r0 = rng.normal(0.3, 0.25, (n, horizon))
    r1 = rng.normal(0.3, 0.25, (n, horizon))
    teacher = ScriptedTeacher(params, np.random.default_rng(seed + 1))
    y = np.empty(n)
    margin = np.empty(n)
    for s in range(0, n, SESSION):
        sl = slice(s, s + SESSION)
        m = margin_factor * float(np.mean(np.concatenate([r0[sl].sum(1), r1[sl].sum(1)])))
        teacher.set_margin(m, horizon, horizon)  # margin = mean return x segment / episode length = m
        y[sl] = teacher.label(r0[sl], r1[sl]).labels
        margin[sl] = m
    df = pd.DataFrame(
        {
            "session": np.arange(n) // SESSION,
            "y": pd.array([None if math.isnan(v) else v for v in y], dtype="Float64"),
            "privileged_reward0": list(r0),
            "privileged_reward1": list(r1),
        }
    )
    return Pairs(r0, r1, y, margin), df


def write_release(path: Path, people: dict[str, TeacherParams], n: int, seed: int = 0) -> Path:
    """A release directory whose pairs.parquet has the contract's columns (and gold control rows to be ignored)."""
    frames = []
    for i, (who, params) in enumerate(people.items()):
        _, df = synthetic_pairs(params, n, seed + 10 * i)
        df["participant"] = who
        df["run_id"] = i + 1
        df["kind"] = "query"
        df["arm"] = "adloss" if i % 2 else "pebble"
        df["study_version_hash"] = "abc123"
        df["pair_id"] = np.arange(len(df)) + 10_000 * i
        gold = df.iloc[:40].copy()
        gold["kind"] = "gold"
        gold["y"] = pd.array([0.5] * len(gold), dtype="Float64")  # would break the fit if read as queries
        frames += [df, gold]
    out = pd.concat(frames, ignore_index=True)
    out["privileged_return0"] = [float(np.sum(r)) for r in out["privileged_reward0"]]
    out["privileged_return1"] = [float(np.sum(r)) for r in out["privileged_reward1"]]
    path.mkdir(parents=True, exist_ok=True)
    out.to_parquet(path / "pairs.parquet")
    return path


def inside(est, true: float) -> bool:
    return est.lo <= true <= est.hi


# ---------------------------------------------------------------------------------------------------------------
# The likelihood, by hand and against the sampler
# ---------------------------------------------------------------------------------------------------------------


def tiny_pairs(y: list[float], margin: float = 1.0) -> Pairs:
    r0 = np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5], [0.1, 0.0]])  # returns 1, 1, 1, 0.1
    r1 = np.array([[1.0, 1.0], [0.0, 1.0], [0.6, 0.5], [0.0, 0.1]])  # returns 2, 1, 1.1, 0.1
    return Pairs(r0, r1, np.array(y, dtype=np.float64), np.full(4, margin))


def test_label_probabilities_by_hand():
    s1 = 1 / (1 + math.exp(-1.0))  # sigmoid(beta (R1 - R0)) with beta 1, R1 - R0 = 1
    # pair 0: Bradley-Terry then a mistake with eps 0.1: P(y=1) = 0.1 + 0.8 sigmoid(1)
    p = label_probabilities(tiny_pairs([1.0, 0.0, 1.0, 0.0]), TeacherParams(beta=1.0, eps_mistake=0.1))
    assert p[0] == pytest.approx(0.1 + 0.8 * s1)
    assert p[1] == pytest.approx(0.5)  # returns tie (1 vs 1): P = 1/2 whatever eps
    assert p[2] == pytest.approx(0.1 + 0.8 / (1 + math.exp(-0.1)))
    assert p[3] == pytest.approx(0.5)
    # myopic gamma 0.5 on pair 1: G0 = 0.5 * 1 + 0 = 0.5, G1 = 0.5 * 0 + 1 = 1: sigmoid(2 * 0.5) for beta 2
    p = label_probabilities(tiny_pairs([1.0, 1.0, 1.0, 1.0]), TeacherParams(beta=2.0, gamma=0.5))
    assert p[1] == pytest.approx(s1)
    # deterministic (beta inf) with mistakes: 1 - eps for the higher return, eps against it
    p = label_probabilities(tiny_pairs([1.0, 0.0, 0.0, 1.0]), TeacherParams(eps_mistake=0.2))
    assert list(p) == pytest.approx([0.8, 0.5, 0.2, 0.5])
    # thresholds with margin 2: skip unless max(R0, R1) > 0.3 * 2 (pair 3 is skipped, probability 1 for NaN, 0 for a
    # label); equal when |R0 - R1| < 0.1 * 2 (pairs 1 and 2: 0.5 has probability 1, a 0/1 label probability 0)
    params = TeacherParams(eps_skip=0.3, eps_equal=0.1)
    assert list(label_probabilities(tiny_pairs([1.0, 0.5, 0.5, math.nan], 2.0), params)) == [1.0, 1.0, 1.0, 1.0]
    assert list(label_probabilities(tiny_pairs([0.0, 1.0, 0.5, 0.0], 2.0), params)) == [0.0, 0.0, 1.0, 0.0]
    # the log-likelihood is the sum of their logs (-inf for an impossible label)
    ll = log_likelihood(tiny_pairs([1.0, 0.0, 0.0, 1.0]), TeacherParams(eps_mistake=0.2))
    assert ll == pytest.approx(math.log(0.8) + 2 * math.log(0.5) + math.log(0.2))
    assert log_likelihood(tiny_pairs([0.0, 1.0, 0.5, 0.0], 2.0), params) == -math.inf


def test_the_likelihood_is_the_samplers():
    """Frequencies of ScriptedTeacher's labels on fixed pairs match label_probabilities (within 4 sigma)."""
    params = TeacherParams(beta=1.5, gamma=0.8, eps_mistake=0.15, eps_skip=0.2, eps_equal=0.05)
    base = tiny_pairs([0.0] * 4, 2.0)
    reps = 20_000
    r0, r1 = np.repeat(base.rewards0, reps, axis=0), np.repeat(base.rewards1, reps, axis=0)
    teacher = ScriptedTeacher(params, np.random.default_rng(5))
    teacher.set_margin(2.0, 2, 2)
    y = teacher.label(r0, r1).labels.reshape(4, reps)
    for value in (0.0, 1.0, 0.5, math.nan):
        got = np.isnan(y).mean(axis=1) if math.isnan(value) else (y == value).mean(axis=1)
        want = label_probabilities(Pairs(base.rewards0, base.rewards1, np.full(4, value), base.margin), params)
        assert np.all(np.abs(got - want) <= 4 * np.sqrt(want * (1 - want) / reps) + 1e-12), (value, got, want)


def test_best_eps_and_thresholds_by_hand():
    # deterministic labels, 2 agreeing and 1 against: eps = 1/3, LL = 2 log(2/3) + log(1/3)
    e, ll = best_eps(np.array([[1.0, 1.0, 0.0]]))
    assert e[0] == pytest.approx(1 / 3) and ll[0] == pytest.approx(2 * math.log(2 / 3) + math.log(1 / 3))
    e, _ = best_eps(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.5, 0.5, 0.5]]))
    assert list(e) == [0.0, 1.0, 0.0]  # all agree: 0; all against: 1; flat: 0
    # Bradley-Terry p = 0.9, 0.6: maximise log(0.9 - 0.8 e) + log(0.6 - 0.2 e); the derivative's root is e = 0
    # (-0.8/0.9 - 0.2/0.6 < 0), so eps 0
    e, _ = best_eps(np.array([[0.9, 0.6]]))
    assert e[0] == 0.0
    # p = 0.9, 0.2: d/de at 0 = -0.8/0.9 + 0.6/0.2 > 0; root of -0.8/(0.9-0.8e) + 0.6/(0.2+0.6e) = 0 is e = 19/48
    e, _ = best_eps(np.array([[0.9, 0.2]]))
    assert e[0] == pytest.approx(19 / 48)
    # skip: statistics 0.1, 0.2 skipped, 0.4, 0.6 answered (3 labels each): the midpoint 0.3, interval [0.2, 0.4],
    # none unexplained (any other candidate leaves 3 of 12: 3 log 1/4 + 9 log 3/4 = -6.75, below the cut of ln 20)
    stat = np.repeat([0.4, 0.1, 0.6, 0.2], 3)
    est, bad = fit_threshold(stat, np.repeat([False, True, False, True], 3), False, "eps_skip")
    assert (est.value, est.lo, est.hi, est.identified, bad) == (pytest.approx(0.3), 0.2, 0.4, True, 0)
    # an answered pair (0.15) between the skipped ones: no threshold explains every label; 0.125 and 0.3 each leave
    # one unexplained (the smaller is the estimate). Under a lapse rate the profile of v unexplained labels of 5 is
    # v log(v/5) + (5 - v) log(1 - v/5) (v/5 capped at 1/2): -2.502 for v = 1, -3.365 for v = 2 (t = 0, 0.175, 0.5),
    # -3.466 for v = 3 (t = 1), all within ln 20 = 3.00 (THRESHOLD_CUT) of the best: 5 labels, one inconsistent,
    # bound nothing
    assert list(lapse_profile(np.array([0, 1, 2, 3]), 5)) == pytest.approx(
        [0.0, math.log(0.2) + 4 * math.log(0.8), 2 * math.log(0.4) + 3 * math.log(0.6), 5 * math.log(0.5)]
    )
    est, bad = fit_threshold(np.array([0.4, 0.1, 0.6, 0.2, 0.15]), np.array([0, 1, 0, 1, 0], bool), False, "eps_skip")
    assert (est.value, est.lo, est.hi, bad, est.identified) == (pytest.approx(0.125), 0.0, 1.0, 1, False)
    assert "do not bound eps_skip" in est.note
    # the same pattern repeated 4 times (20 labels, 4 unexplained at best: 0.125 and 0.3): v = 4 profiles at -10.01,
    # v = 8 (t = 0, 0.175, 0.5) at -13.46, v = 12 at -13.86 (more than 3.00 below): only 0.125 and 0.3 are inside,
    # the hull [0.1, 0.4]
    est, bad = fit_threshold(
        np.tile([0.4, 0.1, 0.6, 0.2, 0.15], 4), np.tile(np.array([0, 1, 0, 1, 0], bool), 4), False, "eps_skip"
    )
    assert (est.value, est.lo, est.hi, bad, est.identified) == (pytest.approx(0.125), 0.1, 0.4, 4, True)
    assert lapse_profile(np.array([4, 8]), 20) == pytest.approx([-10.008, -13.460], abs=1e-3)
    # equal (stat < t): 0.05 equal, 0.3 not (3 labels each): midpoint 0.175, the others leave 3 of 6 unexplained
    # (6 log 1/2 = -4.16): the interval [0.05, 0.3]. With one label each, one lapse in 2 (2 log 1/2 = -1.39) is
    # within 3.00: nothing is bounded
    est, _ = fit_threshold(np.repeat([0.05, 0.3], 3), np.repeat([True, False], 3), True, "eps_equal")
    assert (est.value, est.lo, est.hi, est.identified) == (pytest.approx(0.175), 0.05, 0.3, True)
    est, _ = fit_threshold(np.array([0.05, 0.3]), np.array([True, False]), True, "eps_equal")
    assert (est.value, est.lo, est.hi, est.identified) == (pytest.approx(0.175), 0.0, 1.0, False)
    est, _ = fit_threshold(np.repeat([0.05, 0.3], 3), np.zeros(6, bool), True, "eps_equal")
    assert (est.value, est.identified, est.hi) == (0.0, False, 0.05) and "no equal labels" in est.note


# ---------------------------------------------------------------------------------------------------------------
# Known teachers fitted back
# ---------------------------------------------------------------------------------------------------------------


def profile(pairs: Pairs, f, name: str, value: float) -> float:
    """The profile log-likelihood of ``name`` at ``value``, computed here on log_likelihood alone: the other two of
    beta (on a log scale), eps_mistake and gamma maximised by scipy (L-BFGS-B and Nelder-Mead, from the estimate and
    from the midpoint of their intervals); the thresholds stay at their estimates."""
    from scipy.optimize import minimize

    free = [k for k in ("beta", "eps_mistake", "gamma") if k != name]
    bounds = {"beta": (-8.0, 8.0), "eps_mistake": (0.0, 0.5), "gamma": (0.05, 1.0)}

    def params(x) -> TeacherParams:
        v = dict(zip(free, x, strict=True)) | {name: value}
        return TeacherParams(
            beta=math.exp(v["beta"]) if name != "beta" else value,
            eps_mistake=min(max(v["eps_mistake"], 0.0), 1.0),
            gamma=min(max(v["gamma"], 1e-3), 1.0),
            eps_skip=f.params.eps_skip,
            eps_equal=f.params.eps_equal,
        )

    def nll(x) -> float:
        v = -log_likelihood(pairs, params(x))
        return v if math.isfinite(v) else 1e300

    def start(k: str, mid: bool) -> float:
        e = f.estimates[k]
        v = 0.5 * (e.lo + e.hi) if mid else e.value
        return math.log(v) if k == "beta" else v

    best = -math.inf
    for mid in (False, True):
        x0 = np.array([start(k, mid) for k in free])
        for method in ("L-BFGS-B", "Nelder-Mead"):
            res = minimize(nll, x0, method=method, bounds=[bounds[k] for k in free])
            best = max(best, -float(res.fun))
    return best


def assert_profile_ends(pairs: Pairs, f, names: tuple[str, ...]) -> None:
    """Each interval end is where the profile (computed independently) has dropped by chi2_1(0.95)/2 = 1.92 from the
    maximum, within 0.05: an interval of another width (a drop of 3.84, or the grids' lower bound) fails."""
    from scipy.stats import chi2

    drop = float(chi2.ppf(0.95, 1)) / 2  # 1.9207, from scipy, not from the module under test
    top = f.preference_log_likelihood
    for name in names:
        e = f.estimates[name]
        assert profile(pairs, f, name, e.value) == pytest.approx(top, abs=0.02), name  # the estimate is the maximum
        for end in (e.lo, e.hi):
            assert top - profile(pairs, f, name, end) == pytest.approx(drop, abs=0.05), (name, end)


def test_noisy_mistaken_teacher_is_fitted_back_within_its_intervals():
    true = TeacherParams(beta=2.0, eps_mistake=0.1)
    pairs, _ = synthetic_pairs(true, 1500, seed=11)
    f = fit(pairs)
    e = f.estimates
    assert inside(e["beta"], 2.0) and inside(e["eps_mistake"], 0.1) and inside(e["gamma"], 1.0)
    assert 1.0 < e["beta"].value < 4.0 and 0.0 < e["eps_mistake"].value < 0.2
    assert e["beta"].hi < math.inf  # finite beta is identified (the deterministic limit is excluded)
    assert not e["eps_skip"].identified and f.params.eps_skip == 0.0  # no skip labels
    assert not e["eps_equal"].identified and f.params.eps_equal == 0.0
    assert f.n_preference == 1500 and f.inconsistent_skip == f.inconsistent_equal == 0
    # the interval's ends are where the profile drops by 1.92: the likelihood at the bounds is lower than at the MLE
    assert log_likelihood(pairs, f.params) == pytest.approx(f.preference_log_likelihood, abs=1e-6)
    assert_profile_ends(pairs, f, ("beta", "eps_mistake"))


def test_thresholds_and_myopia_are_fitted_back():
    true = TeacherParams(beta=3.0, gamma=0.9, eps_mistake=0.05, eps_skip=0.6, eps_equal=0.15)
    pairs, _ = synthetic_pairs(true, 1500, seed=21)
    f = fit(pairs)
    for name in ("beta", "gamma", "eps_mistake", "eps_skip", "eps_equal"):
        assert inside(f.estimates[name], getattr(true, name)), (name, f.estimates[name])
        assert f.estimates[name].identified, name
    assert f.estimates["gamma"].hi < 1.0  # myopia is detected, not just allowed
    assert f.n_skip > 0 and f.n_equal > 0 and f.inconsistent_skip == f.inconsistent_equal == 0
    assert abs(f.params.eps_skip - 0.6) < 0.02 and abs(f.params.eps_equal - 0.15) < 0.02
    assert_profile_ends(pairs, f, ("beta", "eps_mistake", "gamma"))


def test_thresholds_are_honest_about_inconsistent_labels():
    """A lone can't-tell, random can't-tells and lapses: not identified where the labels follow no threshold (a
    note says why), and with lapses an interval that covers the true threshold in 95% of replications."""
    pairs, _ = synthetic_pairs(TeacherParams(), 600, seed=53)
    lone = fit(Pairs(pairs.rewards0[:1], pairs.rewards1[:1], np.array([np.nan]), pairs.margin[:1]))
    assert not lone.estimates["eps_skip"].identified and lone.estimates["eps_skip"].hi == 1.0
    y = pairs.y.copy()
    y[np.random.default_rng(54).random(600) < 0.07] = np.nan  # 7% can't-tells, whatever the returns
    f = fit(Pairs(pairs.rewards0, pairs.rewards1, y, pairs.margin))
    e = f.estimates["eps_skip"]
    assert not e.identified and "do not follow a threshold" in e.note and f.inconsistent_skip == f.n_skip > 0
    # 5% lapses around eps_skip 0.95 (600 labels a replication, the statistic uniform on [0, 1.5]): the interval
    # covers 0.95 in at least 92% of 300 fixed replications (95.3% measured; the chi2_1 cut of 1.92 gave 89%, the
    # hull of the best candidates less)
    covered = 0
    for seed in range(300):
        rng = np.random.default_rng(seed)
        stat = rng.uniform(0.0, 1.5, 600)
        skipped = (stat <= 0.95) ^ (rng.random(600) < 0.05)
        est, bad = fit_threshold(stat, skipped, False, "eps_skip")
        covered += est.lo <= 0.95 <= est.hi
        assert bad > 0 and est.identified and "lapse rate" in est.note
    assert covered >= 0.92 * 300, covered


def test_an_estimated_margin_is_reported_and_a_margin_column_corrects_it(tmp_path, capsys):
    """Labels made with a margin 1.5 x the session mean (as a trainer's margin of its last 10 episodes may be): the
    session-mean estimate gives eps_skip about 1.5 x the true one, and the file and the table say the margin is
    estimated; with the true margin as a column the true thresholds are inside their intervals and no warning."""
    true = TeacherParams(beta=3.0, eps_skip=0.6, eps_equal=0.15)
    pairs, df = synthetic_pairs(true, 1000, seed=61, margin_factor=1.5)
    df["participant"], df["run_id"], df["kind"] = "p", 1, "query"
    (tmp_path / "est").mkdir()
    df.to_parquet(tmp_path / "est/pairs.parquet")
    doc = json.loads(
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "est"), out=str(tmp_path / "a.json"))).read_text()
    )
    assert doc["margin_estimated"] is True and "the margin is estimated" in doc["warnings"][0]
    assert "WARNING: the margin is estimated" in capsys.readouterr().out
    biased = doc["participants"]["p"]["params"]["eps_skip"]
    assert biased["ci"][0] > 0.8  # 0.6 x 1.5 = 0.9: the bias is there, and the file warns of it
    df["margin"] = pairs.margin
    (tmp_path / "col").mkdir()
    df.to_parquet(tmp_path / "col/pairs.parquet")
    doc = json.loads(
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "col"), out=str(tmp_path / "b.json"))).read_text()
    )
    assert doc["margin_estimated"] is False and doc["warnings"] == [] and doc["margin"] == "the release's margin column"
    assert "WARNING" not in capsys.readouterr().out
    for name in ("eps_skip", "eps_equal"):
        lo, hi = doc["participants"]["p"]["params"][name]["ci"]
        assert lo <= getattr(true, name) <= hi, (name, lo, hi)
    # a margin column with a session missing (a worker that did not send it): those pairs' margins are estimated,
    # and the file says how many
    df.loc[df["session"] == 3, "margin"] = np.nan
    (tmp_path / "part").mkdir()
    df.to_parquet(tmp_path / "part/pairs.parquet")
    doc = json.loads(
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "part"), out=str(tmp_path / "c.json"))).read_text()
    )
    assert doc["margin_estimated"] is True and doc["margin_estimated_pairs"] == SESSION
    assert f"{SESSION} pair(s) without one" in doc["margin"] and "WARNING" in capsys.readouterr().out


def test_a_bad_margin_fails_only_where_a_threshold_is_fitted(tmp_path):
    """A session whose segments' mean return is negative (no margin to scale a threshold by): a participant without
    skip or equal labels there is fitted anyway (those pairs are left out of the threshold fits only); a skipped or
    equal pair in such a session is refused, naming participant, run, session and pair, the margin as a number."""
    rel = write_release(tmp_path / "rel", {"p-bt": TeacherParams(beta=2.0), "p-skip": PEOPLE["p-noisy"]}, 100)
    df = pd.read_parquet(rel / "pairs.parquet")

    def negative(frame: pd.DataFrame, who: str) -> pd.Series:
        rows = (frame["session"] == 0) & (frame["participant"] == who) & (frame["kind"] == "query")
        for col in ("privileged_reward0", "privileged_reward1"):  # returns -5: the session's margin estimate -5.0
            frame.loc[rows, col] = pd.Series([np.full(10, -0.5)] * int(rows.sum()), index=frame.index[rows])
        return rows

    good = df.copy()
    negative(good, "p-bt")
    good.to_parquet(tmp_path / "neg.parquet")
    doc = json.loads(
        fit_teacher_command(
            FitTeacherOptions(release=str(tmp_path / "neg.parquet"), out=str(tmp_path / "t.json"))
        ).read_text()
    )
    bt = doc["participants"]["p-bt"]
    assert bt["n_labels"] == 100 and bt["no_margin"] == 25 and bt["teacher"]["eps_skip"] == 0.0
    assert doc["all"]["no_margin"] == 25 and doc["participants"]["p-skip"]["no_margin"] == 0
    bad = df.copy()
    rows = negative(bad, "p-skip")
    labelled = bad[rows & (bad["y"].isna() | (bad["y"] == 0.5))].iloc[0]
    bad.to_parquet(tmp_path / "neg2.parquet")
    with pytest.raises(ValueError) as err:
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "neg2.parquet"), out=str(tmp_path / "t2.json")))
    msg = str(err.value)
    assert f"participant p-skip, run_id 2, session 0, pair_id {labelled['pair_id']}" in msg, msg
    assert "is -5.0" in msg and "np.float64" not in msg
    assert not (tmp_path / "t2.json").exists()


def test_the_oracle_is_fitted_as_deterministic():
    pairs, _ = synthetic_pairs(TeacherParams(), 400, seed=31)
    f = fit(pairs)
    assert f.params.beta == math.inf and f.estimates["beta"].hi == math.inf
    assert f.params.eps_mistake == 0.0 and f.estimates["eps_mistake"].hi < 0.02
    assert f.agreement == 1.0 and f.preference_log_likelihood == 0.0
    assert "deterministic limit" in f.estimates["beta"].note


# ---------------------------------------------------------------------------------------------------------------
# The command, the teacher file, and the fitted teacher in training
# ---------------------------------------------------------------------------------------------------------------

PEOPLE = {
    "p-noisy": TeacherParams(beta=2.0, eps_mistake=0.1, eps_skip=0.9, eps_equal=0.1),
    "p-contrarian": TeacherParams(eps_mistake=1.0),  # always presses the other key
}


def test_fit_teacher_writes_the_file_and_a_table(tmp_path, capsys):
    rel = write_release(tmp_path / "rel", PEOPLE, 600)
    out = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "t.json")))
    doc = json.loads(out.read_text())
    assert doc["format"] == "prefstudy-fitted-teacher/1" and doc["study_version_hash"] == "abc123"
    assert sorted(doc["participants"]) == ["p-contrarian", "p-noisy"]
    assert doc["participants"]["p-noisy"]["n_labels"] == 600  # the gold rows are not fitted
    assert doc["all"]["n_labels"] == 1200
    assert doc["margin"] == "mean segment return per run_id and session"
    assert "profile likelihood" in doc["interval_method"]
    c = doc["participants"]["p-contrarian"]
    assert c["teacher"]["beta"] == "inf" and c["teacher"]["eps_mistake"] == 1.0
    assert load_fitted(f"fitted:{out}#p-contrarian") == TeacherParams(eps_mistake=1.0)
    pooled = load_fitted(f"fitted:{out}")
    assert pooled.eps_mistake == pytest.approx(doc["all"]["teacher"]["eps_mistake"])
    text = capsys.readouterr().out
    assert "p-noisy" in text and "p-contrarian" in text and "\nall " in text and "eps_skip" in text


def test_fitted_teacher_reproduces_label_statistics_on_held_out_pairs(tmp_path):
    """Fit a release of 1500 pairs of a participant; the teacher file's teacher (through --teacher's parser) labels
    1500 held-out pairs (5 draws) with the participant's skip, equal and agreement rates within 0.04 (about 3
    standard errors of the difference)."""
    true = PEOPLE["p-noisy"]
    rel = write_release(tmp_path / "rel", {"p-noisy": true}, 1500, seed=41)
    teacher_file = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "t.json")))
    held, _ = synthetic_pairs(true, 1500, seed=42)

    def stats(y: np.ndarray, p: Pairs) -> np.ndarray:
        r0, r1 = p.rewards0.sum(1), p.rewards1.sum(1)
        binary = ~np.isnan(y) & (y != 0.5)
        truth = (r1 > r0).astype(float)
        return np.array([np.isnan(y).mean(), (y == 0.5).mean(), (y[binary] == truth[binary]).mean()])

    want = stats(held.y, held)
    teacher = make_teacher(f"fitted:{teacher_file}#p-noisy", np.random.default_rng(7))
    got = []
    for _ in range(5):
        y = np.empty(len(held))
        for s in range(0, len(held), SESSION):
            sl = slice(s, s + SESSION)
            teacher.set_margin(float(held.margin[s]), 10, 10)
            y[sl] = teacher.label(held.rewards0[sl], held.rewards1[sl]).labels
        got.append(stats(y, held))
    assert np.all(np.abs(np.mean(got, axis=0) - want) < 0.04), (np.mean(got, axis=0), want)
    assert want[0] > 0.05 and want[1] > 0.05  # the statistics are not trivially zero


BT = {"p-bt": TeacherParams(beta=2.0, eps_mistake=0.1)}
"""A participant with a finite beta and mistakes (no thresholds, no myopia: the run's labels can be predicted from
queries.csv's two returns alone)."""


def test_a_fitted_teacher_drives_prefstudy_train_and_reproduces_its_label_statistics(tmp_path):
    """A tiny real run (3 sessions of 100 queries) with a fitted finite-beta, eps ~ 0.1 teacher. Its labels in
    queries.csv match the fitted teacher's probabilities: the number of labels for sigma1 and the number agreeing
    with the higher true return are each within 4 standard deviations of their expectations (sums of the per-pair
    probabilities), and the oracle's expectation is further off than that (the check has the power to fail). The
    run records the teacher file (absolute path, sha256, parameters) and did not import tensorboard."""
    rel = write_release(tmp_path / "rel", BT, 1500, seed=5)
    teacher_file = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "t.json")))
    fitted = load_fitted_teacher(f"fitted:{teacher_file}#p-bt")
    params = fitted.params
    assert math.isfinite(params.beta) and 0.05 < params.eps_mistake < 0.2 and params.gamma == 1.0
    assert not params.needs_margin
    run = tmp_path / "run"
    args = [
        "train", "--algo", "pebble", "--env", "metaworld/window-open", "--steps", "1500", "--seed-steps", "500",
        "--pretrain-steps", "500", "--feedback-every", "200", "--queries-per-session", "100", "--feedback-budget",
        "300", "--eval-every", "750", "--eval-episodes", "1", "--hidden", "32", "--depth", "2", "--batch-size", "32",
        "--segment-length", "10", "--reward-epochs", "2", "--reset-updates", "5", "--no-progress", "--threads", "1",
        "--teacher", f"fitted:{teacher_file}#p-bt", "--out", str(run),
    ]  # fmt: skip
    code = (
        "import sys; from trainer.cli import main; rc = main(sys.argv[1:]); "
        "print('TB-IMPORTED', any(m.startswith(('tensorboard', 'torch.utils.tensorboard')) for m in sys.modules)); "
        "sys.exit(rc)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "TB-IMPORTED False" in r.stdout
    config = json.loads((run / "config.json").read_text())
    assert config["teacher"] == f"fitted:{teacher_file.resolve()}#p-bt"
    assert config["teacher_fitted"] == fitted.record()
    assert config["teacher_fitted"]["sha256"] == hashlib.sha256(teacher_file.read_bytes()).hexdigest()
    with (run / "feedback.csv").open() as f:
        sessions = list(csv.DictReader(f))
    assert [int(q["queries"]) for q in sessions] == [100, 100, 100]
    assert [int(q["answered"]) for q in sessions] == [100, 100, 100]  # no skips: this teacher never skips
    with (run / "queries.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 300
    ret0 = np.array([[float(q["true_return0"])] for q in rows])
    ret1 = np.array([[float(q["true_return1"])] for q in rows])
    label = np.array([float(q["label"]) for q in rows])
    ones = Pairs(ret0, ret1, np.ones(len(rows)), np.ones(len(rows)))
    p1 = label_probabilities(ones, params)  # P(label 1) per pair under the fitted teacher
    higher = ret1[:, 0] > ret0[:, 0]
    p_agree = np.where(higher, p1, 1.0 - p1)
    decided = ret0[:, 0] != ret1[:, 0]
    for got, prob in (
        (label.sum(), p1),
        (((label == 1.0) == higher)[decided].sum(), p_agree[decided]),
    ):
        sd = math.sqrt(float((prob * (1 - prob)).sum()))
        assert abs(got - prob.sum()) <= 4 * sd, (got, prob.sum(), sd)
    oracle_agree = float(decided.sum())
    assert oracle_agree - p_agree[decided].sum() > 4 * math.sqrt(float((p_agree * (1 - p_agree))[decided].sum()))


def test_runs_record_their_fitted_teacher_and_refuse_a_changed_file(tmp_path, monkeypatch):
    """resolve() records fitted:FILE by its absolute path; fit-teacher does not overwrite a teacher file without
    --force; a run (and a sweep's run) trained with a teacher file is neither resumed nor counted finished once the
    file has changed (config.json's sha256), and a sweep's run id names the file's content."""
    monkeypatch.chdir(tmp_path)
    write_release(tmp_path / "rel", BT, 200, seed=1)
    write_release(tmp_path / "rel2", BT, 200, seed=2)
    fit_teacher_command(FitTeacherOptions(release="rel", out="t.json"))
    before = (tmp_path / "t.json").read_bytes()
    with pytest.raises(ValueError, match=r"t\.json exists.*--force"):
        fit_teacher_command(FitTeacherOptions(release="rel2", out="t.json"))
    assert (tmp_path / "t.json").read_bytes() == before
    cfg = resolve(tiny("pebble", tmp_path / "run", teacher="fitted:t.json#p-bt", resume=True))
    assert cfg.teacher == f"fitted:{(tmp_path / 't.json').resolve()}#p-bt"
    assert resolve(TrainConfig(teacher="fitted:t.json")).teacher.endswith("t.json#all")
    fitted = load_fitted_teacher(cfg.teacher)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(run_config(cfg, fitted)))
    (run / "checkpoint.pt").write_bytes(b"not read: refused before")
    check_run_dir(cfg, fitted)  # the same file: fine
    spec = {"name": "x", "grid": [{"algo": ["pebble"], "env": ["metaworld/window-open"], "seed": [0]}]}
    spec["defaults"] = {"teacher": "fitted:t.json#p-bt", "steps": 20000}
    (planned,) = plan(spec, tmp_path / "res")
    assert planned.run_id == f"window-open/pebble-fitted-t-{fitted.sha256[:8]}-p-bt/seed0"
    out = Path(planned.config["out"])
    out.mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(run_config(TrainConfig(**planned.config), fitted)))
    (out / "summary.json").write_text(json.dumps({"step": 20000}))
    assert state_of(planned) == "finished"
    # re-fitted on other labels (--force): the run and the sweep's run refuse to go on with other parameters
    fit_teacher_command(FitTeacherOptions(release="rel2", out="t.json", force=True))
    refitted = load_fitted_teacher(cfg.teacher)
    assert refitted.sha256 != fitted.sha256 and refitted.params != fitted.params
    with pytest.raises(ValueError, match=r"--resume: .*re-fitted or changed"):
        check_run_dir(cfg, refitted)
    with pytest.raises(ValueError, match=r"--resume: .*re-fitted or changed"):
        train(cfg)
    assert (run / "checkpoint.pt").read_bytes() == b"not read: refused before"
    with pytest.raises(ValueError, match=r"re-fitted or changed"):
        state_of(planned)
    (again,) = plan(spec, tmp_path / "res")
    assert again.run_id != planned.run_id  # the new file's runs are runs of their own
    # two teacher files with the same name in different directories: different run ids
    (tmp_path / "b").mkdir()
    fit_teacher_command(FitTeacherOptions(release="rel", out="b/t.json"))
    (other,) = plan({**spec, "defaults": {"teacher": "fitted:b/t.json#p-bt", "steps": 20000}}, tmp_path / "res")
    assert other.run_id != again.run_id


# ---------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------


def test_bad_inputs_are_refused_with_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "missing")))
    (tmp_path / "bad").mkdir()
    pd.DataFrame({"participant": ["a"], "kind": ["query"], "y": [1.0]}).to_parquet(tmp_path / "bad/pairs.parquet")
    with pytest.raises(ValueError, match=r"missing column.*privileged_reward0"):
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "bad")))
    rel = write_release(tmp_path / "rel", {"a": TeacherParams()}, 50)
    df = pd.read_parquet(rel / "pairs.parquet")
    df.loc[3, "y"] = 0.7
    df.to_parquet(tmp_path / "odd.parquet")
    with pytest.raises(ValueError, match=r"y must be 0, 1, 0\.5 or null"):
        fit_teacher_command(FitTeacherOptions(release=str(tmp_path / "odd.parquet")))
    with pytest.raises(ValueError, match="--margin must be"):
        fit_teacher_command(FitTeacherOptions(release=str(rel), margin=-1.0))
    with pytest.raises(ValueError, match="give --release"):
        fit_teacher_command(FitTeacherOptions())
    out = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "t.json")))
    # the teacher spec: a missing file, an unknown participant, not a teacher file
    with pytest.raises(ValueError, match="no such teacher file"):
        load_fitted(f"fitted:{tmp_path / 'nope.json'}")
    with pytest.raises(ValueError, match=r"no participant 'zed'.*participants: a"):
        make_teacher(f"fitted:{out}#zed", np.random.default_rng(0))
    (tmp_path / "other.json").write_text('{"hello": 1}')
    with pytest.raises(ValueError, match="not a teacher file"):
        load_fitted(f"fitted:{tmp_path / 'other.json'}")
    with pytest.raises(ValueError, match=r"--teacher: .*no participant 'zed'"):
        resolve(TrainConfig(teacher=f"fitted:{out}#zed"))
    for bad in ("fitted:", "fitted:#a"):
        with pytest.raises(ValueError, match="give the teacher file"):
            resolve(TrainConfig(teacher=bad))
    # sweeps refuse it when planning, before any run; a good one names its variant after the file and participant
    spec = {"name": "x", "grid": [{"algo": ["pebble"], "env": ["metaworld/window-open"], "seed": [0]}]}
    with pytest.raises(ValueError, match="no participant 'zed'"):
        plan({**spec, "defaults": {"teacher": f"fitted:{out}#zed"}}, tmp_path / "res")
    runs = plan({**spec, "defaults": {"teacher": f"fitted:{out}#a"}}, tmp_path / "res")
    sha8 = hashlib.sha256(out.read_bytes()).hexdigest()[:8]
    assert runs[0].run_id == f"window-open/pebble-fitted-t-{sha8}-a/seed0"
    # the command line: one clear line, exit 2, nothing written (run in an empty directory, with the default --out
    # of each command: runs/<algo>-<env>-s<seed>, teacher.json)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy", "train", "--teacher", f"fitted:{out}#zed"],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
    )
    assert r.returncode == 2 and "no participant 'zed'" in r.stderr and list(cwd.iterdir()) == []
    r = subprocess.run(
        [sys.executable, "-m", "prefstudy", "fit-teacher", "--release", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
    )
    assert r.returncode == 2 and "prefstudy fit-teacher: error:" in r.stderr and "no such file" in r.stderr
    assert list(cwd.iterdir()) == []
    # --study with an existing --out: refused before the release is built (no server is asked)
    from prefstudy.cli import main as prefstudy_main

    before = out.read_bytes()
    assert prefstudy_main(["fit-teacher", "--study", "any", "--out", str(out)]) == 2
    assert out.read_bytes() == before


def test_teacher_specs_arms_and_long_participant_lists(tmp_path):
    """fitted:FILE#p splits at the last '#' (a path may hold one); --by-arm's pooled arms are under arms, apart from
    the participants, and load as all@<arm>; an unknown participant's message lists at most 10 keys."""
    rel = write_release(tmp_path / "rel", {"p0": TeacherParams(beta=2.0), "p1": TeacherParams(beta=2.0)}, 30)
    out = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "a#b.json"), by_arm=True))
    doc = json.loads(out.read_text())
    assert sorted(doc["arms"]) == ["all@adloss", "all@pebble"]
    assert sorted(doc["participants"]) == ["p0", "p0@pebble", "p1", "p1@adloss"]
    assert load_fitted_teacher(f"fitted:{out}").who == "all"  # the whole path, '#' included
    assert load_fitted_teacher(f"fitted:{out}#p1").who == "p1"
    arm = load_fitted_teacher(f"fitted:{out}#all@pebble")
    assert arm.record()["params"] == doc["arms"]["all@pebble"]["teacher"]
    rel = write_release(tmp_path / "many", {f"p{i:02d}": TeacherParams(beta=2.0) for i in range(11)}, 30)
    out = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "many.json")))
    with pytest.raises(ValueError) as err:
        load_fitted(f"fitted:{out}#zed")
    msg = str(err.value)
    assert "participants: p00, p01, p02, p03, p04, p05, p06, p07, p08, p09 and 1 more; or all" in msg, msg


def test_the_oracle_labeller_takes_fitted_teachers_it_can_play(tmp_path):
    """It sees only the two returns: a fitted teacher that skips, calls pairs equal or is myopic is refused before
    any request; one with only beta and eps_mistake is a teacher it can play (the same parser)."""
    from trainer.study.labeller import LabellerConfig, answer, run_labeller

    rel = write_release(tmp_path / "rel", PEOPLE, 300)
    out = fit_teacher_command(FitTeacherOptions(release=str(rel), out=str(tmp_path / "t.json")))
    with pytest.raises(ValueError, match="sees only the two segments' returns"):
        run_labeller(LabellerConfig(teacher=f"fitted:{out}#p-noisy", server="http://127.0.0.1:9"))
    with pytest.raises(ValueError, match="no participant 'zed'"):
        run_labeller(LabellerConfig(teacher=f"fitted:{out}#zed", server="http://127.0.0.1:9"))
    contrarian = make_teacher(f"fitted:{out}#p-contrarian", np.random.default_rng(0))
    assert [answer(contrarian, 1.0, 2.0), answer(contrarian, 3.0, 2.0)] == ["left", "right"]
