"""PEBBLE (Lee et al. 2021a) and ADLoss (PEBBLE + Eq. 7/8), and SAC on the true reward, in one loop.

Read top to bottom: set-up, the loop (evaluate, ask and learn the reward, act, update the policy, end episodes and
checkpoint), then the pieces it calls: a feedback session, evaluation. Banner comments split the algorithm from the
plumbing, which lives in ``rundir.py`` (logs, checkpoints, progress) and ``config.py`` (options and their checks).
The teacher is anything with the ``Teacher`` interface: a scripted one, or the remote one (labels from people
through the study server, ``trainer/study/worker.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.aux_terms import terms_for
from trainer.buffer import EpisodeWindow, ReplayBuffer
from trainer.config import TrainConfig, resolve
from trainer.entropy import RunningStd, state_entropy_reward
from trainer.envs import PrefEnv, make_env
from trainer.perf import tune_process
from trainer.queries import QuerySession, select_queries, take
from trainer.reward_model import PreferenceData, RewardModel
from trainer.rundir import (
    FEEDBACK_COLUMNS,
    METRIC_COLUMNS,
    QUERY_COLUMNS,
    CsvLog,
    Learner,
    ProgressBar,
    RunState,
    aux_json,
    load_checkpoint,
    log_feedback,
    log_queries,
    save_checkpoint,
    truncate_rows,
    write_json,
)
from trainer.sac import SAC, SACConfig
from trainer.teachers import AsyncTeacher, Teacher, make_teacher

ProgressFn = Callable[[dict], None]


@dataclass
class Run:
    """One run in progress: its options, learner, counters, logs and the session asked of people (if any)."""

    cfg: TrainConfig
    learner: Learner
    state: RunState
    run_dir: Path
    metrics: CsvLog
    feedback_log: CsvLog
    query_log: CsvLog
    bar: ProgressBar
    on_progress: ProgressFn | None
    pending: QuerySession | None = None
    env_rng_at_reset: dict[str, Any] | None = None
    """The env's generator just before the current episode's reset (what a checkpoint restores)."""

    @property
    def preference(self) -> bool:
        return self.cfg.algo != "sac"

    def reward_fn(self):
        """What new rows of the buffer are labelled with: the reward model once it has learned, else the true
        reward (SAC, and PEBBLE before its first session, when rows are relabelled anyway)."""
        return self.learner.model.predict if self.preference and self.state.rounds > 0 else None

    def checkpoint(self, pending: QuerySession | None = None) -> None:
        st = self.state
        st.metrics_rows, st.feedback_rows, st.query_rows = (
            self.metrics.rows,
            self.feedback_log.rows,
            self.query_log.rows,
        )
        save_checkpoint(self.run_dir, self.cfg, st, self.learner, pending, self.env_rng_at_reset or {})


def train(
    cfg: TrainConfig,
    teacher: Teacher | AsyncTeacher | None = None,
    on_progress: ProgressFn | None = None,
    stop: Callable[[], bool] | None = None,
) -> Path:
    """Run ``cfg`` to completion (or resume it) and return its run directory.

    ``teacher``: a scripted teacher (default: ``cfg.teacher``) or an :class:`AsyncTeacher` (people through the study
    server). ``on_progress`` gets a progress dict about once a second; ``stop`` is polled every step and ends the run
    early when it returns True.
    """
    cfg = resolve(cfg)
    tune_process(cfg.threads)
    run = open_run(cfg, teacher, on_progress)
    learner, st = run.learner, run.state
    agent, buffer, window, env = learner.agent, learner.buffer, learner.window, learner.env
    learn_start = cfg.seed_steps + (cfg.pretrain_steps if run.preference else 0)  # first session, critic reset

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
            evaluate_and_log(run)

        # ---- reward learning: the first session ends pre-training, then one every K steps within the budget
        if run.preference and st.feedback_used < (cfg.feedback_budget or 0):
            if st.step == learn_start:
                feedback_session(run, first=True)
                agent.reset_critic()
                for _ in range(cfg.reset_updates):
                    agent.update(buffer.sample(agent.cfg.batch_size, learner.sample_gen))
            elif st.step > learn_start and st.step - st.last_feedback_step >= (cfg.feedback_every or 0):
                feedback_session(run, first=False)
        if cfg.stop_at_budget and run.preference and st.feedback_used >= (cfg.feedback_budget or 0):
            break

        # ---- act
        if st.step < cfg.seed_steps:
            action = learner.rng.uniform(-1.0, 1.0, env.act_dim).astype(np.float32)
        else:
            action = agent.act(obs)
        physics = env.physics_state()
        next_obs, true_r, terminated, truncated, info = env.step(action)
        buffer.add(obs, action, true_r, next_obs, done=terminated)
        window.add_step(obs, action, true_r, info["success"], physics)
        episode_return += true_r
        obs = next_obs

        # ---- policy update: state-entropy reward while pre-training, the (learned) reward after
        if st.step >= cfg.seed_steps and buffer.n_labelled > 0:
            batch = buffer.sample(agent.cfg.batch_size, learner.sample_gen)
            if st.step < learn_start:
                batch = batch._replace(reward=state_entropy_reward(batch, buffer, cfg.knn_k, learner.entropy_stats))
            st.last_update = agent.update(batch)._asdict()
        st.step += 1
        run.bar.update(st, on_progress)

        # ---- episode end (plumbing): commit to the window, label new rows, checkpoint, reset
        if terminated or truncated:
            window.end_episode()
            buffer.label_pending(run.reward_fn())
            st.recent_returns = ([*st.recent_returns, episode_return])[-10:]
            st.episode += 1
            episode_return = 0.0
            run.env_rng_at_reset = env.rng_state()
            if st.step - last_ckpt >= cfg.checkpoint_every or st.step >= cfg.steps:
                run.checkpoint()
                last_ckpt = st.step
            obs, _ = env.reset()
            window.begin_episode(env.episode_context())

    if st.last_eval_step < st.step:
        evaluate_and_log(run)
    summary = {k: getattr(st, k) for k in ("step", "episode", "feedback_used", "labels", "rounds", "last_success")}
    write_json(run.run_dir / "summary.json", summary)
    run.bar.close()
    env.close()
    learner.eval_env.close()
    return run.run_dir


# =============================================================================================================
# Algorithm pieces
# =============================================================================================================


def feedback_session(run: Run, first: bool) -> None:
    """One session: M queries (the last session cut to the budget), their labels, a reward update and a full
    relabel of the buffer. With people (an :class:`AsyncTeacher`) the pairs are submitted and the run checkpointed
    before waiting, so a run killed while they answer resumes waiting for the same pairs."""
    cfg, learner, st = run.cfg, run.learner, run.state
    method = "uniform" if first else cfg.sampling
    T = learner.env.max_episode_steps
    if run.pending is None:
        n = min(int(cfg.queries_per_session or 0), int(cfg.feedback_budget or 0) - st.feedback_used)
        pairs = select_queries(method, learner.window, n, cfg.segment_length, learner.rng, learner.model)
        returns = st.recent_returns[-10:] or [0.0]
        learner.teacher.set_margin(float(np.mean(returns)), cfg.segment_length, T)
        if isinstance(learner.teacher, AsyncTeacher):
            run.pending = QuerySession.of(st.rounds, st.step, method, pairs, learner.window)
            run.bar.set_phase("asking", run.on_progress)
            learner.teacher.submit(run.pending)
            run.checkpoint(run.pending)
    if run.pending is not None:
        assert isinstance(learner.teacher, AsyncTeacher)
        pairs, n = run.pending.pairs, len(run.pending.pairs.seg0.start)
        answer = learner.teacher.collect(run.pending)
        run.pending = None
        run.bar.set_phase("training", run.on_progress)
    else:
        assert not isinstance(learner.teacher, AsyncTeacher)
        answer = learner.teacher.label(pairs.seg0.true_reward, pairs.seg1.true_reward)
    keep = np.flatnonzero(answer.answered)
    learner.data.add(take(pairs.seg0, keep), take(pairs.seg1, keep), answer.labels[keep])
    log_queries(run.query_log, st.rounds, pairs, answer.labels)
    st.feedback_used += n  # a session counts in full against the budget, skipped queries included
    st.labels += len(keep)
    st.rounds += 1
    st.last_feedback_step = st.step
    if learner.data.size > 0:
        terms = terms_for(cfg, learner.window)
        stats = learner.model.fit(learner.data, terms, learner.reward_gen, cfg.reward_epochs)
        st.last_reward = {"accuracy": stats.accuracy, "ce": stats.ce, **stats.aux, "epochs": stats.epochs}
        log_feedback(run.feedback_log, st, method, n, len(keep), stats)
    learner.buffer.relabel(learner.model.predict)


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
# Plumbing: set-up, resume, the evaluation row
# =============================================================================================================


def open_run(cfg: TrainConfig, teacher: Teacher | AsyncTeacher | None, on_progress: ProgressFn | None) -> Run:
    """Build the learner, then resume it from the run directory's checkpoint (``--resume``) or start afresh."""
    preference = cfg.algo != "sac"
    learn_start = cfg.seed_steps + (cfg.pretrain_steps if preference else 0)
    torch.manual_seed(cfg.seed)
    env, eval_env = make_env(cfg.env, seed=cfg.seed), make_env(cfg.env, seed=cfg.seed + 10_000)
    T = env.max_episode_steps
    if preference and learn_start < T:
        raise ValueError(
            f"--seed-steps + --pretrain-steps ({learn_start}) must cover at least one episode ({T} "
            "steps): the first feedback session needs complete episodes to draw segments from"
        )
    if isinstance(teacher, AsyncTeacher) and (learn_start % T or (cfg.feedback_every or 0) % T):
        raise ValueError(
            f"with people in the loop, --seed-steps + --pretrain-steps ({learn_start}) and --feedback-every "
            f"({cfg.feedback_every}) must be multiples of the episode length ({T}): sessions start at episode ends"
        )
    assert cfg.hidden and cfg.depth and cfg.batch_size and cfg.lr and cfg.feedback_budget is not None  # resolve()
    sac_cfg = SACConfig(
        hidden=cfg.hidden, depth=cfg.depth, batch_size=cfg.batch_size, lr=cfg.lr, precision=cfg.precision
    )
    learner = Learner(
        agent=SAC(env.obs_dim, env.act_dim, sac_cfg),
        model=RewardModel(env.obs_dim, env.act_dim, cfg.ensemble, lr=cfg.reward_lr, batch_size=cfg.reward_batch),
        buffer=ReplayBuffer(cfg.steps, env.obs_dim, env.act_dim),
        window=EpisodeWindow(
            cfg.query_window, T, env.obs_dim, env.act_dim, env.state_dim, env.episode_context().shape[0]
        ),
        data=PreferenceData(max(cfg.feedback_budget, 1), cfg.segment_length, env.obs_dim, env.act_dim),
        teacher=teacher if teacher is not None else make_teacher(cfg.teacher, np.random.default_rng(cfg.seed + 3)),
        entropy_stats=RunningStd(),
        env=env,
        eval_env=eval_env,
        rng=np.random.default_rng(cfg.seed),
        sample_gen=torch.Generator().manual_seed(cfg.seed + 1),
        reward_gen=torch.Generator().manual_seed(cfg.seed + 2),
    )
    run_dir = Path(cfg.out or ".")
    st, pending = RunState(), None
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.resume and (run_dir / "checkpoint.pt").exists():
        st, pending = load_checkpoint(run_dir, learner)
        truncate_rows(run_dir / "metrics.csv", METRIC_COLUMNS, st.metrics_rows)
        truncate_rows(run_dir / "feedback.csv", FEEDBACK_COLUMNS, st.feedback_rows)
        truncate_rows(run_dir / "queries.csv", QUERY_COLUMNS, st.query_rows)
        learner.buffer.relabel(learner.model.predict if preference and st.rounds > 0 else None)
    else:
        for stale in ("metrics.csv", "feedback.csv", "queries.csv", "checkpoint.pt"):
            (run_dir / stale).unlink(missing_ok=True)
        for chunk in run_dir.glob("buffer_*.npz"):
            chunk.unlink()
    write_json(run_dir / "config.json", asdict(cfg))
    return Run(
        cfg=cfg,
        learner=learner,
        state=st,
        run_dir=run_dir,
        metrics=CsvLog(run_dir / "metrics.csv", METRIC_COLUMNS),
        feedback_log=CsvLog(run_dir / "feedback.csv", FEEDBACK_COLUMNS),
        query_log=CsvLog(run_dir / "queries.csv", QUERY_COLUMNS),
        bar=ProgressBar(cfg, st.step, learn_start, enabled=cfg.progress),
        on_progress=on_progress,
        pending=pending,
        env_rng_at_reset=env.rng_state(),
    )


AUX_KEYS_NOT_LOSSES = ("accuracy", "ce", "epochs")


def evaluate_and_log(run: Run) -> None:
    st, learner = run.state, run.learner
    ev = evaluate(learner.agent, learner.model, learner.eval_env, run.cfg.eval_episodes)
    st.last_success = ev.success_rate
    st.last_eval_step = st.step
    r, u = st.last_reward, st.last_update
    aux = {k: v for k, v in r.items() if k not in AUX_KEYS_NOT_LOSSES}
    run.metrics.write(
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
            "aux_losses": aux_json(aux) if r else "",
            "critic_loss": u.get("critic_loss", ""),
            "actor_loss": u.get("actor_loss", ""),
            "alpha": u.get("alpha", ""),
            "entropy": u.get("entropy", ""),
        }
    )
