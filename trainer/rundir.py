"""Run-directory plumbing: the run's counters and learner, CSV logs (append-only, fsynced, truncated on resume),
checkpoints (atomic) and their restore, and the progress bar.

A run directory holds ``config.json``, ``metrics.csv`` (one row per evaluation), ``feedback.csv`` (one row per feedback
session), ``queries.csv`` (every queried pair), ``summary.json``, ``checkpoint.pt`` and ``buffer_*.npz`` chunks.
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
from trainer.config import TrainConfig
from trainer.entropy import RunningStd
from trainer.envs import PrefEnv
from trainer.queries import QueryPairs, QuerySession
from trainer.reward_model import PreferenceData, RewardModel, RewardStats
from trainer.sac import SAC
from trainer.teachers import AsyncTeacher, Teacher


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsynced and renamed, so a kill never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    """``data`` as indented JSON, atomically (:func:`write_atomic`)."""
    write_atomic(path, json.dumps(data, indent=2) + "\n")


@dataclass
class RunState:
    """The run's counters and latest statistics: what a checkpoint restores exactly besides the learner."""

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
class Learner:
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
    "aux_losses",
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
    "aux_losses",
    "loop",
    "asked_step",
    "answered_step",
    "trained_step",
]


def aux_json(aux: dict[str, float]) -> str:
    """The auxiliary losses of a reward update as the ``aux_losses`` column: JSON by term name (ADLoss's is "ad")."""
    return json.dumps({k: round(v, 6) for k, v in aux.items()}, sort_keys=True)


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


def log_feedback(
    log: CsvLog,
    state: RunState,
    method: str,
    n: int,
    answered: int,
    stats: RewardStats,
    loop: str,
    steps: dict[str, int],
) -> None:
    """One row per feedback session; ``steps``: the env steps at which it was asked, answered and trained on."""
    log.write(
        {
            "step": state.step,
            "round": state.rounds,
            "sampling": method,
            "queries": n,
            "answered": answered,
            "feedback_used": state.feedback_used,
            "labels": state.labels,
            "epochs": stats.epochs,
            "reward_accuracy": stats.accuracy,
            "ce_loss": stats.ce,
            "aux_losses": aux_json(stats.aux),
            "loop": loop,
            **steps,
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

    def _info(self, state: RunState) -> dict[str, Any]:
        elapsed = time.monotonic() - self._t0
        rate = (state.step - self._s0) / elapsed if elapsed > 0 and state.step > self._s0 else None
        k = self.cfg.feedback_every or 0
        nxt = self.learn_start if state.step < self.learn_start else max(state.last_feedback_step, 0) + k
        phase = self.phase
        if phase == "training":
            phase = (
                "exploring"
                if state.step < self.cfg.seed_steps
                else ("pretraining" if state.step < self.learn_start else "training")
            )
        return {
            "phase": phase,
            "step": state.step,
            "total_steps": self.cfg.steps,
            "feedback_used": state.feedback_used,
            "last_success": None if math.isnan(state.last_success) else state.last_success,
            "steps_per_s": rate,
            "eta_s": (self.cfg.steps - state.step) / rate if rate else None,
            "next_session_in_s": max(nxt - state.step, 0) / rate if rate else None,
        }

    def update(self, state: RunState, on_progress: Callable[[dict], None] | None) -> None:
        self._bar.update(1)
        now = time.monotonic()
        if now - self._last > 1.0:
            self._last = now
            if self.phase == "starting":
                self.phase = "training"
            self._bar.set_postfix(fb=state.feedback_used, succ=f"{state.last_success:.0f}%", refresh=False)
            if on_progress is not None:
                on_progress(self._info(state))
            self._state = state

    def set_phase(self, phase: str, on_progress: Callable[[dict], None] | None) -> None:
        self.phase = phase
        state = getattr(self, "_st", None)
        if on_progress is not None and state is not None:
            on_progress(self._info(state))

    def close(self) -> None:
        self._bar.close()


def save_checkpoint(
    run_dir: Path,
    cfg: TrainConfig,
    state: RunState,
    learner: Learner,
    pending: QuerySession | None,
    env_rng: dict[str, Any],
) -> None:
    """Everything to continue exactly: written to a temporary file and renamed, so a kill never leaves half.

    Checkpoints are taken at episode ends, before the env's reset; ``env_rng`` is the env's generator state then,
    so a resumed run resets into the same next episode. ``pending`` is a session asked of people, not yet answered.
    """
    state.buffer_saved_upto, chunk = learner.buffer.save_new_rows(run_dir, state.buffer_saved_upto)
    if chunk is not None:
        state.buffer_chunks.append(chunk)
    teacher_rng = getattr(learner.teacher, "rng", None)
    es = learner.entropy_stats
    ckpt = {
        "state": asdict(state),
        "config": asdict(cfg),
        "agent": learner.agent.state_dict(),
        "reward_model": learner.model.state_dict(),
        "window": learner.window.state_dict(),
        "data": learner.data.state_dict(),
        "pending": pending.state_dict() if pending is not None else None,
        "entropy_stats": (es.mean, es.var, es.count),
        "rng": learner.rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "sample_gen": learner.sample_gen.get_state(),
        "reward_gen": learner.reward_gen.get_state(),
        "teacher_rng": teacher_rng.bit_generator.state if teacher_rng is not None else None,
        "env_rng": env_rng,
        "eval_env_rng": learner.eval_env.rng_state(),
    }
    tmp = run_dir / "checkpoint.pt.tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, run_dir / "checkpoint.pt")


def load_checkpoint(run_dir: Path, learner: Learner) -> tuple[RunState, QuerySession | None]:
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    state = RunState(**{f.name: ckpt["state"][f.name] for f in fields(RunState) if f.name in ckpt["state"]})
    learner.agent.load_state_dict(ckpt["agent"])
    learner.model.load_state_dict(ckpt["reward_model"])
    learner.window.load_state_dict(ckpt["window"])
    learner.data.load_state_dict(ckpt["data"])
    learner.buffer.load_chunks(run_dir, state.buffer_chunks)
    es = learner.entropy_stats
    es.mean, es.var, es.count = ckpt["entropy_stats"]
    learner.rng.bit_generator.state = ckpt["rng"]
    torch.set_rng_state(ckpt["torch_rng"])
    learner.sample_gen.set_state(ckpt["sample_gen"])
    learner.reward_gen.set_state(ckpt["reward_gen"])
    teacher_rng = getattr(learner.teacher, "rng", None)
    if teacher_rng is not None and ckpt["teacher_rng"] is not None:
        teacher_rng.bit_generator.state = ckpt["teacher_rng"]
    learner.env.set_rng_state(ckpt["env_rng"])
    learner.eval_env.set_rng_state(ckpt["eval_env_rng"])
    # chunk files written after this checkpoint by the killed process are not referenced; remove them
    for chunk in run_dir.glob("buffer_*.npz"):
        if chunk.name not in state.buffer_chunks:
            chunk.unlink()
    pending = QuerySession.from_state_dict(ckpt["pending"]) if ckpt.get("pending") else None
    return state, pending
