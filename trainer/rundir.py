"""Run-directory plumbing: the run's counters and learner, CSV logs (append-only, fsynced, truncated on resume),
checkpoints (atomic) and their restore, and the progress bar.

A run directory holds ``config.json``, ``metrics.csv`` (one row per evaluation), ``feedback.csv`` (one row per feedback
session), ``queries.csv`` (every queried pair), ``summary.json``, ``checkpoint.pt`` and ``buffer_*.npz`` chunks; with
``--tensorboard DIR`` the metrics and feedback rows also go to TensorBoard event files in DIR
(:class:`TensorBoardMirror`).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import time
import warnings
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
from trainer.teachers import FITTED_PREFIX, AsyncTeacher, FittedTeacher, Teacher, load_fitted_teacher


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


def fitted_teacher_of(cfg: TrainConfig) -> FittedTeacher | None:
    """The fitted teacher ``cfg.teacher`` names (``fitted:FILE#p``), read once, or None for a preset."""
    return load_fitted_teacher(cfg.teacher) if cfg.teacher.startswith(FITTED_PREFIX) else None


def check_run_dir(cfg: TrainConfig, fitted: FittedTeacher | None) -> None:
    """Refuse, before anything is written, a run its directories cannot hold (ValueError):

    - ``--resume`` of a run trained with a fitted teacher whose file has changed since (config.json's
      ``teacher_fitted`` sha256): the run would go on with other parameters;
    - ``--resume`` with another value of an option the checkpoint's arrays and networks were built from
      (:data:`FIXED_ON_RESUME`, against config.json): the restore could not fit them, or would fit them to a run
      they do not belong to;
    - ``--tensorboard DIR`` where DIR holds another run's event files (:data:`TB_MARKER`)."""
    run_dir = Path(cfg.out or ".")
    config = run_dir / "config.json"
    if cfg.resume and (run_dir / "checkpoint.pt").exists() and config.exists():
        check_resume_options(cfg, json.loads(config.read_text()) or {}, run_dir)
    if cfg.resume and fitted is not None and (run_dir / "checkpoint.pt").exists() and config.exists():
        old = (json.loads(config.read_text()) or {}).get("teacher_fitted")
        if isinstance(old, dict) and old.get("sha256") != fitted.sha256:
            raise ValueError(
                f"--resume: {run_dir} was trained with the teacher file {old.get('path')} (sha256 "
                f"{str(old.get('sha256'))[:12]}...), and {fitted.path} now has sha256 {fitted.sha256[:12]}... "
                "(re-fitted or changed): restore that file, or start a new run (another --out)"
            )
    if cfg.tensorboard:
        owner = tensorboard_owner(Path(cfg.tensorboard))
        mine = str(run_dir.resolve())
        if owner is not None and owner != mine:
            raise ValueError(
                f"--tensorboard {cfg.tensorboard} holds the event files of the run {owner}; give this run "
                f"(--out {mine}) a TensorBoard directory of its own, e.g. {Path(cfg.tensorboard) / run_dir.name}"
            )


FIXED_ON_RESUME = ("algo", "env", "metaworld_obs", "segment_length", "ensemble", "hidden", "depth", "query_window")
"""Options a resumed run must keep: the checkpoint's networks (SAC's and the reward model's widths, depth and
ensemble), its stored segments and episode window (their lengths, the env's dimensions) and the auxiliary terms'
state (the algorithm) were built from them. Others (``--steps``, ``--feedback-budget``, ``--device``, ...) may
change; config.json is rewritten with the resumed run's options."""


def check_resume_options(cfg: TrainConfig, old: dict[str, Any], run_dir: Path) -> None:
    """ValueError naming every :data:`FIXED_ON_RESUME` option whose value differs from the run's config.json
    (``old``); an option config.json does not hold (written before it existed) is not compared."""
    new = asdict(cfg)
    changed = [k for k in FIXED_ON_RESUME if k in old and old[k] != new[k]]
    if changed:
        what = ", ".join(f"--{k.replace('_', '-')} {old[k]} (now {new[k]})" for k in changed)
        raise ValueError(
            f"--resume: {run_dir} was trained with {what}; its checkpoint was built for those values: resume it "
            "with them, or start a new run (another --out)"
        )


def run_config(cfg: TrainConfig, fitted: FittedTeacher | None) -> dict[str, Any]:
    """config.json: every option, and for a fitted teacher its file's absolute path, sha256 and the parameters
    used (``teacher_fitted``)."""
    out = asdict(cfg)
    if fitted is not None:
        out["teacher_fitted"] = fitted.record()
    return out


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
        self.on_row: Callable[[dict[str, str]], None] | None = None
        """Called with each row as written (the CSV's strings) after it is on disk: the TensorBoard mirror."""
        self.rows = len(read_csv(path))
        new = not path.exists() or path.stat().st_size == 0
        self._f = path.open("a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=columns)
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        text = {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
        self._w.writerow(text)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.rows += 1
        if self.on_row is not None:
            self.on_row({k: str(v) for k, v in text.items()})


class TensorBoardMirror:
    """The rows of a run's CSV logs as TensorBoard scalars in ``log_dir`` (``--tensorboard DIR``): tag
    ``<log>/<column>`` (``metrics/success_rate``, ``feedback/ce_loss``, ``metrics/aux_losses/ad``, ...) at the row's
    ``step``, the value the CSV holds. The CSVs stay the source of truth: opening the mirror removes the event files
    it wrote before in ``log_dir`` and writes every row the (resumed, truncated) CSVs hold, so the events never hold
    a row the CSV lost; each new row is then added and flushed. ``log_dir`` belongs to one run, recorded in its
    :data:`TB_MARKER`: a directory holding another run's events is refused, never emptied. A failing write warns
    and turns the mirror off (:meth:`_row`). torch.utils.tensorboard is imported only here."""

    SUFFIX = ".prefstudy"

    def __init__(self, log_dir: Path, logs: dict[str, CsvLog], run_dir: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        owner, mine = tensorboard_owner(log_dir), str(run_dir.resolve())
        if owner is not None and owner != mine:  # check_run_dir refused it already; never delete another run's
            raise ValueError(f"--tensorboard {log_dir} holds the event files of the run {owner}")
        log_dir.mkdir(parents=True, exist_ok=True)
        write_json(log_dir / TB_MARKER, {"run_dir": mine})
        for old in log_dir.glob(f"events.out.tfevents.*{self.SUFFIX}"):
            old.unlink()
        self.logs = logs
        self.writer = SummaryWriter(str(log_dir), filename_suffix=self.SUFFIX)
        for name, log in logs.items():
            for row in read_csv(log.path):
                self._add(name, row)
            log.on_row = lambda row, name=name: self._row(name, row)
        self.writer.flush()

    def _row(self, name: str, row: dict[str, str]) -> None:
        """A new row; a failing write (a full disk, a removed directory) warns once and turns the mirror off, the
        run goes on (the CSVs hold everything)."""
        try:
            self._add(name, row)
            self.writer.flush()
        except Exception as e:  # whatever the writer raises: the mirror must never end a run
            warnings.warn(
                f"--tensorboard: writing the event files failed ({type(e).__name__}: {e}); TensorBoard logging is "
                "off for the rest of the run (metrics.csv and feedback.csv are complete)",
                RuntimeWarning,
                stacklevel=2,
            )
            self.disable()

    def disable(self) -> None:
        for log in self.logs.values():
            log.on_row = None
        with contextlib.suppress(Exception):  # closing a broken writer may fail the same way; the CSVs count
            self.writer.close()

    def _add(self, name: str, row: dict[str, str]) -> None:
        step = int(float(row["step"]))
        for column, text in row.items():
            if column == "step":
                continue
            for tag, value in scalars(f"{name}/{column}", text):
                self.writer.add_scalar(tag, value, global_step=step)

    def close(self) -> None:
        self.writer.close()


def scalars(tag: str, text: str) -> list[tuple[str, float]]:
    """What a CSV cell is as TensorBoard scalars: a number, a JSON object of numbers (``aux_losses``: one tag per
    key), or nothing (empty, or text such as ``sampling``)."""
    if not text:
        return []
    try:
        return [(tag, float(text))]
    except ValueError:
        pass
    if text.startswith("{"):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError:
            return []
        return [(f"{tag}/{k}", float(v)) for k, v in obj.items() if isinstance(v, int | float)]
    return []


TB_MARKER = "prefstudy-run.json"
"""In a --tensorboard DIR: ``{"run_dir": <absolute path>}``, the run whose event files DIR holds."""


def tensorboard_owner(log_dir: Path) -> str | None:
    """The run directory whose event files ``log_dir`` holds (its :data:`TB_MARKER`), None when it holds none; a DIR
    with prefstudy event files but no marker (or an unreadable one) belongs to an unknown run, ``"?"``."""
    marker = log_dir / TB_MARKER
    if marker.exists():
        try:
            return str(json.loads(marker.read_text())["run_dir"])
        except (OSError, ValueError, KeyError, TypeError):
            return "? (unreadable " + str(marker) + ")"
    if log_dir.is_dir() and any(log_dir.glob(f"events.out.tfevents.*{TensorBoardMirror.SUFFIX}")):
        return f"? (event files without {TB_MARKER})"
    return None


def mirror_to_tensorboard(
    log_dir: str | None, logs: dict[str, CsvLog], run_dir: Path | None = None
) -> TensorBoardMirror | None:
    """A :class:`TensorBoardMirror` of ``logs`` in ``log_dir`` for the run in ``run_dir`` (default: the directory
    of the first log), or None (and nothing imported) without one."""
    if not log_dir:
        return None
    owner = run_dir if run_dir is not None else next(iter(logs.values())).path.parent
    return TensorBoardMirror(Path(log_dir), logs, owner)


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
    term_state: dict[str, Any] | None = None,
) -> None:
    """Everything to continue exactly: written to a temporary file and renamed, so a kill never leaves half.

    Checkpoints are taken at episode ends, before the env's reset; ``env_rng`` is the env's generator state then,
    so a resumed run resets into the same next episode. ``pending`` is a session asked of people, not yet answered.
    ``term_state``: what the auxiliary terms keep across sessions (``TermState.state_dict()``: SURF's pool).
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
        "term_state": term_state,
    }
    tmp = run_dir / "checkpoint.pt.tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, run_dir / "checkpoint.pt")


def load_checkpoint(run_dir: Path, learner: Learner, term_state: Any = None) -> tuple[RunState, QuerySession | None]:
    """Restore ``learner`` (and ``term_state``, a ``TermState``, when given: ``None`` from a checkpoint written
    before it was saved) from the run directory's checkpoint; returns the run state and the pending session."""
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    held, capacity = len(ckpt["data"]["y"]), learner.data.capacity
    if held > capacity:
        raise ValueError(
            f"--resume: {run_dir} holds {held} labels, more than --feedback-budget allows ({capacity}): resume "
            f"with a budget of at least {held}"
        )
    at = int(ckpt["state"]["step"])
    if at > learner.buffer.capacity:
        raise ValueError(
            f"--resume: {run_dir} is at env step {at}, past --steps {learner.buffer.capacity}: resume with --steps "
            f"of at least {at}"
        )
    if term_state is not None:
        term_state.load_state_dict(ckpt.get("term_state"))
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
