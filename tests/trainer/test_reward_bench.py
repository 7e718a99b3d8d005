"""The reward bench (trainer/lab/reward_bench.py, reward_data.py, reward_metrics.py, reward_report.py):
hand-computed metrics, method names and refusals, a reward model that separates a trivially separable set, and the
smoke protocol through generation, training, evaluation and report, twice with the same seeds (identical tables)
and resumed after a stop."""

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from trainer.cli import main as cli_main
from trainer.config import TrainConfig
from trainer.lab.reward_bench import (
    HeldOut,
    Method,
    RewardBenchOptions,
    parse_method,
    report_only,
    run_bench,
    run_method,
    sessions,
)
from trainer.lab.reward_data import SPLITS, BenchData, DataSpec, load_or_generate
from trainer.lab.reward_metrics import auc, average_ranks, labels_to_reach, pair_accuracy, spearman, t_interval
from trainer.lab.reward_report import verdict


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
    # ADLoss as the bench runs it: normalised Eq. 7 targets at the configured weight (Table 5's lambda 20)
    assert TrainConfig().lambda_ad == 20.0
    for algo, target in (("pebble", "raw"), ("adloss", "normalized")):
        cfg = TrainConfig(
            algo=algo, seed=0, segment_length=10, ensemble=2, reward_batch=32, ad_window=2, ad_batch=32,
            ad_target=target,
        )  # fmt: skip
        rows = run_method(data, cfg, [20, 60], ev)
        assert [r["budget"] for r in rows] == [20, 60]
        assert rows[-1]["accuracy"] > 0.9, (algo, rows)
        assert rows[-1]["spearman"] > 0.9 and rows[-1]["auc"] > 0.9
        if algo == "adloss":  # the term was really there, at full weight
            assert math.isfinite(rows[-1]["grad_ad"]) and rows[-1]["grad_ad"] > 0


def test_a_learnt_reward_scored_against_the_inverted_truth_is_wrong_on_nearly_every_pair():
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
    assert len(progress) == 2 and progress[0].startswith(
        "[1/2] window-open seed 0 (generated data, mean true return per level expert "
    )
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
    # measured (finite); at this tiny scale no pseudo-label reaches tau, so it is 0 here: the value is checked on
    # the separable set (test_surf_and_its_zero_weight_control_...)
    assert all(math.isfinite(float(r["grad_aux"])) for r in surf)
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
    # --report-only redraws from summary.csv: the same tables, and paired.csv to the last digit
    paired_bytes = (out / "paired.csv").read_bytes()
    (out / "report.md").unlink()
    (out / "paired.csv").unlink()
    assert table_lines(report_only(smoke(tmp_path)).read_text()) == table_lines(text)
    assert (out / "paired.csv").read_bytes() == paired_bytes


def strip_dmc_options(bench_json) -> None:
    """Make ``bench_json`` look like one written before the ``dmc_sac_*`` options were added."""
    meta = json.loads(bench_json.read_text())
    meta["options"] = {k: v for k, v in meta["options"].items() if not k.startswith("dmc_sac_")}
    bench_json.write_text(json.dumps(meta))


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
    # and as a run made before the dmc_sac_* options existed recorded its options (they take their defaults)
    strip_dmc_options(tmp_path / "out" / "bench.json")
    levels = json.loads((tmp_path / "out" / "bench.json").read_text())["data"]
    # the finished job's level figures come from bench.json: its data are not generated again to fill them
    (seed0,) = (tmp_path / "cache").glob("window-open-goal-observable-s0-*.npz")
    seed0.unlink()
    log = io.StringIO()
    run_bench(opts, log=log)
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("1 of 2 (task, seed) jobs already in") and lines[1].startswith(
        "[2/2] window-open seed 1"
    )
    assert summary_without_wall(path) == full
    assert not seed0.exists() and json.loads((tmp_path / "out" / "bench.json").read_text())["data"] == levels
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


def test_surf_and_its_zero_weight_control_share_the_schedule_and_differ_only_in_the_term():
    from trainer.lab.reward_bench import train_config

    opts = RewardBenchOptions(surf_reward_update=6, reward_batch=32, ensemble=2, segment_length=10)
    control = parse_method("surf-l0")
    assert control == Method("surf-l0", "surf", "raw", 0.0)
    assert train_config(opts, control, "window-open", 0).surf_lambda == 0.0
    assert train_config(opts, parse_method("surf"), "window-open", 0).surf_lambda == 1.0  # Table 4's lambda
    data = separable_data()
    ev = held_out_of(data, 10, 300, seed=0)
    base = dict(seed=0, segment_length=10, ensemble=2, reward_batch=32, surf_reward_update=6)
    surf = run_method(data, TrainConfig(algo="surf", **base), [20, 60], ev)
    l0 = run_method(data, TrainConfig(algo="surf", surf_lambda=0.0, **base), [20, 60], ev)
    assert [r["epochs"] for r in surf] == [r["epochs"] for r in l0] == [6, 6]  # SURF's schedule, no 97% stop
    # on a separable set the model is confident: some pseudo-labels pass tau 0.95 and the term has a gradient
    assert math.isfinite(surf[-1]["grad_surf"]) and surf[-1]["grad_surf"] > 0, surf
    # weight 0: the term is computed (same random draws) but contributes exactly nothing
    assert all(r["grad_surf"] == 0.0 for r in l0)
    assert surf[-1]["accuracy"] > 0.9 and l0[-1]["accuracy"] > 0.9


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
    text = capsys.readouterr().out
    assert "--report-only" in text and "--dmc-sac-checkpoints" in text
    assert "option_strings" not in text  # a bare % in a docstring makes argparse dump the action instead
    with pytest.raises(SystemExit):
        prefstudy_main(["train", "--help"])
    text = capsys.readouterr().out
    assert "(early stop at 97% accuracy)" in " ".join(text.split()) and "option_strings" not in text


# ---------------------------------------------------------------------------------------------------------------
# No held-out leak: the splits never share a placement
# ---------------------------------------------------------------------------------------------------------------


def segment_keys(data: BenchData, split: str, length: int) -> set[bytes]:
    """Every ``length``-step segment (obs and actions) of ``split``'s trajectories, as bytes."""
    part = data.part(split)
    x = np.concatenate([part.obs, part.act], -1)
    return {x[i, t : t + length].tobytes() for i in range(part.n) for t in range(x.shape[1] - length + 1)}


def test_no_held_out_segment_equals_a_training_or_policy_segment(tmp_path):
    # seed 42: drawing every reset's placement from all 50 (the earlier scheme) gives the training and the held-out
    # expert trajectory the same placement, and the deterministic expert then the same trajectory, bit for bit
    spec = DataSpec("window-open", 42, episode_length=20, per_level=1, test_per_level=1, k=1)
    data, _ = load_or_generate(spec, None)
    held = segment_keys(data, "test", 8)
    assert len(held) == 6 * 13  # no two held-out segments alike either
    assert not held & segment_keys(data, "train", 8)
    assert not held & segment_keys(data, "policy", 8)


def test_placements_are_disjoint_between_splits_by_hand():
    from trainer.lab.reward_data import placements

    rng = np.random.default_rng(0)
    got = placements({"train": 18, "test": 12, "policy": 5}, 50, rng)
    assert [len(got[k]) for k in ("train", "test", "policy")] == [18, 12, 5]
    assert len({p for v in got.values() for p in v}) == 35  # all fit: every trajectory its own placement
    # more trajectories than placements: blocks in proportion (10 x 6/12 = 5, 10 x 4/12 = 3.33, 10 x 2/12 = 1.67
    # -> 5, 3, 1, plus the largest remainder to policy: 5, 3, 2), each split cycling through its own block
    got = placements({"train": 6, "test": 4, "policy": 2}, 10, rng)
    blocks = {k: set(v) for k, v in got.items()}
    assert [len(blocks[k]) for k in ("train", "test", "policy")] == [5, 3, 2]
    assert not (blocks["train"] & blocks["test"]) and not (blocks["train"] | blocks["test"]) & blocks["policy"]
    assert got["train"][5] == got["train"][0] and got["test"][3] == got["test"][0]
    with pytest.raises(ValueError, match="3 splits need disjoint placements but the task has only 2"):
        placements({"train": 1, "test": 1, "policy": 1}, 2, rng)


def test_goal_hidden_expert_reads_the_goal_observable_observation_of_the_same_placement():
    import warnings

    import metaworld.policies

    from trainer.envs import MetaWorldEnv
    from trainer.lab.reward_data import expert_input

    # sweep-into's scripted expert steers by the goal: with the goal zeroed it would act differently
    hidden = MetaWorldEnv("sweep-into", seed=3, obs_mode="goal-hidden")
    seen = MetaWorldEnv("sweep-into", seed=3, obs_mode="goal-observable")
    policy = metaworld.policies.SawyerSweepIntoV3Policy()
    obs_h, _ = hidden.reset()
    seen.restore(hidden.episode_context(), hidden.physics_state())  # the same placement and state, goal visible
    obs_o = seen._env._get_obs().astype(np.float32)
    assert np.all(obs_h[36:39] == 0) and np.any(obs_o[36:39] != 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        blind = 0
        for _ in range(120):
            np.testing.assert_allclose(expert_input(hidden, obs_h, True), obs_o.astype(np.float64), atol=1e-6)
            a = np.clip(policy.get_action(expert_input(hidden, obs_h, True)), -1, 1)
            # the same action up to the float32 rounding of the goal in the observable observation
            np.testing.assert_allclose(a, np.clip(policy.get_action(obs_o.astype(np.float64)), -1, 1), atol=1e-4)
            blind += int(np.abs(np.clip(policy.get_action(obs_h.astype(np.float64)), -1, 1) - a).max() > 1e-2)
            obs_h, *_ = hidden.step(a)
            obs_o, *_ = seen.step(a)
    assert blind > 0  # the expert does read the goal: the zeroed observation would have made it act otherwise
    hidden.close()
    seen.close()


def test_goal_hidden_reset_seed_fixes_the_placement():
    from trainer.envs import MetaWorldEnv

    env = MetaWorldEnv("window-open", seed=0, obs_mode="goal-hidden")
    env.reset(seed=7)
    first = env.episode_context()
    env.reset()
    other = env.episode_context()
    env.reset(seed=7)
    assert np.array_equal(env.episode_context(), first) and not np.array_equal(other, first)
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Merging runs split over processes
# ---------------------------------------------------------------------------------------------------------------


def test_runs_split_by_task_merge_into_the_report_of_one_run(tmp_path):
    import io

    both = smoke(tmp_path, "both", tasks="window-open,button-press", methods="pebble,adloss-norm", seeds=1)
    whole = run_bench(both, log=io.StringIO()).read_text()
    for name, task in (("a", "window-open"), ("b", "button-press")):
        run_bench(smoke(tmp_path, name, tasks=task, methods="pebble,adloss-norm", seeds=1), log=io.StringIO())
    merged = smoke(tmp_path, "merged", merge=f"{tmp_path / 'a'},{tmp_path / 'b'}")
    text = report_only(merged).read_text()
    assert table_lines(text) == table_lines(whole)
    assert summary_without_wall(tmp_path / "merged" / "summary.csv") == summary_without_wall(
        tmp_path / "both" / "summary.csv"
    )
    meta = json.loads((tmp_path / "merged" / "bench.json").read_text())
    assert meta["options"]["tasks"] == "window-open,button-press" and len(meta["merged_from"]) == 2
    assert "summed over the 2 merged runs" in text
    # a rerun of the whole with the merged directory as --out finds every job done
    log = io.StringIO()
    run_bench(smoke(tmp_path, "merged", tasks="window-open,button-press", methods="pebble,adloss-norm", seeds=1),
              log=log)  # fmt: skip
    assert log.getvalue().startswith("2 of 2 (task, seed) jobs already in")
    # refusals: the same job twice, other settings, one directory, merge without --report-only
    with pytest.raises(ValueError, match="window-open seed 0 is in both"):
        report_only(smoke(tmp_path, "x", merge=f"{tmp_path / 'a'},{tmp_path / 'both'}"))
    run_bench(smoke(tmp_path, "c", tasks="button-press", methods="pebble,adloss-norm", seeds=1, reward_epochs=1),
              log=io.StringIO())  # fmt: skip
    with pytest.raises(ValueError, match=r"other settings than .*: reward_epochs"):
        report_only(smoke(tmp_path, "x", merge=f"{tmp_path / 'a'},{tmp_path / 'c'}"))
    with pytest.raises(ValueError, match="at least two run directories"):
        report_only(smoke(tmp_path, "x", merge=str(tmp_path / "a")))
    with pytest.raises(ValueError, match="--merge only goes with --report-only"):
        run_bench(smoke(tmp_path, "x", merge=f"{tmp_path / 'a'},{tmp_path / 'b'}"), log=io.StringIO())


def test_runs_split_by_seed_merge_with_every_seeds_levels_also_from_an_old_bench_json(tmp_path):
    import io

    whole = run_bench(smoke(tmp_path, "whole", methods="pebble,adloss-norm"), log=io.StringIO()).read_text()
    run_bench(smoke(tmp_path, "a", methods="pebble,adloss-norm", seeds=1), log=io.StringIO())
    run_bench(smoke(tmp_path, "b", methods="pebble,adloss-norm", seeds=1, first_seed=1), log=io.StringIO())
    strip_dmc_options(tmp_path / "a" / "bench.json")  # one source from before the dmc_sac_* options
    text = report_only(smoke(tmp_path, "merged", merge=f"{tmp_path / 'a'},{tmp_path / 'b'}")).read_text()
    assert table_lines(text) == table_lines(whole)
    assert summary_without_wall(tmp_path / "merged" / "summary.csv") == summary_without_wall(
        tmp_path / "whole" / "summary.csv"
    )
    got = json.loads((tmp_path / "merged" / "bench.json").read_text())["data"]["window-open"]
    want = json.loads((tmp_path / "whole" / "bench.json").read_text())["data"]["window-open"]
    assert sorted(got["return"]) == ["0", "1"] and got == want  # both sources' seeds, not the last one's


# ---------------------------------------------------------------------------------------------------------------
# DMC quadruped: data from checkpoints of a SAC run on the true reward
# ---------------------------------------------------------------------------------------------------------------

QUADRUPED = "quadruped-lift-front-right-leg"
# the quadruped's episodes are 500 steps and rows get their reward at episode ends, so the first update is at
# step 501: both checkpoints come after it (20 and 60 updates), so they are two trained, different actors
TINY_SAC = dict(dmc_sac_checkpoints="520,560", dmc_sac_seed_steps=500, dmc_sac_hidden=16, dmc_sac_depth=1,
                dmc_sac_batch=16)  # fmt: skip


def test_dmc_smoke_trains_sac_then_generates_trains_evaluates_and_reports(tmp_path):
    import io

    log = io.StringIO()
    opts = smoke(tmp_path, tasks=QUADRUPED, **TINY_SAC)
    report = run_bench(opts, log=log)
    lines = log.getvalue().splitlines()
    # the SAC run first, with progress lines (steps/s, time left), then one line per seed with the level returns
    assert lines[0].startswith(f"SAC on {QUADRUPED}'s true reward") and "checkpoints at 520, 560" in lines[0]
    assert f"SAC {QUADRUPED}: step 560/560," in lines[1] and "env steps/s" in lines[1] and "min left" in lines[1]
    assert lines[2].startswith(f"[1/2] {QUADRUPED} seed 0 (generated data, mean true return per level sac-560 ")
    assert lines[3].startswith(f"[2/2] {QUADRUPED} seed 1 (generated data,") and len(lines) == 4
    cache = tmp_path / "cache"
    assert len(list(cache.glob("sac-*.pt"))) == 1 and len(list(cache.glob(f"{QUADRUPED}-*.npz"))) == 2
    assert not list(cache.glob("*.tmp.*"))
    actors = torch.load(next(cache.glob("sac-*.pt")), weights_only=True)["actors"]
    assert not all(torch.equal(actors[520][k], actors[560][k]) for k in actors[560])  # the updates ran
    rows = summary_without_wall(tmp_path / "out" / "summary.csv")
    assert len(rows) == 3 * 2 * 2 and all(0 <= float(r["accuracy"]) <= 1 for r in rows)
    assert all(r["labels"] == r["budget"] for r in rows)
    meta = json.loads((tmp_path / "out" / "bench.json").read_text())
    sac = meta["dmc_sac"][QUADRUPED]
    assert (sac["checkpoints"], sac["hidden"], sac["depth"], sac["cached"]) == ([520, 560], 16, 1, False)
    assert sac["steps_per_s"] > 0 and set(sac["train_return_at"]) == {"520", "560"}
    assert all(math.isfinite(v) for v in sac["train_return_at"].values())  # an episode had ended
    levels = ["sac-560", "sac-520", "sac-560-mix-0.5", "random"]
    assert meta["data"][QUADRUPED]["levels"] == levels and set(meta["data"][QUADRUPED]["return"]) == {"0", "1"}
    text = report.read_text()
    for heading in (f"## {QUADRUPED}", "the stochastic policies of one SAC run on the true reward",
                    "| sac-560-mix-0.5 |", "### success AUC", "Paired against pebble (accuracy)"):  # fmt: skip
        assert heading in text, heading
    assert "Meta-World observation mode" not in text
    assert (tmp_path / "out" / f"curves-{QUADRUPED}.png").read_bytes()[:4] == b"\x89PNG"
    # again with the same seeds: the SAC run and the data come from the cache, the tables are identical
    log = io.StringIO()
    report2 = run_bench(smoke(tmp_path, "again", tasks=QUADRUPED, **TINY_SAC), log=log)
    again = log.getvalue().splitlines()
    assert len(again) == 2 and all("(cached data," in line for line in again)
    assert json.loads((tmp_path / "again" / "bench.json").read_text())["dmc_sac"][QUADRUPED]["cached"] is True
    assert table_lines(report2.read_text()) == table_lines(text)
    assert summary_without_wall(tmp_path / "again" / "summary.csv") == rows


def test_dmc_data_is_fixed_by_its_seed_keyed_by_the_sac_run_and_never_repeats_a_segment(tmp_path):
    from trainer.lab.reward_data import DMCDataSpec, SACDataSpec, load_or_train_sac

    sac = SACDataSpec(QUADRUPED, checkpoints=(520, 560), seed_steps=500, hidden=16, depth=1, batch_size=16)
    spec = DMCDataSpec(QUADRUPED, 3, sac, episode_length=30, per_level=2, test_per_level=2, k=2)
    data, cached = load_or_generate(spec, tmp_path)
    assert not cached and data.obs.shape == (4 * 4 + 2, 30, 78) and data.act.shape == (18, 30, 12)
    assert np.abs(data.act).max() <= 1 and set(np.unique(data.success)) <= {0.0, 1.0}
    # a fresh SAC run and fresh data (no cache) are the same, bit for bit: the seeds fix both
    run_a, _ = load_or_train_sac(sac, None)
    run_b, hit = load_or_train_sac(sac, tmp_path)
    assert hit and all(torch.equal(run_a["actors"][560][k], run_b["actors"][560][k]) for k in run_a["actors"][560])
    # ... and it trained: the two kept actors differ (60 updates against 20), after a finished episode
    assert not all(torch.equal(run_a["actors"][520][k], run_a["actors"][560][k]) for k in run_a["actors"][560])
    assert all(math.isfinite(v) for v in run_a["log"]["train_return_at"].values())
    fresh, _ = load_or_generate(spec, None)
    assert np.array_equal(fresh.obs, data.obs) and np.array_equal(fresh.reward, data.reward)
    # the cache key holds everything that determines the data: another SAC setting is another file
    other = DMCDataSpec(QUADRUPED, 3, replace(sac, lr=1e-4), episode_length=30, per_level=2, test_per_level=2, k=2)
    assert other.key() != spec.key() and replace(sac, lr=1e-4).key() != sac.key()
    assert DMCDataSpec(QUADRUPED, 3, sac, episode_length=30, per_level=2, test_per_level=2, k=2).key() == spec.key()
    # no held-out segment repeats a training or policy one, nor comes close (the obs are egocentric, so a
    # deterministic policy would repeat itself from every heading; these policies sample their actions)
    held = segment_keys(data, "test", 8)
    assert len(held) == 8 * 23
    assert not held & segment_keys(data, "train", 8) and not held & segment_keys(data, "policy", 8)

    def segs(split):
        p = data.part(split)
        x = np.concatenate([p.obs, p.act], -1)
        return np.stack([x[i, t : t + 8].ravel() for i in range(p.n) for t in range(x.shape[1] - 7)])

    test, train = segs("test"), segs("train")
    nearest = np.sqrt(((test[:, None, :] - train[None, :, :]) ** 2).sum(-1)).min()
    assert nearest > 0.1
    # another seed: other data
    seed4, _ = load_or_generate(DMCDataSpec(QUADRUPED, 4, sac, episode_length=30, per_level=2, test_per_level=2, k=2),
                                tmp_path)  # fmt: skip
    assert not np.array_equal(seed4.act, data.act)


def test_dmc_options_are_checked_with_the_option_named():
    from trainer.lab.reward_bench import check_options

    with pytest.raises(ValueError, match="--dmc-sac-checkpoints must be positive and strictly increasing"):
        check_options(RewardBenchOptions(tasks=QUADRUPED, dmc_sac_checkpoints="200,100"))
    with pytest.raises(ValueError, match=r"--dmc-sac-seed-steps must be in \(0, 100\)"):
        check_options(RewardBenchOptions(tasks=QUADRUPED, dmc_sac_checkpoints="100", dmc_sac_seed_steps=100))
    # checkpoints before the first update (step 501 here: 500-step episodes, rewards at episode ends) are the
    # initial actor: all of them, or two of them, are refused; one, then trained ones, is fine
    for bad in ("100,200,400", "100,400,900", "300,500"):
        with pytest.raises(ValueError, match=rf"--dmc-sac-checkpoints {bad}: the SAC run's first update is at env "
                                             r"step 501 .* would all be its initial actor"):  # fmt: skip
            check_options(RewardBenchOptions(tasks=QUADRUPED, dmc_sac_checkpoints=bad, dmc_sac_seed_steps=50))
    check_options(RewardBenchOptions(tasks=QUADRUPED, dmc_sac_checkpoints="100,501", dmc_sac_seed_steps=50))
    with pytest.raises(ValueError, match="first update is at env step 2001"):
        check_options(
            RewardBenchOptions(tasks=QUADRUPED, dmc_sac_checkpoints="1000,1500,3000", dmc_sac_seed_steps=2000)
        )
    for option, kw in (("--dmc-sac-hidden", {"dmc_sac_hidden": 0}), ("--dmc-sac-depth", {"dmc_sac_depth": -1}),
                       ("--dmc-sac-batch", {"dmc_sac_batch": 0}), ("--dmc-sac-lr", {"dmc_sac_lr": 0.0})):  # fmt: skip
        with pytest.raises(ValueError, match=f"{option} must be positive"):
            check_options(RewardBenchOptions(tasks=QUADRUPED, **kw))
    # the episode is the env's 500 steps at most: refused here, before the SAC run
    with pytest.raises(ValueError, match=f"--episode-length 501 exceeds the {QUADRUPED} env's 500 steps"):
        check_options(RewardBenchOptions(tasks=QUADRUPED, episode_length=501))
    with pytest.raises(ValueError, match=r"reward bench task must be one of .*quadruped-lift-front-right-leg"):
        check_options(RewardBenchOptions(tasks="quadruped-walk"))


def test_processes_sharing_a_cache_train_the_sac_run_once_and_never_leave_a_partial_file(tmp_path, monkeypatch):
    import io
    import threading
    import time

    from trainer.lab import reward_data
    from trainer.lab.reward_data import SACDataSpec, load_or_train_sac

    spec = SACDataSpec(QUADRUPED, checkpoints=(520, 560), seed_steps=500, hidden=16, depth=1, batch_size=16)
    calls = []

    def slow_train(s, log=None):  # stands in for the 17-minute run; what it returns is written and read back
        calls.append(s)
        time.sleep(0.5)
        return {"actors": {560: {"w": torch.arange(3.0)}}, "log": {"wall_s": 0.5}}

    monkeypatch.setattr(reward_data, "train_sac", slow_train)
    got: list = [None, None]

    def one(i):  # each call opens the lock file itself, as another process would (flock is per open file)
        got[i] = load_or_train_sac(spec, tmp_path, log=io.StringIO())

    threads = [threading.Thread(target=one, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1  # the second waited for the first and read its file
    assert sorted(cached for _, cached in got) == [False, True]
    assert all(torch.equal(r["actors"][560]["w"], torch.arange(3.0)) for r, _ in got)
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".pt"] == [f"{spec.key()}.pt"]  # no temporary left
