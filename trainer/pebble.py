"""PEBBLE (Lee et al. 2021a) and ADLoss (PEBBLE + Eq. 7/8), and SAC on the true reward, in one loop.

Read top to bottom: set-up, the loop (evaluate, ask and learn the reward, act, update the policy, end episodes and
checkpoint), then the pieces it calls: a feedback session, evaluation. Banner comments split the algorithm from the
plumbing, which lives in ``rundir.py`` (logs, checkpoints, progress) and ``config.py`` (options and their checks).
The teacher is anything with the ``Teacher`` interface: a scripted one, or the remote one (labels from people
through the study server, ``trainer/study/worker.py``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.aux_terms import TermState, reward_update
from trainer.buffer import EpisodeWindow, ReplayBuffer
from trainer.config import TrainConfig, resolve, torch_device
from trainer.entropy import RunningStd, state_entropy_reward
from trainer.envs import PrefEnv, make_env
from trainer.perf import tune_process
from trainer.queries import QueryPairs, QuerySession, select_queries, take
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
    check_run_dir,
    fitted_teacher_of,
    load_checkpoint,
    log_feedback,
    log_queries,
    mirror_to_tensorboard,
    run_config,
    save_checkpoint,
    truncate_rows,
    write_json,
)
from trainer.sac import SAC, SACConfig
from trainer.teachers import AsyncTeacher, FittedTeacher, ScriptedTeacher, Teacher, TeacherAnswer, make_teacher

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
    """The session asked of people and not yet learned from (saved in every checkpoint until it is)."""
    asking: Asking | None = None
    """pipelined: the background upload of ``pending`` and the wait for its labels."""
    env_rng_at_reset: dict[str, Any] | None = None
    """The env's generator just before the current episode's reset (what a checkpoint restores)."""
    term_state: TermState = field(default_factory=TermState)
    """What auxiliary terms keep across feedback sessions (SURF's unlabelled pool; in every checkpoint)."""

    pipelined: bool = field(init=False)
    """The agent trains on while people label (only people answer later; a scripted teacher answers at once)."""

    @property
    def preference(self) -> bool:
        return self.cfg.algo != "sac"

    def __post_init__(self) -> None:
        # decided once: a Protocol isinstance check is too slow to make at every env step
        self.pipelined = self.cfg.loop == "pipelined" and isinstance(self.learner.teacher, AsyncTeacher)

    def asked_feedback(self) -> int:
        """Queries asked so far: those learned from plus the pending session's."""
        pending = len(self.pending.pairs.seg0.start) if self.pending is not None else 0
        return self.state.feedback_used + pending

    def reward_fn(self):
        """What new rows of the buffer are labelled with: the reward model once it has learned, else the true
        reward (SAC, and PEBBLE before its first session, when rows are relabelled anyway)."""
        return self.learner.model.predict if self.preference and self.state.rounds > 0 else None

    def checkpoint(self) -> None:
        state = self.state
        state.metrics_rows, state.feedback_rows, state.query_rows = (
            self.metrics.rows,
            self.feedback_log.rows,
            self.query_log.rows,
        )
        save_checkpoint(
            self.run_dir,
            self.cfg,
            state,
            self.learner,
            self.pending,
            self.env_rng_at_reset or {},
            self.term_state.state_dict(),
        )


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
    tensorboard = mirror_to_tensorboard(
        cfg.tensorboard, {"metrics": run.metrics, "feedback": run.feedback_log}, run.run_dir
    )
    try:
        return run_loop(run, stop)
    finally:  # also when the run fails or is interrupted: no writer thread or open event file left behind
        if tensorboard is not None:
            tensorboard.close()


def run_loop(run: Run, stop: Callable[[], bool] | None) -> Path:
    """The loop of :func:`train` on an opened run, to its end (or until ``stop``); returns the run directory."""
    cfg, on_progress = run.cfg, run.on_progress
    learner, state = run.learner, run.state
    agent, buffer, window, env = learner.agent, learner.buffer, learner.window, learner.env
    learn_start = cfg.seed_steps + (cfg.pretrain_steps if run.preference else 0)  # first session, critic reset
    budget = cfg.feedback_budget or 0

    # =========================================================================================================
    # The loop
    # =========================================================================================================
    obs, _ = env.reset()
    window.begin_episode(env.episode_context())
    episode_return = 0.0
    last_ckpt = state.step
    at_episode_start = True
    if run.pipelined and run.pending is not None:  # resumed while people were labelling: wait for them again
        assert isinstance(learner.teacher, AsyncTeacher)
        run.asking = Asking(learner.teacher, run.pending, state)
    while state.step < cfg.steps:
        if stop is not None and stop():
            break
        # ---- evaluation
        if state.step > 0 and state.step % cfg.eval_every == 0 and state.last_eval_step < state.step:
            evaluate_and_log(run)

        # ---- reward learning: the first session ends pre-training, then one every K steps within the budget
        if run.pipelined:
            if pipelined_feedback(run, learn_start, at_episode_start, stop):
                break
        elif run.preference and state.feedback_used < (cfg.feedback_budget or 0):
            if state.step == learn_start:
                feedback_session(run, first=True)
                end_pretraining(run)
            elif state.step > learn_start and state.step - state.last_feedback_step >= (cfg.feedback_every or 0):
                feedback_session(run, first=False)
        if cfg.stop_at_budget and run.preference and run.pending is None and state.feedback_used >= budget:
            break
        at_episode_start = False

        # ---- act
        if state.step < cfg.seed_steps:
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
        if state.step >= cfg.seed_steps and buffer.n_labelled > 0:
            batch = buffer.sample(agent.cfg.batch_size, learner.sample_gen)
            if run.preference and state.rounds == 0:  # pre-training (pipelined: until the first labels are learned)
                batch = batch._replace(reward=state_entropy_reward(batch, buffer, cfg.knn_k, learner.entropy_stats))
            state.last_update = agent.update(batch)._asdict()
        state.step += 1
        run.bar.update(state, on_progress)

        # ---- episode end (plumbing): commit to the window, label new rows, checkpoint, reset
        if terminated or truncated:
            window.end_episode()
            buffer.label_pending(run.reward_fn())
            state.recent_returns = ([*state.recent_returns, episode_return])[-10:]
            state.episode += 1
            episode_return = 0.0
            run.env_rng_at_reset = env.rng_state()
            if state.step - last_ckpt >= cfg.checkpoint_every or state.step >= cfg.steps:
                run.checkpoint()
                last_ckpt = state.step
            obs, _ = env.reset()
            window.begin_episode(env.episode_context())
            at_episode_start = True

    if run.asking is not None:
        run.asking.cancel()
    if state.last_eval_step < state.step:
        evaluate_and_log(run)
    summary: dict[str, Any] = {
        k: getattr(state, k) for k in ("step", "episode", "feedback_used", "labels", "rounds", "last_success")
    }
    summary["loop"] = "pipelined" if run.pipelined else "synchronous"
    summary["device"] = str(learner.agent.device)
    write_json(run.run_dir / "summary.json", summary)
    run.bar.close()
    env.close()
    learner.eval_env.close()
    return run.run_dir


# =============================================================================================================
# Algorithm pieces
# =============================================================================================================


def feedback_session(run: Run, first: bool) -> None:
    """The synchronous session (the paper's): M queries (the last session cut to the budget), their labels, a reward
    update and a full relabel of the buffer, while the agent waits. With people (an :class:`AsyncTeacher`) the pairs
    are submitted and the run checkpointed before waiting, so a run killed while they answer resumes waiting for
    the same pairs (uploading any the killed worker had not)."""
    learner = run.learner
    if run.pending is None:
        pairs = ask(run, first)
        if not isinstance(learner.teacher, AsyncTeacher):
            answer = learner.teacher.label(pairs.seg0.true_reward, pairs.seg1.true_reward)
            learn_from(run, pairs, answer, "uniform" if first else run.cfg.sampling)
            return
    assert run.pending is not None and isinstance(learner.teacher, AsyncTeacher)
    session = run.pending
    if session.resumed:
        learner.teacher.submit(session)
    answer = learner.teacher.collect(session)
    run.bar.set_phase("training", run.on_progress)
    learn_from(run, session.pairs, answer, session.sampling, session=session)


def pipelined_feedback(run: Run, learn_start: int, at_episode_start: bool, stop: Callable[[], bool] | None) -> bool:
    """The pipelined session schedule, called every step; returns True when the run should end (stop_at_budget).

    A session is asked when it is due (at ``learn_start``, then ``feedback_every`` steps after the last was asked)
    at an episode start, and only when none is pending: its pairs are uploaded and its labels awaited in a
    background thread while the agent trains on with the current reward model. When the labels are in, the reward
    model learns from them and the buffer is relabelled at once. The agent waits for them only when it has run
    ``max_steps_ahead`` steps past the pending session's step."""
    cfg, state = run.cfg, run.state
    budget = cfg.feedback_budget or 0
    if run.pending is not None and run.asking is not None:
        ahead = state.step - run.pending.step
        must_wait = ahead >= (cfg.max_steps_ahead or 0) or (cfg.stop_at_budget and run.asked_feedback() >= budget)
        if not run.asking.done.is_set() and must_wait:
            run.bar.set_phase("waiting for labels", run.on_progress)
            while not run.asking.done.wait(0.5):
                if stop is not None and stop():
                    return True
        if run.asking.done.is_set():
            session, answer = run.pending, run.asking.result()
            first = session.index == 0
            run.asking = None
            learn_from(run, session.pairs, answer, session.sampling, session=session)
            if first:
                end_pretraining(run)
            run.bar.set_phase("training", run.on_progress)
    if run.pending is None:
        if cfg.stop_at_budget and state.feedback_used >= budget:
            return True
        due = state.step == learn_start or (
            state.step > learn_start
            and state.rounds > 0
            and state.step - state.last_feedback_step >= (cfg.feedback_every or 0)
        )
        if at_episode_start and due and state.feedback_used < budget and state.step >= learn_start:
            first = state.rounds == 0
            ask(run, first, background=True)
    return False


def ask(run: Run, first: bool, background: bool = False) -> QueryPairs:
    """Select a session's pairs with the current reward model; with people, submit them (in a background thread
    when ``background``: the pipelined loop) and checkpoint with the session pending."""
    cfg, learner, state = run.cfg, run.learner, run.state
    method = "uniform" if first else cfg.sampling
    n = min(int(cfg.queries_per_session or 0), int(cfg.feedback_budget or 0) - state.feedback_used)
    pairs = select_queries(method, learner.window, n, cfg.segment_length, learner.rng, learner.model)
    returns = state.recent_returns[-10:] or [0.0]
    learner.teacher.set_margin(float(np.mean(returns)), cfg.segment_length, learner.env.max_episode_steps)
    state.last_feedback_step = state.step
    if isinstance(learner.teacher, AsyncTeacher):
        run.pending = QuerySession.of(state.rounds, state.step, method, pairs, learner.window)
        if background:
            run.asking = Asking(learner.teacher, run.pending, state)
            # the participant is waiting for this session: its first pair gets the cores, training resumes after
            run.pending.first_pair_up.wait(FIRST_PAIR_WAIT_S)
        else:
            run.bar.set_phase("asking", run.on_progress)
            learner.teacher.submit(run.pending)
        run.checkpoint()
    return pairs


def learn_from(
    run: Run, pairs: QueryPairs, answer: TeacherAnswer, method: str, session: QuerySession | None = None
) -> None:
    """A session's labels into D_h, then a reward update (Eq. 8 with the algorithm's auxiliary terms) and a full
    relabel of the buffer. A session counts in full against the budget, skipped queries included."""
    cfg, learner, state = run.cfg, run.learner, run.state
    n = len(pairs.seg0.start)
    asked_step = session.step if session is not None else state.step
    answered_step = session.answered_step if session is not None and session.answered_step is not None else state.step
    keep = np.flatnonzero(answer.answered)
    learner.data.add(take(pairs.seg0, keep), take(pairs.seg1, keep), answer.labels[keep])
    log_queries(run.query_log, state.rounds, pairs, answer.labels)
    run.pending = None
    state.feedback_used += n
    state.labels += len(keep)
    state.rounds += 1
    if learner.data.size > 0:
        stats = reward_update(cfg, learner.model, learner.data, learner.window, run.term_state, learner.reward_gen)
        state.last_reward = {"accuracy": stats.accuracy, "ce": stats.ce, **stats.aux, "epochs": stats.epochs}
        steps = {"asked_step": asked_step, "answered_step": answered_step, "trained_step": state.step}
        log_feedback(run.feedback_log, state, method, n, len(keep), stats, loop=loop_name(run), steps=steps)
        if session is not None and isinstance(learner.teacher, AsyncTeacher):
            learner.teacher.trained(session, loop=loop_name(run), **steps)
    learner.buffer.relabel(learner.model.predict)


def loop_name(run: Run) -> str:
    return "pipelined" if run.pipelined else "synchronous"


def end_pretraining(run: Run) -> None:
    """After the first session's reward update: fresh critics (PEBBLE), then a few updates on the learned reward."""
    agent, learner = run.learner.agent, run.learner
    agent.reset_critic()
    for _ in range(run.cfg.reset_updates):
        agent.update(learner.buffer.sample(agent.cfg.batch_size, learner.sample_gen))


FIRST_PAIR_WAIT_S = 15.0
"""pipelined: longest the agent pauses after asking while the session's first pair renders and uploads."""


class Asking(threading.Thread):
    """pipelined: uploads a session's pairs (any not yet on the server) and waits for its labels, off the training
    thread. ``done`` is set when the answer (or an error, re-raised by :meth:`result`) is in; the env step at which
    the labels arrived is kept on the session."""

    def __init__(self, teacher: AsyncTeacher, session: QuerySession, state: RunState) -> None:
        super().__init__(daemon=True, name=f"asking-{session.index}")
        self.teacher, self.session, self.state = teacher, session, state
        self.done = threading.Event()
        self._answer: TeacherAnswer | None = None
        self._error: BaseException | None = None
        self.start()

    def run(self) -> None:
        try:
            try:
                self.teacher.submit(self.session)
            finally:
                self.session.first_pair_up.set()  # uploaded, or never will be: the agent waits no longer
            self._answer = self.teacher.collect(self.session)
            self.session.answered_step = self.state.step
        except BaseException as e:  # handed to the training thread by result()
            self._error = e
        finally:
            self.done.set()

    def result(self) -> TeacherAnswer:
        self.done.wait()
        if self._error is not None:
            raise self._error
        assert self._answer is not None
        return self._answer

    def cancel(self) -> None:
        """The run ends with this session unanswered: stop waiting for it (the thread is a daemon)."""
        cancel = getattr(self.teacher, "cancel", None)
        if cancel is not None:
            cancel()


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
    fitted = fitted_teacher_of(cfg) if teacher is None else None
    check_run_dir(cfg, fitted)  # before anything is built or written
    preference = cfg.algo != "sac"
    learn_start = cfg.seed_steps + (cfg.pretrain_steps if preference else 0)
    torch.manual_seed(cfg.seed)
    env = make_env(cfg.env, seed=cfg.seed, obs_mode=cfg.metaworld_obs)
    eval_env = make_env(cfg.env, seed=cfg.seed + 10_000, obs_mode=cfg.metaworld_obs)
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
    device = torch_device(cfg.device)
    sac_cfg = SACConfig(
        hidden=cfg.hidden,
        depth=cfg.depth,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        precision=cfg.precision,
        init=cfg.sac_init,
        device=str(device),
    )
    learner = Learner(
        agent=SAC(env.obs_dim, env.act_dim, sac_cfg),
        model=RewardModel(
            env.obs_dim, env.act_dim, cfg.ensemble, lr=cfg.reward_lr, batch_size=cfg.reward_batch, device=device
        ),
        buffer=ReplayBuffer(cfg.steps, env.obs_dim, env.act_dim),
        window=EpisodeWindow(
            cfg.query_window, T, env.obs_dim, env.act_dim, env.state_dim, env.episode_context().shape[0]
        ),
        data=PreferenceData(max(cfg.feedback_budget, 1), cfg.segment_length, env.obs_dim, env.act_dim),
        teacher=teacher if teacher is not None else scripted_teacher(cfg, fitted),
        entropy_stats=RunningStd(),
        env=env,
        eval_env=eval_env,
        rng=np.random.default_rng(cfg.seed),
        sample_gen=torch.Generator().manual_seed(cfg.seed + 1),
        reward_gen=torch.Generator().manual_seed(cfg.seed + 2),
    )
    run_dir = Path(cfg.out or ".")
    state, pending, term_state = RunState(), None, TermState()
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.resume and (run_dir / "checkpoint.pt").exists():
        state, pending = load_checkpoint(run_dir, learner, term_state)  # SURF's pool too (none in old checkpoints)
        term_state.fit_config(cfg)  # a pool of other segment lengths is refused here, before any file changes
        if pending is not None:
            pending.resumed = True  # the killed worker may not have uploaded all its pairs
        truncate_rows(run_dir / "metrics.csv", METRIC_COLUMNS, state.metrics_rows)
        truncate_rows(run_dir / "feedback.csv", FEEDBACK_COLUMNS, state.feedback_rows)
        truncate_rows(run_dir / "queries.csv", QUERY_COLUMNS, state.query_rows)
        learner.buffer.relabel(learner.model.predict if preference and state.rounds > 0 else None)
    else:
        for stale in ("metrics.csv", "feedback.csv", "queries.csv", "checkpoint.pt"):
            (run_dir / stale).unlink(missing_ok=True)
        for chunk in run_dir.glob("buffer_*.npz"):
            chunk.unlink()
    write_json(run_dir / "config.json", run_config(cfg, fitted))
    return Run(
        cfg=cfg,
        learner=learner,
        state=state,
        run_dir=run_dir,
        metrics=CsvLog(run_dir / "metrics.csv", METRIC_COLUMNS),
        feedback_log=CsvLog(run_dir / "feedback.csv", FEEDBACK_COLUMNS),
        query_log=CsvLog(run_dir / "queries.csv", QUERY_COLUMNS),
        bar=ProgressBar(cfg, state.step, learn_start, enabled=cfg.progress),
        on_progress=on_progress,
        pending=pending,
        env_rng_at_reset=env.rng_state(),
        term_state=term_state,
    )


def scripted_teacher(cfg: TrainConfig, fitted: FittedTeacher | None) -> ScriptedTeacher:
    """``cfg.teacher`` as a scripted teacher; a fitted one with the parameters read (and recorded) once."""
    rng = np.random.default_rng(cfg.seed + 3)
    return ScriptedTeacher(fitted.params, rng) if fitted is not None else make_teacher(cfg.teacher, rng)


AUX_KEYS_NOT_LOSSES = ("accuracy", "ce", "epochs")


def evaluate_and_log(run: Run) -> None:
    state, learner = run.state, run.learner
    ev = evaluate(learner.agent, learner.model, learner.eval_env, run.cfg.eval_episodes)
    state.last_success = ev.success_rate
    state.last_eval_step = state.step
    r, u = state.last_reward, state.last_update
    aux = {k: v for k, v in r.items() if k not in AUX_KEYS_NOT_LOSSES}
    run.metrics.write(
        {
            "step": state.step,
            "episode": state.episode,
            "feedback_used": state.feedback_used,
            "labels": state.labels,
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
