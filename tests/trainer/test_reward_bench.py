"""The reward bench (trainer/lab/reward_bench.py, reward_data.py): hand-computed metrics, method names and refusals,
a reward model that separates a trivially separable set, and the smoke protocol through generation, training,
evaluation and report, twice with the same seeds (identical tables) and resumed after a stop."""

import csv
import json
import math

import numpy as np
import pytest
import torch

from trainer.cli import main as cli_main
from trainer.config import TrainConfig
from trainer.lab.reward_bench import (
    HeldOut,
    Method,
    RewardBenchOptions,
    auc,
    average_ranks,
    labels_to_reach,
    pair_accuracy,
    parse_method,
    report_only,
    run_bench,
    run_method,
    sessions,
    spearman,
    t_interval,
    verdict,
)
from trainer.lab.reward_data import SPLITS, BenchData, DataSpec, load_or_generate


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ---------------------------------------------------------------------------------------------------------------
# Metrics by hand
# ---------------------------------------------------------------------------------------------------------------


def test_pair_accuracy_by_hand():
    # pair 0 right, pair 1 wrong, pair 2 a predicted tie (1/2), pair 3 a true tie (left out): (1 + 0 + 0.5) / 3
    pred0, pred1 = np.array([0.0, 1.0, 2.0, 0.0]), np.array([1.0, 0.0, 2.0, 5.0])
    true0, true1 = np.array([0.0, 0.0, 1.0, 3.0]), np.array([2.0, 1.0, 0.0, 3.0])
    assert pair_accuracy(pred0, pred1, true0, true1) == pytest.approx(0.5)
    assert math.isnan(pair_accuracy(pred0[3:], pred1[3:], true0[3:], true1[3:]))


def test_ranks_and_spearman_by_hand():
    assert average_ranks(np.array([10.0, 30.0, 20.0, 20.0])).tolist() == [1.0, 4.0, 2.5, 2.5]
    # no ties: rho = 1 - 6 sum d^2 / (n (n^2 - 1)); d = (0, 1, 1, 0) -> 1 - 12 / 60 = 0.8
    assert spearman(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1.0, 3.0, 2.0, 4.0])) == pytest.approx(0.8)
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([9.0, 5.0, 1.0])) == pytest.approx(-1.0)
    # with ties: ranks a = (1, 2.5, 2.5, 4), b = (1, 2, 3, 4): centred (-1.5, 0, 0, 1.5) and (-1.5, -.5, .5, 1.5)
    # -> 4.5 / sqrt(4.5 * 5) = 0.948683
    assert spearman(np.array([1.0, 2.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0, 4.0])) == pytest.approx(0.948683, 1e-5)
    assert math.isnan(spearman(np.ones(3), np.array([1.0, 2.0, 3.0])))


def test_auc_by_hand():
    # positives score 0.35 and 0.8, negatives 0.1 and 0.4: of the 4 (pos, neg) pairs 3 are ordered right -> 0.75
    assert auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    # a tie between a positive and a negative counts one half: (1 + 0.5) / 2
    assert auc(np.array([0.5, 0.5, 0.9]), np.array([0, 1, 1])) == pytest.approx(0.75)
    assert auc(np.array([3.0, 1.0]), np.array([1, 0])) == 1.0
    assert math.isnan(auc(np.array([1.0, 2.0]), np.array([1, 1])))


def test_t_interval_by_hand():
    # (1, 2, 3): mean 2, sd 1, t_{0.975, 2} = 4.302653 -> half width 4.302653 / sqrt(3) = 2.484138
    iv = t_interval([1.0, 2.0, 3.0])
    assert (iv.n, iv.mean) == (3, 2.0)
    assert iv.low == pytest.approx(2.0 - 2.484138, 1e-6) and iv.high == pytest.approx(2.0 + 2.484138, 1e-6)
    one = t_interval([5.0, math.nan])  # a non-finite value is left out; one value has no interval
    assert one.n == 1 and one.mean == 5.0 and math.isnan(one.low)
    assert t_interval([]).n == 0
    # the paired verdict: settled only when the interval excludes 0 ((0.1, 0.2, 0.3) gives [-0.048, +0.448])
    assert verdict(t_interval([0.1, 0.11, 0.12])) == "better" and verdict(t_interval([-0.1, -0.11, -0.12])) == "worse"
    assert verdict(t_interval([0.1, 0.2, 0.3])) == "spans 0" and verdict(t_interval([0.1])) == "?"


def test_labels_to_reach_interpolates_between_budgets():
    budgets = [25, 50, 100, 200]
    # 0.8 at 50, 0.9 at 100: 0.85 is reached half way, at 75 labels
    assert labels_to_reach(budgets, [0.7, 0.8, 0.9, 0.95], 0.85) == pytest.approx(75.0)
    assert labels_to_reach(budgets, [0.9, 0.92, 0.93, 0.95], 0.85) == 25.0  # already there at the first budget
    assert labels_to_reach(budgets, [0.7, 0.8, 0.8, 0.84], 0.85) is None
    assert labels_to_reach(budgets, [0.7, 0.8, 0.9, 0.95], 0.95) == pytest.approx(200.0)


def test_sessions_end_at_every_budget():
    assert sessions([25, 50, 100, 200], 0) == [25, 25, 50, 100]
    assert sessions([25, 50, 100], 25) == [25, 25, 25, 25]
    assert sessions([10, 35], 20) == [10, 20, 5]


def test_method_names_and_refusals():
    assert parse_method("pebble") == Method("pebble", "pebble")
    assert parse_method("adloss-norm-l3") == Method("adloss-norm-l3", "adloss", "normalized", 3.0)
    assert parse_method("adloss-l0.5") == Method("adloss-l0.5", "adloss", "raw", 0.5)
    assert parse_method("adloss-tloss") == Method("adloss-tloss", "adloss-tloss")
    assert parse_method("l2embedding-l2") == Method("l2embedding-l2", "l2embedding", "raw", 2.0)
    with pytest.raises(ValueError, match="unknown reward-bench method 'sac'"):
        parse_method("sac")
    with pytest.raises(ValueError, match="-norm applies only to adloss"):
        parse_method("surf-norm")


def test_cli_refuses_bad_options_with_one_line(capsys, tmp_path):
    for args, msg in [
        (["--methods", "pebble,ppo"], "unknown reward-bench method 'ppo'"),
        (["--budgets", "50,25"], "--budgets must be positive and strictly increasing"),
        (["--tasks", "fly"], "reward bench task must be one of"),
        (["--sampling", "disagreement", "--ensemble", "1"], "needs an ensemble of at least 2"),
        (["--teacher", "sage"], "--teacher must be one of"),
    ]:
        assert cli_main(["reward-bench", "--out", str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("prefstudy reward-bench: error: ") and msg in err, err
    assert not (tmp_path / "x").exists()  # a refusal writes nothing


# ---------------------------------------------------------------------------------------------------------------
# A trivially separable set: the reward is the first observation coordinate
# ---------------------------------------------------------------------------------------------------------------


def separable_data(seed=0, n_train=12, n_test=6, k=2, T=30):
    """Trajectories whose obs[0] is constant per trajectory, uniform in [0, 1], and whose reward is obs[0]."""
    rng = np.random.default_rng(seed)
    n = n_train + n_test + k
    level = rng.uniform(0, 1, n)
    obs = rng.normal(0, 0.05, (n, T, 3)).astype(np.float32)
    obs[..., 0] = level[:, None]
    act = rng.uniform(-1, 1, (n, T, 2)).astype(np.float32)
    reward = np.repeat(level[:, None], T, 1).astype(np.float32)
    success = (reward > 0.5).astype(np.float32)
    split = np.array([SPLITS["train"]] * n_train + [SPLITS["test"]] * n_test + [SPLITS["policy"]] * k)
    return BenchData(obs, act, reward, success, np.zeros(n, np.int64), split)


def held_out_of(data, length, pairs, seed):
    from trainer.lab.reward_bench import held_out

    return held_out(data, length, pairs, seed)


def test_oracle_labels_of_a_separable_set_give_over_90_percent_held_out_accuracy():
    data = separable_data()
    ev = held_out_of(data, 10, 300, seed=0)
    assert isinstance(ev, HeldOut) and ev.x.shape == (2, 300, 10, 5)
    for algo in ("pebble", "adloss"):
        cfg = TrainConfig(algo=algo, seed=0, segment_length=10, ensemble=2, reward_batch=32, ad_window=2, ad_batch=32)
        cfg.lambda_ad = 0.01
        rows = run_method(data, cfg, [20, 60], ev)
        assert [r["budget"] for r in rows] == [20, 60]
        assert rows[-1]["accuracy"] > 0.9, (algo, rows)
        assert rows[-1]["spearman"] > 0.9 and rows[-1]["auc"] > 0.9


def test_an_untrained_direction_scores_near_chance():
    # the same pairs against an inverted truth: a model that learnt the reward is wrong on nearly all of them
    data = separable_data()
    ev = held_out_of(data, 10, 300, seed=0)
    flipped = HeldOut(ev.x, -ev.returns, ~ev.success)
    cfg = TrainConfig(algo="pebble", seed=0, segment_length=10, ensemble=2, reward_batch=32)
    assert run_method(data, cfg, [60], flipped)[0]["accuracy"] < 0.1


# ---------------------------------------------------------------------------------------------------------------
# The smoke protocol on real Meta-World data
# ---------------------------------------------------------------------------------------------------------------


def smoke(tmp_path, name="out", **kw):
    base = dict(
        out=str(tmp_path / name),
        cache=str(tmp_path / "cache"),
        tasks="window-open",
        methods="pebble,adloss-norm,surf",
        seeds=2,
        budgets="6,12",
        segment_length=8,
        episode_length=40,
        per_level=1,
        test_per_level=1,
        ad_window=2,
        eval_pairs=40,
        ensemble=2,
        reward_epochs=2,
        surf_reward_update=2,
        reward_batch=8,
        ad_batch=16,
        progress=True,
    )
    base.update(kw)
    return RewardBenchOptions(**base)


def table_lines(report: str) -> list[str]:
    return [line for line in report.splitlines() if line.startswith("|")]


def summary_without_wall(path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def test_smoke_protocol_generates_trains_evaluates_and_reports(tmp_path, capsys):
    import io

    log = io.StringIO()
    report = run_bench(smoke(tmp_path), log=log)
    out = tmp_path / "out"
    text = report.read_text()
    progress = log.getvalue().splitlines()
    assert len(progress) == 2 and progress[0].startswith("[1/2] window-open seed 0 (generated data;")
    # every (method, seed, budget) row, with finite metrics in range
    rows = summary_without_wall(out / "summary.csv")
    assert sorted({(r["method"], r["seed"], r["budget"]) for r in rows}) == sorted(
        (m, s, b) for m in ("pebble", "adloss-norm", "surf") for s in ("0", "1") for b in ("6", "12")
    )
    for r in rows:
        assert 0 <= float(r["accuracy"]) <= 1 and -1 <= float(r["spearman"]) <= 1
        assert r["labels"] == r["budget"]  # the oracle answers every query
    surf = [r for r in rows if r["method"] == "surf"]
    assert all(r["epochs"] == "2" for r in surf)  # SURF's own schedule
    assert all(float(r["grad_aux"]) > 0 for r in rows if r["method"] == "adloss-norm")
    assert all(float(r["grad_aux"]) >= 0 for r in surf)  # 0 when no pseudo-label is confident enough
    assert all(r["grad_aux"] == "nan" for r in rows if r["method"] == "pebble")  # no auxiliary term
    # the report: tables per metric, paired tables against PEBBLE and SURF, labels to reach, a PNG per task
    for heading in ("## window-open", "### held-out preference accuracy", "### Spearman of segment returns",
                    "### success AUC", "Paired against pebble (accuracy)", "Paired against surf (accuracy)",
                    "Labels to reach PEBBLE's mean held-out accuracy at 12 labels", "Shared-layer gradient norms",
                    "Meta-World observation mode `goal-observable`"):  # fmt: skip
        assert heading in text, heading
    png = out / "curves-window-open.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "bench.json").read_text())["options"]["obs_mode"] == "goal-observable"
    with (out / "paired.csv").open() as f:
        paired = list(csv.DictReader(f))
    assert {(p["method"], p["baseline"]) for p in paired} == {
        ("adloss-norm", "pebble"), ("surf", "pebble"), ("adloss-norm", "surf")
    }  # fmt: skip
    # the same seeds again (from the cache): identical tables
    report2 = run_bench(smoke(tmp_path, "again"), log=io.StringIO())
    assert table_lines(report2.read_text()) == table_lines(text)
    assert summary_without_wall(tmp_path / "again" / "summary.csv") == rows
    # --report-only redraws from summary.csv
    (out / "report.md").unlink()
    assert table_lines(report_only(smoke(tmp_path)).read_text()) == table_lines(text)


def test_a_stopped_bench_goes_on_where_it_was(tmp_path):
    import io

    opts = smoke(tmp_path, methods="pebble,adloss")
    run_bench(opts, log=io.StringIO())
    full = summary_without_wall(tmp_path / "out" / "summary.csv")
    # keep only seed 0's rows, as a run stopped after its first job would have left them
    path = tmp_path / "out" / "summary.csv"
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        kept = [r for r in reader if r["seed"] == "0"]
        fields = reader.fieldnames
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(kept)
    log = io.StringIO()
    run_bench(opts, log=log)
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("1 of 2 (task, seed) jobs already in") and lines[1].startswith(
        "[2/2] window-open seed 1"
    )
    assert summary_without_wall(path) == full
    # other settings: the earlier rows do not count
    log = io.StringIO()
    run_bench(smoke(tmp_path, methods="pebble,adloss", reward_epochs=1), log=log)
    assert log.getvalue().startswith("[1/2]")


def test_data_is_cached_once_per_task_seed_and_settings(tmp_path):
    spec = DataSpec("button-press", 4, episode_length=30, per_level=1, test_per_level=1, k=2)
    data, cached = load_or_generate(spec, tmp_path)
    assert not cached and data.obs.shape == (6 + 6 + 2, 30, 39) and data.act.shape == (14, 30, 4)
    assert (data.split == SPLITS["policy"]).sum() == 2 and np.isin(data.level[:6], range(6)).all()
    again, cached = load_or_generate(spec, tmp_path)
    assert cached and np.array_equal(again.obs, data.obs) and np.array_equal(again.reward, data.reward)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    fresh, cached = load_or_generate(spec, None)  # generation is deterministic in the seed
    assert not cached and np.array_equal(fresh.obs, data.obs)
    other, _ = load_or_generate(DataSpec("button-press", 4, episode_length=30, per_level=1, test_per_level=1, k=3),
                                tmp_path)  # fmt: skip
    assert other.n == 15 and len(list(tmp_path.glob("*.npz"))) == 2
    # graded quality: the scripted expert's return beats the random level's
    expert, rand = (
        data.reward[(data.level == 0) & (data.split == 0)],
        data.reward[(data.level == 5) & (data.split == 0)],
    )
    assert expert.sum() > rand.sum()
    hidden, _ = load_or_generate(DataSpec("button-press", 4, obs_mode="goal-hidden", episode_length=30, per_level=1,
                                          test_per_level=1, k=2), tmp_path)  # fmt: skip
    assert np.all(hidden.obs[..., 36:39] == 0) and np.any(data.obs[..., 36:39] != 0)


def test_surf_in_the_bench_keeps_a_pool_of_ten_times_each_sessions_queries(monkeypatch):
    from trainer.aux_terms import PersistentPairPool

    seen = []
    original = PersistentPairPool.add

    def add(self, window, n, generator):
        seen.append(n)
        original(self, window, n, generator)
        seen.append(self.size)

    monkeypatch.setattr(PersistentPairPool, "add", add)
    data = separable_data()
    ev = held_out_of(data, 10, 50, seed=0)
    cfg = TrainConfig(algo="surf", seed=0, segment_length=10, ensemble=1, reward_batch=8, surf_reward_update=1)
    rows = run_method(data, cfg, [4, 12], ev)
    # sessions of 4 and 8 queries: 40 then 80 new pairs (--unlabelled-ratio 10), the first 40 kept: 120 held
    assert seen == [40, 40, 80, 120]
    assert [r["epochs"] for r in rows] == [1, 1]


def test_every_option_has_a_docstring_and_the_dispatcher_knows_the_command(capsys):
    from dataclasses import fields

    from prefstudy.cli import main as prefstudy_main
    from trainer.options import field_docs

    for cls in (RewardBenchOptions, TrainConfig):
        assert {f.name for f in fields(cls)} <= set(field_docs(cls)), cls
    assert prefstudy_main(["--help"]) == 0
    assert "reward-bench" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        prefstudy_main(["reward-bench", "--help"])
    assert "--report-only" in capsys.readouterr().out
