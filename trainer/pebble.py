"""PEBBLE (Lee et al. 2021a) and ADLoss (PEBBLE + Eq. 7/8), and SAC on the true reward, in one loop.

Read top to bottom: the config, the run's state, then ``train``: set-up, the loop (evaluate, ask and learn the
reward, act, update the policy, end episodes and checkpoint), and the small pieces it calls. Banner comments split
the algorithm from the plumbing. The teacher is anything with the ``Teacher`` interface: a scripted one here, the
remote one (labels from people through the study server) in worker.py.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.buffer import EpisodeWindow, ReplayBuffer
from trainer.envs import PrefEnv, make_env, parse_env_id
from trainer.perf import tune_process
from trainer.queries import SAMPLINGS, QueryPairs, QuerySession, select_queries, take
from trainer.reward_model import (
    ActionDistanceTerm,
    AuxTerm,
    BisimulationTerm,
    ForwardDynamicsTerm,
    L2EmbeddingTerm,
    PreferenceData,
    RewardModel,
    RewardStats,
    SemiSupervisedTerm,
    TripletTerm,
)
from trainer.sac import SAC, Batch, SACConfig
from trainer.teachers import PRESETS, AsyncTeacher, Teacher, make_teacher

ALGOS = ("sac", "pebble", "adloss", "surf", "rdynamics", "l2embedding", "bisim", "tloss", "adloss-tloss")


@dataclass
class TrainConfig:
    """``prefstudy train``: one run of SAC, PEBBLE, ADLoss or a baseline with a scripted teacher. Unset (None) fields
    take the paper's value for the env's family (Table 3): see :func:`resolve`."""

    algo: str = "adloss"
    """Algorithm: sac (SAC on the true reward, the upper bound), pebble, adloss (PEBBLE + action distances), or a
    baseline: surf, rdynamics, l2embedding, bisim, tloss, adloss-tloss (docs/baselines.md)."""
    env: str = "metaworld/window-open"
    """Environment id, e.g. metaworld/door-open or dmc/quadruped-lift-front-right-leg."""
    teacher: str = "oracle"
    """Scripted teacher preset: oracle, mistake, noisy, skip, myopic, equal."""
    steps: int = 1_000_000
    """Environment steps in total."""
    feedback_budget: int | None = None
    """Maximum number of queries (Meta-World 2000, DMC 1000)."""
    queries_per_session: int | None = None
    """Queries per feedback session M (Meta-World 25, DMC 100)."""
    feedback_every: int | None = None
    """Env steps between feedback sessions K (Meta-World 5000, DMC quadruped 30000)."""
    seed_steps: int = 1000
    """Random-action steps at the start."""
    pretrain_steps: int = 9000
    """Unsupervised pre-training steps with the k-NN state-entropy reward (seed + pre-training = 10000)."""
    eval_every: int = 10_000
    """Env steps between evaluations."""
    eval_episodes: int = 10
    """Episodes per evaluation (deterministic actions; success = success at any step)."""
    seed: int = 0
    """Seed of everything: envs, networks, sampling, teacher."""
    out: str | None = None
    """Run directory (default runs/<algo>-<env>-s<seed>)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    segment_length: int = 50
    """Steps per queried segment."""
    sampling: str = "disagreement"
    """Query selection after the first (uniform) round: uniform, disagreement or entropy."""
    reward_epochs: int = 10
    """Maximum reward-model epochs per feedback session (early stop at 97% accuracy)."""
    reward_batch: int = 128
    """Reward-model minibatch of labelled pairs."""
    reward_lr: float = 3e-4
    """Reward-model Adam learning rate."""
    ensemble: int = 3
    """Reward-model ensemble members."""
    lambda_ad: float = 20.0
    """Weight of the action-distance loss in Eq. 8 (Table 5)."""
    ad_window: int = 5
    """Recent trajectories k the action-distance dataset is built from (Table 5)."""
    ad_target: str = "raw"
    """Action-distance target: raw (|j-i| as Eq. 7 is written) or normalized (|j-i| / (T-1))."""
    ad_batch: int = 256
    """State pairs per member per reward-model step for the action-distance loss."""
    knn_k: int = 5
    """k of the k-NN state-entropy reward during pre-training."""
    reset_updates: int = 100
    """SAC updates right after the critic reset that ends pre-training."""
    query_window: int = 100
    """Segments are drawn from this many most recent complete episodes."""
    hidden: int | None = None
    """SAC hidden units (Meta-World 256, DMC 1024)."""
    depth: int | None = None
    """SAC hidden layers (Meta-World 3, DMC 2)."""
    batch_size: int | None = None
    """SAC batch size (Meta-World 512, DMC 1024)."""
    lr: float | None = None
    """SAC learning rate (Meta-World 3e-4, DMC quadruped 1e-4)."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (taken at the next episode end)."""
    threads: int = 0
    """torch threads (0 = all cores)."""
    progress: bool = True
    """Show a progress bar."""
    precision: str = "float32"
    """SAC update matmul precision: float32, or bfloat16 (faster on CPUs with AMX; learning parity not yet shown)."""
    stop_at_budget: bool = False
    """End the run once the feedback budget is spent and learned from (human studies)."""
    lambda_aux: float = 20.0
    """Weight in Eq. 8 of the auxiliary term of rdynamics, l2embedding and bisim (the paper gives none: 20 as
    --lambda-ad). They draw from the --ad-window most recent episodes, --ad-batch samples per member and step."""
    bisim_gamma: float = 0.99
    """bisim: discount gamma of the predicted next-embedding distance in Eq. 11."""
    surf_mu: int = 4
    """surf: unlabelled pairs per labelled pair of a reward-model minibatch (mu, Table 4)."""
    surf_tau: float = 0.95
    """surf: confidence a pseudo-label needs to be kept (tau, Table 4)."""
    surf_lambda: float = 1.0
    """surf: weight of the pseudo-labelled cross-entropy (lambda, Table 4)."""
    surf_crop: bool = False
    """surf: temporal crop of the unlabelled pairs (stored 2 x 5 steps longer, cropped to segment length +-5);
    off as in the paper."""
    unlabelled_ratio: int = 10
    """surf, tloss: unlabelled pairs (surf) or segments (tloss) drawn each session per query of the session."""
    tloss_margin: float = 1.0
    """tloss: margin m of the triplet loss (Eq. 13)."""
    tloss_batch: int = 16
    """tloss: labelled pairs forming the good/bad sets, and unlabelled anchors, per member and step: 8, 16 or 32."""
    tloss_lambda: float = 1.0
    """tloss, adloss-tloss: weight of the triplet loss in Eq. 8."""


FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "metaworld": dict(
        feedback_budget=2000,
        queries_per_session=25,
        feedback_every=5000,
        hidden=256,
        depth=3,
        batch_size=512,
        lr=3e-4,
    ),
    "dmc": dict(
        feedback_budget=1000,
        queries_per_session=100,
        feedback_every=30000,
        hidden=1024,
        depth=2,
        batch_size=1024,
        lr=1e-4,
    ),
}


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill unset fields with the family's paper defaults and check every value; raises ValueError."""
    fam = parse_env_id(cfg.env).family
    values = asdict(cfg)
    for k, v in FAMILY_DEFAULTS[fam].items():
        if values[k] is None:
            values[k] = v
    if values["out"] is None:
        values["out"] = f"runs/{cfg.algo}-{cfg.env.replace('/', '-')}-s{cfg.seed}"
    c = TrainConfig(**values)
    problems = []
    if c.algo not in ALGOS:
        problems.append(f"--algo must be one of {', '.join(ALGOS)}, got {c.algo!r}")
    if c.teacher not in PRESETS:
        problems.append(f"--teacher must be one of {', '.join(PRESETS)}, got {c.teacher!r}")
    if c.sampling not in SAMPLINGS:
        problems.append(f"--sampling must be one of {', '.join(SAMPLINGS)}, got {c.sampling!r}")
    if c.precision not in ("float32", "bfloat16"):
        problems.append(f"--precision must be float32 or bfloat16, got {c.precision!r}")
    if c.ad_target not in ("raw", "normalized"):
        problems.append(f"--ad-target must be raw or normalized, got {c.ad_target!r}")
    for name in (
        "steps",
        "queries_per_session",
        "feedback_every",
        "eval_every",
        "eval_episodes",
        "segment_length",
        "reward_epochs",
        "reward_batch",
        "ensemble",
        "ad_window",
        "ad_batch",
        "query_window",
        "checkpoint_every",
        "hidden",
        "depth",
        "batch_size",
        "knn_k",
    ):
        if getattr(c, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be positive, got {getattr(c, name)}")
    for name in ("feedback_budget", "seed_steps", "pretrain_steps", "reset_updates", "threads"):
        if getattr(c, name) < 0:
            problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(c, name)}")
    if c.algo != "sac" and c.seed_steps + c.pretrain_steps >= c.steps:
        problems.append(
            f"--seed-steps + --pretrain-steps ({c.seed_steps + c.pretrain_steps}) leave no steps for preference "
            f"learning within --steps {c.steps}"
        )
    for name in ("surf_mu", "unlabelled_ratio"):
        if getattr(c, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be positive, got {getattr(c, name)}")
    for name in ("lambda_aux", "surf_lambda", "tloss_lambda", "tloss_margin"):
        if not getattr(c, name) >= 0:
            problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(c, name)}")
    for name in ("surf_tau", "bisim_gamma"):
        if not 0 <= getattr(c, name) <= 1:
            problems.append(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(c, name)}")
    if c.tloss_batch not in (8, 16, 32):
        problems.append(f"--tloss-batch must be 8, 16 or 32 (Appendix G), got {c.tloss_batch}")
    if c.surf_crop and c.algo != "surf":
        problems.append(f"--surf-crop applies only to --algo surf, got --algo {c.algo}")
    if c.surf_crop and c.segment_length <= SemiSupervisedTerm.CROP:
        problems.append(f"--surf-crop needs --segment-length > {SemiSupervisedTerm.CROP}, got {c.segment_length}")
    if problems:
        raise ValueError("; ".join(problems))
    return c


@dataclass
class LoopState:
    """Counters that a checkpoint restores exactly."""

    step: int = 0
    episode: int = 0
    feedback_used: int = 0
    labels: int = 0
    rounds: int = 0
    last_feedback_step: int = -1
    buffer_saved_upto: int = 0
    buffer_chunks: list[str] = field(default_factory=list)
    last_success: float = float("nan")
    last_reward: dict[str, float] = field(default_factory=dict)
    last_update: dict[str, float] = field(default_factory=dict)
    recent_returns: list[float] = field(default_factory=list)
    last_eval_step: int = 0
    metrics_rows: int = 0
    feedback_rows: int = 0
    query_rows: int = 0


@dataclass
class Parts:
    """Everything a run is made of, and everything a checkpoint saves besides the counters."""

    agent: SAC
    model: RewardModel
    buffer: ReplayBuffer
    window: EpisodeWindow
    data: PreferenceData
    teacher: Teacher | AsyncTeacher
    entropy_stats: RunningStd
    env: PrefEnv
    eval_env: PrefEnv
    rng: np.random.Generator
    sample_gen: torch.Generator
    reward_gen: torch.Generator


METRIC_COLUMNS = [
    "step",
    "episode",
    "feedback_used",
    "labels",
    "success_rate",
    "true_return",
    "pred_return",
    "reward_accuracy",
    "ce_loss",
    "ad_loss",
    "critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
]
QUERY_COLUMNS = ["round", "position", "segment0", "segment1", "true_return0", "true_return1", "label"]
FEEDBACK_COLUMNS = [
    "step",
    "round",
    "sampling",
    "queries",
    "answered",
    "feedback_used",
    "labels",
    "epochs",
    "reward_accuracy",
    "ce_loss",
    "ad_loss",
    "aux_losses",
]


def train(
    cfg: TrainConfig,
    teacher: Teacher | AsyncTeacher | None = None,
    on_progress: Callable[[dict], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> Path:
    """Run ``cfg`` to completion (or resume it) and return its run directory.

    ``teacher``: a scripted teacher (default: ``cfg.teacher``) or an :class:`AsyncTeacher` (people through the study
    server). ``on_progress`` gets a progress dict about once a second; ``stop`` is polled every step and ends the run
    early when it returns True.
    """
    cfg = resolve(cfg)
    tune_process(cfg.threads)
    run_dir = Path(cfg.out or ".")
    preference = cfg.algo != "sac"
    pretrain_steps = cfg.pretrain_steps if preference else 0
    learn_start = cfg.seed_steps + pretrain_steps  # first feedback session, critic reset

    # =========================================================================================================
    # Set-up (plumbing)
    # =========================================================================================================
    torch.manual_seed(cfg.seed)
    env, eval_env = make_env(cfg.env, seed=cfg.seed), make_env(cfg.env, seed=cfg.seed + 10_000)
    T = env.max_episode_steps
    if preference and learn_start < T:
        raise ValueError(
            f"--seed-steps + --pretrain-steps ({learn_start}) must cover at least one episode ({T} "
            "steps): the first feedback session needs complete episodes to draw segments from"
        )
    asking_people = isinstance(teacher, AsyncTeacher)
    if asking_people and (learn_start % T or (cfg.feedback_every or 0) % T):
        raise ValueError(
            f"with people in the loop, --seed-steps + --pretrain-steps ({learn_start}) and --feedback-every "
            f"({cfg.feedback_every}) must be multiples of the episode length ({T}): sessions start at episode ends"
        )
    sac_cfg = SACConfig(
        hidden=cfg.hidden or 256,
        depth=cfg.depth or 3,
        batch_size=cfg.batch_size or 512,
        lr=cfg.lr or 3e-4,
        precision=cfg.precision,
    )
    parts = Parts(
        agent=SAC(env.obs_dim, env.act_dim, sac_cfg),
        model=RewardModel(env.obs_dim, env.act_dim, cfg.ensemble, lr=cfg.reward_lr, batch_size=cfg.reward_batch),
        buffer=ReplayBuffer(cfg.steps, env.obs_dim, env.act_dim),
        window=EpisodeWindow(
            cfg.query_window, T, env.obs_dim, env.act_dim, env.state_dim, env.episode_context().shape[0]
        ),
        data=PreferenceData(max(int(cfg.feedback_budget or 0), 1), cfg.segment_length, env.obs_dim, env.act_dim),
        teacher=teacher if teacher is not None else make_teacher(cfg.teacher, np.random.default_rng(cfg.seed + 3)),
        entropy_stats=RunningStd(),
        env=env,
        eval_env=eval_env,
        rng=np.random.default_rng(cfg.seed),
        sample_gen=torch.Generator().manual_seed(cfg.seed + 1),
        reward_gen=torch.Generator().manual_seed(cfg.seed + 2),
    )
    agent, model, buffer, window, data = parts.agent, parts.model, parts.buffer, parts.window, parts.data
    rng, sample_gen, reward_gen = parts.rng, parts.sample_gen, parts.reward_gen
    st, pending = LoopState(), None
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.resume and (run_dir / "checkpoint.pt").exists():
        st, pending = load_checkpoint(run_dir, parts)
        truncate_rows(run_dir / "metrics.csv", METRIC_COLUMNS, st.metrics_rows)
        truncate_rows(run_dir / "feedback.csv", FEEDBACK_COLUMNS, st.feedback_rows)
        truncate_rows(run_dir / "queries.csv", QUERY_COLUMNS, st.query_rows)
        buffer.relabel(model.predict if preference and st.rounds > 0 else None)
    else:
        for stale in ("metrics.csv", "feedback.csv", "queries.csv", "checkpoint.pt"):
            (run_dir / stale).unlink(missing_ok=True)
        for chunk in run_dir.glob("buffer_*.npz"):
            chunk.unlink()
    (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    metrics = CsvLog(run_dir / "metrics.csv", METRIC_COLUMNS)
    feedback_log = CsvLog(run_dir / "feedback.csv", FEEDBACK_COLUMNS)
    query_log = CsvLog(run_dir / "queries.csv", QUERY_COLUMNS)
    bar = ProgressBar(cfg, st.step, learn_start, enabled=cfg.progress)
    env_rng_at_reset = env.rng_state()  # the env's generator just before the current episode's reset

    def reward_fn():
        return model.predict if preference and st.rounds > 0 else None

    def feedback_session(first: bool) -> None:
        """One session: M queries (the last cut to the budget), labels, reward update, full relabel."""
        nonlocal pending
        method = "uniform" if first else cfg.sampling
        if pending is None:
            n = min(int(cfg.queries_per_session or 0), int(cfg.feedback_budget or 0) - st.feedback_used)
            pairs = select_queries(method, window, n, cfg.segment_length, rng, model)
            returns = st.recent_returns[-10:] or [0.0]
            parts.teacher.set_margin(float(np.mean(returns)), cfg.segment_length, T)
            if isinstance(parts.teacher, AsyncTeacher):
                # ask people, then checkpoint: a run killed while they answer resumes waiting for the same pairs
                pending = QuerySession.of(st.rounds, st.step, method, pairs, window)
                bar.set_phase("asking", on_progress)
                parts.teacher.submit(pending)
                st.metrics_rows, st.feedback_rows, st.query_rows = metrics.rows, feedback_log.rows, query_log.rows
                save_checkpoint(run_dir, cfg, st, parts, pending, env_rng_at_reset)
        if pending is not None:
            assert isinstance(parts.teacher, AsyncTeacher)
            pairs, n = pending.pairs, len(pending.pairs.seg0.start)
            answer = parts.teacher.collect(pending)
            pending = None
            bar.set_phase("training", on_progress)
        else:
            assert not isinstance(parts.teacher, AsyncTeacher)
            answer = parts.teacher.label(pairs.seg0.true_reward, pairs.seg1.true_reward)
        keep = np.flatnonzero(answer.answered)
        data.add(take(pairs.seg0, keep), take(pairs.seg1, keep), answer.labels[keep])
        log_queries(query_log, st.rounds, pairs, answer.labels)
        st.feedback_used += n  # a session counts in full against the budget, skipped queries included
        st.labels += len(keep)
        st.rounds += 1
        st.last_feedback_step = st.step
        if data.size > 0:
            stats = model.train(data, aux_terms(cfg, window), reward_gen, cfg.reward_epochs)
            st.last_reward = {"accuracy": stats.accuracy, "ce": stats.ce, **stats.aux, "epochs": stats.epochs}
            log_feedback(feedback_log, st, method, n, len(keep), stats)
        buffer.relabel(model.predict)

    # =========================================================================================================
    # The loop
    # =========================================================================================================
    obs, _ = env.reset()
    window.begin_episode(env.episode_context())
    episode_return = 0.0
    last_ckpt = st.step
    while st.step < cfg.steps:
        if stop is not None and stop():
            break
        # ---- evaluation
        if st.step > 0 and st.step % cfg.eval_every == 0 and st.last_eval_step < st.step:
            evaluate_and_log(cfg, parts, st, metrics)

        # ---- reward learning: the first session ends pre-training, then one every K steps within the budget
        if preference and st.feedback_used < (cfg.feedback_budget or 0):
            if st.step == learn_start:
                feedback_session(first=True)
                agent.reset_critic()
                for _ in range(cfg.reset_updates):
                    agent.update(buffer.sample(agent.cfg.batch_size, sample_gen))
            elif st.step > learn_start and st.step - st.last_feedback_step >= (cfg.feedback_every or 0):
                feedback_session(first=False)
        if cfg.stop_at_budget and preference and st.feedback_used >= (cfg.feedback_budget or 0):
            break

        # ---- act
        if st.step < cfg.seed_steps:
            action = rng.uniform(-1.0, 1.0, env.act_dim).astype(np.float32)
        else:
            action = agent.act(obs)
        state = env.physics_state()
        next_obs, true_r, terminated, truncated, info = env.step(action)
        buffer.add(obs, action, true_r, next_obs, done=terminated)
        window.add_step(obs, action, true_r, info["success"], state)
        episode_return += true_r
        obs = next_obs

        # ---- policy update: state-entropy reward while pre-training, the (learned) reward after
        if st.step >= cfg.seed_steps and buffer.n_labelled > 0:
            batch = buffer.sample(agent.cfg.batch_size, sample_gen)
            if st.step < learn_start:
                batch = batch._replace(reward=state_entropy_reward(batch, buffer, cfg.knn_k, parts.entropy_stats))
            st.last_update = agent.update(batch)._asdict()
        st.step += 1
        bar.update(st, on_progress)

        # ---- episode end (plumbing): commit to the window, label new rows, checkpoint, reset
        if terminated or truncated:
            window.end_episode()
            buffer.label_pending(reward_fn())
            st.recent_returns = ([*st.recent_returns, episode_return])[-10:]
            st.episode += 1
            episode_return = 0.0
            env_rng_at_reset = env.rng_state()
            if st.step - last_ckpt >= cfg.checkpoint_every or st.step >= cfg.steps:
                st.metrics_rows, st.feedback_rows, st.query_rows = metrics.rows, feedback_log.rows, query_log.rows
                save_checkpoint(run_dir, cfg, st, parts, None, env_rng_at_reset)
                last_ckpt = st.step
            obs, _ = env.reset()
            window.begin_episode(env.episode_context())

    if st.last_eval_step < st.step:
        evaluate_and_log(cfg, parts, st, metrics)
    summary = {k: getattr(st, k) for k in ("step", "episode", "feedback_used", "labels", "rounds", "last_success")}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    bar.close()
    env.close()
    eval_env.close()
    return run_dir


# =============================================================================================================
# Algorithm pieces
# =============================================================================================================


def aux_terms(cfg: TrainConfig, window: EpisodeWindow) -> list[AuxTerm]:
    """The one place that decides which auxiliary terms an algorithm adds to the cross-entropy (Eq. 8); called at
    every feedback session with the episode window as it is then (docs/baselines.md)."""
    slots = window.recent_slots(cfg.ad_window)
    obs_dim = window.obs.shape[-1]

    def recent() -> np.ndarray:  # the k most recent trajectories, obs+act [k, T, in]
        return np.concatenate([window.obs[slots], window.act[slots]], -1)

    def unlabelled() -> int:
        return cfg.unlabelled_ratio * int(cfg.queries_per_session or 1)

    terms: list[AuxTerm] = []
    if cfg.algo in ("adloss", "adloss-tloss"):
        terms.append(ActionDistanceTerm(recent(), weight=cfg.lambda_ad, batch_size=cfg.ad_batch, target=cfg.ad_target))
    if cfg.algo == "l2embedding":
        terms.append(L2EmbeddingTerm(recent(), obs_dim, weight=cfg.lambda_aux, batch_size=cfg.ad_batch))
    if cfg.algo == "rdynamics":
        terms.append(ForwardDynamicsTerm(recent(), obs_dim, weight=cfg.lambda_aux, batch_size=cfg.ad_batch))
    if cfg.algo == "bisim":
        terms.append(BisimulationTerm(recent(), weight=cfg.lambda_aux, batch_size=cfg.ad_batch, gamma=cfg.bisim_gamma))
    if cfg.algo == "surf":
        terms.append(
            SemiSupervisedTerm(
                window,
                cfg.segment_length,
                unlabelled(),
                weight=cfg.surf_lambda,
                mu=cfg.surf_mu,
                tau=cfg.surf_tau,
                crop=cfg.surf_crop,
            )
        )
    if cfg.algo in ("tloss", "adloss-tloss"):
        terms.append(
            TripletTerm(
                window,
                cfg.segment_length,
                unlabelled(),
                weight=cfg.tloss_lambda,
                batch_size=cfg.tloss_batch,
                margin=cfg.tloss_margin,
            )
        )
    return terms


def state_entropy_reward(batch: Batch, buffer: ReplayBuffer, k: int, stats: RunningStd) -> torch.Tensor:
    """PEBBLE's intrinsic reward: distance from each next state to its k-th nearest neighbour among all stored
    states (raw observation space), divided by a running std. [B, 1]."""
    full = buffer._t["obs"][: buffer.size]
    best = None
    with torch.no_grad():
        for lo in range(0, full.shape[0], 16384):
            d = torch.cdist(batch.next_obs, full[lo : lo + 16384])
            best = d if best is None else torch.cat([best, d], dim=1)
            best = best.topk(min(k + 1, best.shape[1]), dim=1, largest=False).values
    assert best is not None
    knn = best[:, -1:]  # the (k+1)-th smallest: the state itself is at distance 0
    stats.update(knn)
    return knn / stats.std


class RunningStd:
    """Running mean/variance over batches (Chan et al.'s parallel update)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: torch.Tensor) -> None:
        bm, bv, bc = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        delta, tot = bm - self.mean, self.count + bc
        self.mean += delta * bc / tot
        self.var = (self.var * self.count + bv * bc + delta**2 * self.count * bc / tot) / tot
        self.count = tot

    @property
    def std(self) -> float:
        return math.sqrt(self.var) + 1e-8


@dataclass
class EvalResult:
    success_rate: float
    true_return: float
    pred_return: float


def evaluate(agent: SAC, model: RewardModel, env: PrefEnv, episodes: int) -> EvalResult:
    """Deterministic (mean) actions; an episode succeeds if it reaches success at any step (B-Pref); success in
    percent. The predicted return is the reward model's (ensemble-mean) return of the same episodes."""
    successes, true_returns, pred_returns = [], [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        obs_l, act_l, ret, success, done = [], [], 0.0, False, False
        while not done:
            a = agent.act(obs, deterministic=True)
            obs_l.append(obs)
            act_l.append(a)
            obs, r, terminated, truncated, info = env.step(a)
            ret += r
            success = success or info["success"] > 0
            done = terminated or truncated
        successes.append(float(success))
        true_returns.append(ret)
        pred_returns.append(
            float(model.predict(torch.from_numpy(np.stack(obs_l)), torch.from_numpy(np.stack(act_l))).sum())
        )
    return EvalResult(100.0 * float(np.mean(successes)), float(np.mean(true_returns)), float(np.mean(pred_returns)))


# =============================================================================================================
# Plumbing: logs, progress, checkpoints
# =============================================================================================================


def evaluate_and_log(cfg: TrainConfig, parts: Parts, st: LoopState, log: CsvLog) -> None:
    ev = evaluate(parts.agent, parts.model, parts.eval_env, cfg.eval_episodes)
    st.last_success = ev.success_rate
    st.last_eval_step = st.step
    r, u = st.last_reward, st.last_update
    log.write(
        {
            "step": st.step,
            "episode": st.episode,
            "feedback_used": st.feedback_used,
            "labels": st.labels,
            "success_rate": ev.success_rate,
            "true_return": ev.true_return,
            "pred_return": ev.pred_return,
            "reward_accuracy": r.get("accuracy", ""),
            "ce_loss": r.get("ce", ""),
            "ad_loss": r.get("ad", ""),
            "critic_loss": u.get("critic_loss", ""),
            "actor_loss": u.get("actor_loss", ""),
            "alpha": u.get("alpha", ""),
            "entropy": u.get("entropy", ""),
        }
    )


def log_queries(log: CsvLog, round_: int, pairs: QueryPairs, labels: np.ndarray) -> None:
    """One row per queried pair: its segments, their true returns and the label it got (empty if skipped)."""
    s0, s1 = pairs.seg0, pairs.seg1
    for i in range(len(labels)):
        y = float(labels[i])
        log.write(
            {
                "round": round_,
                "position": i,
                "segment0": QuerySession.segment_id(int(s0.episode[i]), int(s0.start[i])),
                "segment1": QuerySession.segment_id(int(s1.episode[i]), int(s1.start[i])),
                "true_return0": float(s0.true_reward[i].sum()),
                "true_return1": float(s1.true_reward[i].sum()),
                "label": "" if np.isnan(y) else y,
            }
        )


def log_feedback(log: CsvLog, st: LoopState, method: str, n: int, answered: int, stats: RewardStats) -> None:
    log.write(
        {
            "step": st.step,
            "round": st.rounds,
            "sampling": method,
            "queries": n,
            "answered": answered,
            "feedback_used": st.feedback_used,
            "labels": st.labels,
            "epochs": stats.epochs,
            "reward_accuracy": stats.accuracy,
            "ce_loss": stats.ce,
            "ad_loss": stats.aux.get("ad", ""),
            "aux_losses": json.dumps({k: round(v, 6) for k, v in stats.aux.items()}, sort_keys=True),
        }
    )


class CsvLog:
    """Append-only CSV with a fixed header; every row is flushed and fsynced (a killed run loses no row)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path, self.columns = path, columns
        self.rows = len(read_csv(path))
        new = not path.exists() or path.stat().st_size == 0
        self._f = path.open("a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=columns)
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._f.flush()
        os.fsync(self._f.fileno())
        self.rows += 1


def read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def truncate_rows(path: Path, columns: list[str], n: int) -> None:
    """Keep the header and the first ``n`` rows: the killed process wrote the rest after its last checkpoint
    (a file it never got to write, or that is empty, comes back as the header alone)."""
    rows = read_csv(path)[:n]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


class ProgressBar:
    """tqdm bar with steps/s (tqdm's rate), feedback used, last success rate and ETA; the same numbers go to
    ``on_progress`` (the worker's heartbeat) about once a second."""

    def __init__(self, cfg: TrainConfig, initial: int, learn_start: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.cfg, self.learn_start, self.phase = cfg, learn_start, "starting"
        self._bar = tqdm(
            total=cfg.steps, initial=initial, disable=not enabled, unit="step", dynamic_ncols=True, smoothing=0.05
        )
        self._last = time.monotonic()
        self._t0, self._s0 = time.monotonic(), initial

    def _info(self, st: LoopState) -> dict[str, Any]:
        elapsed = time.monotonic() - self._t0
        rate = (st.step - self._s0) / elapsed if elapsed > 0 and st.step > self._s0 else None
        k = self.cfg.feedback_every or 0
        nxt = self.learn_start if st.step < self.learn_start else max(st.last_feedback_step, 0) + k
        phase = self.phase
        if phase == "training":
            phase = (
                "exploring"
                if st.step < self.cfg.seed_steps
                else ("pretraining" if st.step < self.learn_start else "training")
            )
        return {
            "phase": phase,
            "step": st.step,
            "total_steps": self.cfg.steps,
            "feedback_used": st.feedback_used,
            "last_success": None if math.isnan(st.last_success) else st.last_success,
            "steps_per_s": rate,
            "eta_s": (self.cfg.steps - st.step) / rate if rate else None,
            "next_session_in_s": max(nxt - st.step, 0) / rate if rate else None,
        }

    def update(self, st: LoopState, on_progress: Callable[[dict], None] | None) -> None:
        self._bar.update(1)
        now = time.monotonic()
        if now - self._last > 1.0:
            self._last = now
            if self.phase == "starting":
                self.phase = "training"
            self._bar.set_postfix(fb=st.feedback_used, succ=f"{st.last_success:.0f}%", refresh=False)
            if on_progress is not None:
                on_progress(self._info(st))
            self._st = st

    def set_phase(self, phase: str, on_progress: Callable[[dict], None] | None) -> None:
        self.phase = phase
        st = getattr(self, "_st", None)
        if on_progress is not None and st is not None:
            on_progress(self._info(st))

    def close(self) -> None:
        self._bar.close()


def save_checkpoint(
    run_dir: Path,
    cfg: TrainConfig,
    st: LoopState,
    parts: Parts,
    pending: QuerySession | None,
    env_rng: dict[str, Any],
) -> None:
    """Everything to continue exactly: written to a temporary file and renamed, so a kill never leaves half.

    Checkpoints are taken at episode ends, before the env's reset; ``env_rng`` is the env's generator state then,
    so a resumed run resets into the same next episode. ``pending`` is a session asked of people, not yet answered.
    """
    st.buffer_saved_upto, chunk = parts.buffer.save_new_rows(run_dir, st.buffer_saved_upto)
    if chunk is not None:
        st.buffer_chunks.append(chunk)
    teacher_rng = getattr(parts.teacher, "rng", None)
    es = parts.entropy_stats
    ckpt = {
        "state": asdict(st),
        "config": asdict(cfg),
        "agent": parts.agent.state_dict(),
        "reward_model": parts.model.state_dict(),
        "window": parts.window.state_dict(),
        "data": parts.data.state_dict(),
        "pending": pending.state_dict() if pending is not None else None,
        "entropy_stats": (es.mean, es.var, es.count),
        "rng": parts.rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "sample_gen": parts.sample_gen.get_state(),
        "reward_gen": parts.reward_gen.get_state(),
        "teacher_rng": teacher_rng.bit_generator.state if teacher_rng is not None else None,
        "env_rng": env_rng,
        "eval_env_rng": parts.eval_env.rng_state(),
    }
    tmp = run_dir / "checkpoint.pt.tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, run_dir / "checkpoint.pt")


def load_checkpoint(run_dir: Path, parts: Parts) -> tuple[LoopState, QuerySession | None]:
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    st = LoopState(**{f.name: ckpt["state"][f.name] for f in fields(LoopState) if f.name in ckpt["state"]})
    parts.agent.load_state_dict(ckpt["agent"])
    parts.model.load_state_dict(ckpt["reward_model"])
    parts.window.load_state_dict(ckpt["window"])
    parts.data.load_state_dict(ckpt["data"])
    parts.buffer.load_chunks(run_dir, st.buffer_chunks)
    es = parts.entropy_stats
    es.mean, es.var, es.count = ckpt["entropy_stats"]
    parts.rng.bit_generator.state = ckpt["rng"]
    torch.set_rng_state(ckpt["torch_rng"])
    parts.sample_gen.set_state(ckpt["sample_gen"])
    parts.reward_gen.set_state(ckpt["reward_gen"])
    teacher_rng = getattr(parts.teacher, "rng", None)
    if teacher_rng is not None and ckpt["teacher_rng"] is not None:
        teacher_rng.bit_generator.state = ckpt["teacher_rng"]
    parts.env.set_rng_state(ckpt["env_rng"])
    parts.eval_env.set_rng_state(ckpt["eval_env_rng"])
    # chunk files written after this checkpoint by the killed process are not referenced; remove them
    for chunk in run_dir.glob("buffer_*.npz"):
        if chunk.name not in st.buffer_chunks:
            chunk.unlink()
    pending = QuerySession.from_state_dict(ckpt["pending"]) if ckpt.get("pending") else None
    return st, pending
