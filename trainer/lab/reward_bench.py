"""``prefstudy reward-bench``: how well each method's reward model learns the task's reward from a number of labels,
offline, with many seeds: ADLoss's claim is about the reward model, and that part needs no agent.

For each task and seed (data: ``trainer/lab/reward_data.py``, cached) and each method, on the SAME code path as the
online trainer (``trainer.aux_terms.reward_update``: the algorithm's terms, its schedule, ``RewardModel.fit``):

1. the trajectories go into an :class:`~trainer.buffer.EpisodeWindow` in the order train pool, then the
   action-distance policy's ``k`` rollouts (so they are the window's most recent episodes, what ADLoss reads);
2. feedback sessions: pairs drawn by ``trainer.queries.select_queries`` (uniform, or disagreement after the first
   session, as PEBBLE draws them), labelled by a scripted teacher (``trainer.teachers``: oracle, mistake, ...),
   added to D_h, then one reward update; the sessions end exactly at each budget (``--budgets``), each session at
   most ``--queries-per-session`` pairs (default: one session per budget step);
3. after the session that reaches a budget, the reward model (ensemble mean) is scored on held-out pairs drawn from
   the test trajectories (never queried): preference accuracy against the true return, Spearman rank correlation
   of predicted and true segment returns, and the AUC of the predicted return for segments that reach success
   (at any step) against those that do not.

Every method of a seed starts from the same reward-model weights, sees the same pool, the same uniform pairs and
the same teacher draws, so differences are paired by seed. ``report.md`` gives per task and budget the mean and a
95% t interval over seeds, paired differences against PEBBLE and SURF, and the labels each method needs to reach
PEBBLE's mean accuracy at the largest budget; ``summary.csv`` has one row per (task, method, seed, budget);
``curves-<task>.png`` the three metrics against labels. The metrics are in ``trainer/lab/reward_metrics.py``,
the report in ``trainer/lab/reward_report.py``.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.aux_terms import TermState, reward_update
from trainer.buffer import EpisodeWindow
from trainer.config import ALGOS, TrainConfig
from trainer.envs import DMC_TASKS
from trainer.lab.reward_data import (
    LEVEL_NAMES,
    BenchData,
    DataSpec,
    DMCDataSpec,
    SACDataSpec,
    level_returns,
    level_success,
    load_or_generate,
    load_or_train_sac,
)
from trainer.lab.reward_metrics import auc, pair_accuracy, spearman
from trainer.lab.reward_report import SUMMARY_COLUMNS, read_summary, write_report, write_summary
from trainer.queries import SAMPLINGS, select_queries, take
from trainer.reward_model import PreferenceData, RewardModel
from trainer.teachers import PRESETS, make_teacher


@dataclass
class RewardBenchOptions:
    """``prefstudy reward-bench``: offline reward learning from a scripted teacher's labels on Meta-World trajectories
    of graded quality (scripted experts with noise and random actions), each method on the online trainer's code
    path, scored on held-out pairs over many seeds."""

    out: str = "runs/reward-bench"
    """Directory for report.md, summary.csv, curves-<task>.png and bench.json."""
    cache: str = "runs/reward-bench-cache"
    """Directory of the generated trajectories (one npz per task, seed and data settings) and of the DMC data's SAC
    runs (one sac-*.pt per run settings); reused when present. Processes may share it: each file is written under a
    name of the writer's own and renamed, and a SAC run another process is training is waited for, not repeated."""
    tasks: str = "window-open,door-open,button-press,drawer-open"
    """Comma-separated tasks: Meta-World ones (window-open, ...) and quadruped-lift-front-right-leg (DMC, whose data
    come from checkpoints of a SAC run on the true reward, made first and cached: the --dmc-sac-* options)."""
    methods: str = "pebble,adloss,adloss-norm,surf"
    """Comma-separated methods: an --algo of prefstudy train (not sac), optionally with -norm (ADLoss's normalised
    Eq. 7 targets) and -l<lambda> (the weight of its auxiliary term), e.g. adloss-norm-l3."""
    seeds: int = 10
    """Seeds 0..seeds-1 per task (each its own data, initial weights, pairs and teacher draws)."""
    first_seed: int = 0
    """Seed the range starts at."""
    budgets: str = "25,50,100,200,400"
    """Comma-separated label budgets, increasing; scored after the session that reaches each."""
    queries_per_session: int = 0
    """Largest feedback session (0: one session per budget step, e.g. 25, 25, 50, 100, 200)."""
    sampling: str = "uniform"
    """Query selection after the first (uniform) session: uniform, disagreement or entropy."""
    teacher: str = "oracle"
    """Scripted teacher preset: oracle, mistake (Appendix H), noisy, skip, myopic, equal."""
    obs_mode: str = "goal-observable"
    """Meta-World observation mode of the data: goal-observable or goal-hidden (see prefstudy train)."""
    segment_length: int = 25
    """Steps per queried (and held-out) segment."""
    episode_length: int = 250
    """Steps per generated trajectory (Meta-World's experts succeed within about 100)."""
    per_level: int = 3
    """Training-pool trajectories per behaviour level (expert, noise 0.5, noise 2, mix 0.5, mix 0.85, random)."""
    test_per_level: int = 2
    """Held-out trajectories per behaviour level."""
    ad_window: int = 5
    """k: rollouts of the action-distance policy (the window's most recent episodes, Table 5)."""
    ad_level: str = "noise-0.5"
    """Behaviour level whose rollouts stand for the agent's current policy (ADLoss's trajectories)."""
    eval_pairs: int = 1000
    """Held-out pairs per seed (2 x as many held-out segments for the rank correlation and AUC)."""
    ensemble: int = 3
    """Reward-model ensemble members."""
    reward_epochs: int = 10
    """Maximum reward-model epochs per session for every method but SURF (stopping at 97 percent accuracy)."""
    surf_reward_update: int = 20
    """SURF's epochs per session (no accuracy stop)."""
    reward_batch: int = 128
    """Reward-model minibatch of labelled pairs."""
    lambda_ad: float = 20.0
    """ADLoss's weight (Table 5) where a method name gives none."""
    ad_batch: int = 256
    """State pairs per member per step for ADLoss and the other embedding terms."""
    threads: int = 1
    """torch threads."""
    progress: bool = True
    """Print a line per (task, seed) with the time left."""
    dmc_sac_checkpoints: str = "2500,5000,10000,20000"
    """DMC data: env steps at which the SAC run on the true reward keeps its actor (the last ends the run); the
    levels are these policies latest first, the latest with half its actions random, and random actions."""
    dmc_sac_hidden: int = 256
    """DMC data: hidden units per layer of the SAC run's actor and critic (the paper's DMC agent: 1024)."""
    dmc_sac_depth: int = 3
    """DMC data: hidden layers of the SAC run's actor and critic (the paper's DMC agent: 2)."""
    dmc_sac_batch: int = 512
    """DMC data: the SAC run's minibatch."""
    dmc_sac_lr: float = 3e-4
    """DMC data: the SAC run's learning rate."""
    dmc_sac_seed_steps: int = 1000
    """DMC data: uniform random steps before the SAC run's first update."""
    dmc_sac_seed: int = 0
    """DMC data: the SAC run's seed (one run serves every seed of the bench)."""
    merge: str = ""
    """With --report-only: comma-separated --out directories of runs with the same settings on other (task, seed)
    jobs (e.g. the tasks split over two processes), merged into --out's summary.csv and bench.json first."""


@dataclass(frozen=True)
class Method:
    """A method of the bench: an algorithm with its options (the name is what the tables show)."""

    name: str
    algo: str
    ad_target: str = "raw"
    weight: float | None = None


def parse_method(name: str) -> Method:
    """``ALGO[-norm][-l<lambda>]`` -> :class:`Method`; raises ValueError naming what is wrong."""
    rest, weight, target = name, None, "raw"
    head, _, tail = rest.rpartition("-l")
    if head and tail and tail.replace(".", "", 1).isdigit():
        rest, weight = head, float(tail)
    if rest.endswith("-norm"):
        rest, target = rest[: -len("-norm")], "normalized"
    if rest not in ALGOS or rest == "sac":
        algos = ", ".join(a for a in ALGOS if a != "sac")
        raise ValueError(f"unknown reward-bench method {name!r}: the algorithm must be one of {algos}")
    if target == "normalized" and rest not in ("adloss", "adloss-tloss"):
        raise ValueError(f"method {name!r}: -norm applies only to adloss's action-distance targets")
    return Method(name, rest, target, weight)


def parse_ints(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated integers, got {text!r}") from None
    if not values or any(v <= 0 for v in values) or values != sorted(set(values)):
        raise ValueError(f"{what} must be positive and strictly increasing, got {text!r}")
    return values


def check_options(o: RewardBenchOptions) -> tuple[list[str], list[Method], list[int]]:
    tasks = [t.strip() for t in o.tasks.split(",") if t.strip()]
    if not tasks:
        raise ValueError("--tasks names no task")
    methods = [parse_method(m.strip()) for m in o.methods.split(",") if m.strip()]
    if not methods:
        raise ValueError("--methods names no method")
    if len({m.name for m in methods}) != len(methods):
        raise ValueError(f"--methods names a method twice: {o.methods!r}")
    budgets = parse_ints(o.budgets, "--budgets")
    if o.sampling not in SAMPLINGS:
        raise ValueError(f"--sampling must be one of {', '.join(SAMPLINGS)}, got {o.sampling!r}")
    if o.sampling != "uniform" and o.ensemble < 2:
        raise ValueError(f"--sampling {o.sampling} needs an ensemble of at least 2 members")
    if o.teacher not in PRESETS:
        raise ValueError(f"--teacher must be one of {', '.join(PRESETS)}, got {o.teacher!r}")
    for name in ("seeds", "segment_length", "eval_pairs", "ensemble", "reward_epochs", "reward_batch", "ad_batch"):
        if getattr(o, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(o, name)}")
    if o.segment_length > o.episode_length:
        raise ValueError(f"--segment-length {o.segment_length} exceeds --episode-length {o.episode_length}")
    if o.queries_per_session < 0 or o.first_seed < 0 or o.threads < 0:
        raise ValueError("--queries-per-session, --first-seed and --threads must be >= 0")
    for t in tasks:
        data_spec(o, t, 0).check()
    return tasks, methods, budgets


def sac_spec(o: RewardBenchOptions, task: str) -> SACDataSpec:
    """The SAC run whose checkpoints make the DMC ``task``'s data."""
    return SACDataSpec(
        task=task,
        checkpoints=tuple(parse_ints(o.dmc_sac_checkpoints, "--dmc-sac-checkpoints")),
        seed=o.dmc_sac_seed,
        seed_steps=o.dmc_sac_seed_steps,
        hidden=o.dmc_sac_hidden,
        depth=o.dmc_sac_depth,
        batch_size=o.dmc_sac_batch,
        lr=o.dmc_sac_lr,
    )


def data_spec(o: RewardBenchOptions, task: str, seed: int) -> DataSpec | DMCDataSpec:
    if task in DMC_TASKS:
        return DMCDataSpec(
            task=task,
            seed=seed,
            sac=sac_spec(o, task),
            episode_length=o.episode_length,
            per_level=o.per_level,
            test_per_level=o.test_per_level,
            k=o.ad_window,
        )
    return DataSpec(
        task=task,
        seed=seed,
        obs_mode=o.obs_mode,
        episode_length=o.episode_length,
        per_level=o.per_level,
        test_per_level=o.test_per_level,
        k=o.ad_window,
        ad_level=o.ad_level,
    )


def train_config(o: RewardBenchOptions, m: Method, task: str, seed: int) -> TrainConfig:
    """The TrainConfig whose reward-learning fields the online trainer would use for this method."""
    cfg = TrainConfig(
        algo=m.algo,
        env=f"dmc/{task}" if task in DMC_TASKS else f"metaworld/{task}",
        metaworld_obs=o.obs_mode,
        teacher=o.teacher,
        seed=seed,
        segment_length=o.segment_length,
        sampling=o.sampling,
        reward_epochs=o.reward_epochs,
        reward_batch=o.reward_batch,
        ensemble=o.ensemble,
        lambda_ad=o.lambda_ad,
        ad_window=o.ad_window,
        ad_target=m.ad_target,
        ad_batch=o.ad_batch,
        surf_reward_update=o.surf_reward_update,
        queries_per_session=o.queries_per_session or None,
    )
    if m.weight is not None:
        if m.algo in ("adloss", "adloss-tloss"):
            cfg = replace(cfg, lambda_ad=m.weight)
        elif m.algo == "surf":
            cfg = replace(cfg, surf_lambda=m.weight)
        elif m.algo == "tloss":
            cfg = replace(cfg, tloss_lambda=m.weight)
        else:
            cfg = replace(cfg, lambda_aux=m.weight)
    return cfg


# ---------------------------------------------------------------------------------------------------------------
# One method on one (task, seed)
# ---------------------------------------------------------------------------------------------------------------


def window_of(data: BenchData, splits: tuple[str, ...]) -> EpisodeWindow:
    """The trajectories of ``splits``, in that order, as an episode window (no physics states: nothing renders)."""
    parts = [data.part(s) for s in splits]
    n = sum(p.n for p in parts)
    _, length, obs_dim = data.obs.shape
    w = EpisodeWindow(n, length, obs_dim, data.act.shape[-1], 0, 0)
    empty = np.zeros(0)
    for p in parts:
        for i in range(p.n):
            w.begin_episode(empty)
            for t in range(length):
                w.add_step(p.obs[i, t], p.act[i, t], float(p.reward[i, t]), float(p.success[i, t]), empty)
            w.end_episode()
    return w


@dataclass
class HeldOut:
    """Held-out segments [2, P, H, obs+act] and their true returns [2, P] and success [2, P]."""

    x: torch.Tensor
    returns: np.ndarray
    success: np.ndarray


def held_out(data: BenchData, length: int, pairs: int, seed: int) -> HeldOut:
    test = data.part("test")
    w = window_of(data, ("test",))
    rng = np.random.default_rng([seed, 1901])
    xs, rs, ss = [], [], []
    for _ in range(2):
        seg = w.sample_segments(pairs, length, rng)
        slots = w.slot_of(seg.episode)
        t = seg.start[:, None] + np.arange(length)[None, :]
        xs.append(np.concatenate([seg.obs, seg.act], -1))
        rs.append(seg.true_reward.sum(1))
        ss.append(test.success[slots[:, None], t].max(1) > 0)
    return HeldOut(torch.from_numpy(np.stack(xs).astype(np.float32)), np.stack(rs), np.stack(ss))


@torch.no_grad()
def score(model: RewardModel, ev: HeldOut) -> dict[str, float]:
    pred = np.stack([model.predicted_returns(ev.x[i]).mean(0).numpy() for i in range(2)]).astype(np.float64)
    return {
        "accuracy": pair_accuracy(pred[0], pred[1], ev.returns[0], ev.returns[1]),
        "spearman": spearman(pred.ravel(), ev.returns.ravel()),
        "auc": auc(pred.ravel(), ev.success.ravel()),
    }


def sessions(budgets: list[int], per_session: int) -> list[int]:
    """Session sizes ending exactly at each budget, none larger than ``per_session`` (0: no limit)."""
    out, done = [], 0
    for b in budgets:
        while done < b:
            n = b - done if per_session <= 0 else min(per_session, b - done)
            out.append(n)
            done += n
    return out


def run_method(
    data: BenchData, cfg: TrainConfig, budgets: list[int], ev: HeldOut, per_session: int = 0
) -> list[dict[str, float]]:
    """Sessions up to each budget for one method; one row of metrics per budget (plus the last update's stats)."""
    seed = cfg.seed
    window = window_of(data, ("train", "policy"))
    obs_dim, act_dim = data.obs.shape[-1], data.act.shape[-1]
    torch.manual_seed(seed)  # every method of a seed starts from the same weights
    model = RewardModel(obs_dim, act_dim, cfg.ensemble, lr=cfg.reward_lr, batch_size=cfg.reward_batch)
    prefs = PreferenceData(budgets[-1], cfg.segment_length, obs_dim, act_dim)
    rng = np.random.default_rng(seed)
    teacher = make_teacher(cfg.teacher, np.random.default_rng(seed + 3))
    generator = torch.Generator().manual_seed(seed + 2)
    state = TermState()
    mean_return = float(window.true_reward[: window.n_complete].sum(1).mean())
    rows: list[dict[str, float]] = []
    used, first = 0, True
    for n in sessions(budgets, per_session):
        method = "uniform" if first else cfg.sampling
        pairs = select_queries(method, window, n, cfg.segment_length, rng, model)
        teacher.set_margin(mean_return, cfg.segment_length, window.T)
        answer = teacher.label(pairs.seg0.true_reward, pairs.seg1.true_reward)
        keep = np.flatnonzero(answer.answered)
        prefs.add(take(pairs.seg0, keep), take(pairs.seg1, keep), answer.labels[keep])
        used += n
        first = False
        stats = None
        if prefs.size > 0:  # SURF's unlabelled draw is --unlabelled-ratio x this session's queries, as online
            stats = reward_update(replace(cfg, queries_per_session=n), model, prefs, window, state, generator)
        if used in budgets:
            row: dict[str, float] = {"budget": used, "labels": prefs.size, **score(model, ev)}
            if stats is not None:
                row.update(epochs=stats.epochs, train_accuracy=stats.accuracy)
                row.update({k: v for k, v in stats.aux.items() if k.startswith("grad_")})
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------------------------
# The command: every task x seed x method, then the report
# ---------------------------------------------------------------------------------------------------------------


def run_bench(o: RewardBenchOptions, log=None) -> Path:
    """Run everything and write the report; returns report.md's path. ``log``: a text stream for progress."""
    log = sys.stderr if log is None else log
    tasks, methods, budgets = check_options(o)
    if o.merge:
        raise ValueError("--merge only goes with --report-only (it merges finished runs; it runs nothing)")
    if o.threads:
        torch.set_num_threads(o.threads)
    out, cache = Path(o.out), Path(o.cache)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(o.first_seed, o.first_seed + o.seeds))
    jobs = [(t, s) for s in seeds for t in tasks]  # seed by seed: a stopped run has every task at fewer seeds
    rows = earlier_rows(out, o, methods, budgets)
    finished = {(r["task"], r["seed"]) for r in rows}
    meta: dict[str, Any] = {
        "options": asdict(o),
        "budgets": budgets,
        "methods": [asdict(m) for m in methods],
        "wall_s": 0.0,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip() + f", torch threads {o.threads}",
        "torch": torch.__version__,
    }
    wall0 = sum({(r["task"], r["seed"], r["method"]): r["wall_s"] for r in rows}.values())
    t0 = time.perf_counter()
    todo = [j for j in jobs if j not in finished]
    if finished and o.progress:
        print(f"{len(finished)} of {len(jobs)} (task, seed) jobs already in {out / 'summary.csv'}", file=log)
    # what the earlier run (same settings) recorded of its finished jobs: reused, so that resuming with a cleared
    # cache neither trains the SAC run again nor regenerates data only to fill the level table
    before = json.loads((out / "bench.json").read_text()) if finished else {}
    for task in tasks:  # the DMC data's SAC runs first (cached; progress lines while they train)
        if task in DMC_TASKS:
            if all((task, s) in finished for s in seeds) and task in before.get("dmc_sac", {}):
                meta.setdefault("dmc_sac", {})[task] = before["dmc_sac"][task]
                continue
            run_spec = sac_spec(o, task)
            sac, was_cached = load_or_train_sac(run_spec, cache, log)
            meta.setdefault("dmc_sac", {})[task] = {**asdict(run_spec), **sac["log"], "cached": was_cached}
    meta["data"] = {}
    for task, seed in jobs:  # the behaviour levels' mean true returns, also of the jobs an earlier run finished
        if (task, seed) in finished:
            old = before.get("data", {}).get(task, {})
            if str(seed) in old.get("return", {}) and str(seed) in old.get("success", {}):
                d = meta["data"].setdefault(task, {"levels": old["levels"], "return": {}, "success": {}})
                d["return"][str(seed)], d["success"][str(seed)] = old["return"][str(seed)], old["success"][str(seed)]
            else:
                describe_data(meta, task, seed, load_or_generate(data_spec(o, task, seed), cache, log)[0])
    for done, (task, seed) in enumerate(todo):
        spec = data_spec(o, task, seed)
        data, cached = load_or_generate(spec, cache, log)
        level_line = describe_data(meta, task, seed, data)
        ev = held_out(data, o.segment_length, o.eval_pairs, seed)
        times = []
        for m in methods:
            tm = time.perf_counter()
            got = run_method(data, train_config(o, m, task, seed), budgets, ev, o.queries_per_session)
            wall = time.perf_counter() - tm
            times.append(f"{m.name} {wall:.0f}s")
            for r in got:
                aux = [v for k, v in r.items() if k.startswith("grad_") and k != "grad_ce"]
                rows.append(
                    {
                        "task": task,
                        "method": m.name,
                        "seed": seed,
                        **{k: r.get(k, math.nan) for k in SUMMARY_COLUMNS[3:10]},
                        "grad_ce": r.get("grad_ce", math.nan),
                        "grad_aux": aux[0] if aux else math.nan,
                        "wall_s": wall,
                    }
                )
        write_summary(out / "summary.csv", rows)  # after every job: a stopped run keeps what it finished
        meta["wall_s"] = round(wall0 + time.perf_counter() - t0, 1)
        (out / "bench.json").write_text(json.dumps(meta, indent=2) + "\n")
        if o.progress:
            elapsed = time.perf_counter() - t0
            left = elapsed / (done + 1) * (len(todo) - done - 1)
            last = {r["method"]: r["accuracy"] for r in rows if r["task"] == task and r["seed"] == seed}
            accs = " ".join(f"{k}={v:.3f}" for k, v in last.items())
            src = "cached" if cached else "generated"
            print(
                f"[{len(jobs) - len(todo) + done + 1}/{len(jobs)}] {task} seed {seed} ({src} data, mean true return "
                f"per level {level_line}; {', '.join(times)}): accuracy at "
                f"{budgets[-1]} labels {accs}; {elapsed / 60:.1f} min so far, about {left / 60:.1f} min left",
                file=log,
                flush=True,
            )
    write_summary(out / "summary.csv", rows)
    meta["wall_s"] = round(wall0 + time.perf_counter() - t0, 1)
    (out / "bench.json").write_text(json.dumps(meta, indent=2) + "\n")
    return write_report(out, rows, o, [m.name for m in methods], budgets, meta)


def level_names(spec: DataSpec | DMCDataSpec) -> tuple[str, ...]:
    return tuple(lv.name for lv in spec.levels) if isinstance(spec, DMCDataSpec) else LEVEL_NAMES


def describe_data(meta: dict, task: str, seed: int, data: BenchData) -> str:
    """Record the mean true return and success fraction of each behaviour level of one (task, seed) data set in
    ``meta["data"][task]`` (per seed) and return them as a progress-line fragment."""
    names = level_names(data_spec(RewardBenchOptions(**meta["options"]), task, seed))
    ret, suc = level_returns(data, names), level_success(data, names)
    meta["data"].setdefault(task, {"levels": list(names), "return": {}, "success": {}})
    meta["data"][task]["return"][str(seed)] = ret
    meta["data"][task]["success"][str(seed)] = suc
    return ", ".join(f"{k} {v:.1f}" for k, v in ret.items())


RESULT_OPTIONS = ("out", "cache", "seeds", "first_seed", "tasks", "threads", "progress", "merge")
"""Options that do not change any (task, seed) result: a rerun with only these changed continues an earlier one."""


def earlier_rows(out: Path, o: RewardBenchOptions, methods: list[Method], budgets: list[int]) -> list[dict]:
    """The finished (task, seed) jobs of an earlier run in ``out`` with the same settings (a stopped run goes on
    where it was); none when there is no earlier run, or its settings differ (then it is overwritten)."""
    summary, bench = out / "summary.csv", out / "bench.json"
    if not (summary.is_file() and bench.is_file()):
        return []
    old = json.loads(bench.read_text())
    now = asdict(o)
    if (
        differing_options(with_defaults(old["options"]), now)
        or old.get("budgets") != budgets
        or [m["name"] for m in old.get("methods", [])] != [m.name for m in methods]
    ):
        return []
    rows = read_summary(summary)
    need = {(m.name, b) for m in methods for b in budgets}
    got: dict[tuple[str, int], set] = {}
    for r in rows:
        got.setdefault((r["task"], r["seed"]), set()).add((r["method"], r["budget"]))
    return [r for r in rows if got[(r["task"], r["seed"])] >= need]


def with_defaults(options: dict) -> dict:
    """A run's recorded option dict with the options it lacks (added to the command after it was made, e.g. the
    ``dmc_sac_*`` ones) set to their defaults: the values that run in effect used."""
    return {**asdict(RewardBenchOptions()), **options}


def differing_options(a: dict, b: dict) -> list[str]:
    """The options, other than :data:`RESULT_OPTIONS`, whose values differ between two runs' option dicts (an
    option one of them lacks counts as its default, see :func:`with_defaults`)."""
    a, b = with_defaults(a), with_defaults(b)
    return sorted(k for k in set(a) | set(b) if k not in RESULT_OPTIONS and a.get(k) != b.get(k))


def merge_runs(out: Path, sources: list[Path]) -> None:
    """Write ``out``'s summary.csv and bench.json as the union of ``sources``' (runs that differ only in
    :data:`RESULT_OPTIONS`, with the same methods and budgets, on disjoint (task, seed) jobs); raises ValueError
    naming the directory and what differs. The tasks are listed in the sources' order; the wall times add up."""
    if len(sources) < 2:
        raise ValueError(f"--merge needs at least two run directories, got {len(sources)}")
    metas: list[dict] = []
    rows: list[dict] = []
    owner: dict[tuple[str, int], Path] = {}
    for src in sources:
        if not ((src / "bench.json").is_file() and (src / "summary.csv").is_file()):
            raise ValueError(f"--merge: {src} has no bench.json and summary.csv of a reward-bench run")
        meta = json.loads((src / "bench.json").read_text())
        if metas:
            first = metas[0]
            diff = differing_options(first["options"], meta["options"])
            if diff:
                raise ValueError(f"--merge: {src} was run with other settings than {sources[0]}: {', '.join(diff)}")
            for key in ("budgets", "methods"):
                if meta.get(key) != first.get(key):
                    raise ValueError(f"--merge: {src} has other {key} than {sources[0]}")
        for r in read_summary(src / "summary.csv"):
            job = (r["task"], r["seed"])
            if owner.setdefault(job, src) != src:
                raise ValueError(f"--merge: {job[0]} seed {job[1]} is in both {owner[job]} and {src}")
            rows.append(r)
        metas.append(meta)
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    merged = {
        **metas[0],
        "options": {**with_defaults(metas[0]["options"]), "out": str(out), "tasks": ",".join(tasks), "merge": ""},
        "wall_s": round(sum(m["wall_s"] for m in metas), 1),
        "merged_from": [str(s) for s in sources],
    }
    sac: dict[str, Any] = {}  # per task: one SAC run serves every seed, so a split by seed repeats it
    for m in metas:
        sac.update(m.get("dmc_sac", {}))
    if sac:
        merged["dmc_sac"] = sac
    data: dict[str, Any] = {}  # per task and seed: a split by seed has each task's levels in several sources
    for m in metas:
        for t, v in m.get("data", {}).items():
            d = data.setdefault(t, {"levels": v["levels"], "return": {}, "success": {}})
            d["return"].update(v["return"])
            d["success"].update(v["success"])
    if data:
        merged["data"] = data
    out.mkdir(parents=True, exist_ok=True)
    write_summary(out / "summary.csv", rows)
    (out / "bench.json").write_text(json.dumps(merged, indent=2) + "\n")


def report_only(o: RewardBenchOptions) -> Path:
    """Redraw report.md and the PNGs from an earlier run's summary.csv and bench.json (with ``o.merge``: from the
    union of the named runs', written to ``o.out`` first)."""
    out = Path(o.out)
    if o.merge:
        merge_runs(out, [Path(d.strip()) for d in o.merge.split(",") if d.strip()])
    meta = json.loads((out / "bench.json").read_text())
    saved = RewardBenchOptions(**meta["options"])
    rows = read_summary(out / "summary.csv")
    return write_report(out, rows, saved, [m["name"] for m in meta["methods"]], meta["budgets"], meta)
