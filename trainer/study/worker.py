"""``prefstudy worker``: claims runs from the study server and drives pebble.py with the remote teacher.

A worker holds a run under a lease that a background thread renews with heartbeats carrying the run's progress.
If the worker dies, the lease expires and another worker (sharing ``--data-dir``) claims the run and resumes from its
checkpoint; a session that was already asked is waited for again, never asked twice.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.config import TrainConfig, resolve
from trainer.pebble import train
from trainer.queries import QuerySession
from trainer.study.client import ApiError, RunClient, RunLost, TrainerClient
from trainer.teachers import TeacherAnswer

log = logging.getLogger("prefstudy.worker")


@dataclass
class WorkerConfig:
    """``prefstudy worker``: claim runs from a study server and train them with people's labels."""

    server: str = "http://127.0.0.1:8000"
    """Base URL of the study server."""
    worker_token: str = ""
    """Worker token (default: $PREFSTUDY_WORKER_TOKEN, else the development token)."""
    worker_id: str = ""
    """Name of this worker in the server's records (default: host-pid)."""
    data_dir: str = "prefstudy-worker"
    """Run directories (checkpoints) live here; workers that may take over each other's runs share it."""
    poll_s: float = 2.0
    """Seconds between claim attempts when no run is waiting."""
    once: bool = False
    """Exit after one run (tests, batch jobs)."""
    max_idle_s: float = 0.0
    """Exit after this many seconds without a run (0 = never)."""
    render_width: int = 224
    """Clip width in pixels."""
    render_height: int = 224
    """Clip height in pixels."""
    render_fps: int = 0
    """Clip frame rate (0 = the renderer's default)."""
    render_workers: int = 0
    """Render processes (0 = one per core)."""


class RemoteTeacher:
    """Asks people: renders a session's clips, uploads them pair by pair (the first pair first), then collects the
    labels by long-polling. Labels follow the trainer's convention: y = P(right clip preferred); 'can't tell' and
    unanswered pairs count as skipped."""

    def __init__(self, run: RunClient, pool: Any, clip_dir: Path, lease_s: float, env_id: str) -> None:
        self.run, self.pool, self.clip_dir, self.lease_s, self.env_id = run, pool, clip_dir, lease_s, env_id
        self.participant_finished = False

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        return None  # people need no margin

    def submit(self, session: QuerySession) -> None:
        """Render and upload the session's pairs, the first first, and the recent-behaviour clips for its end page
        just before the last pair: the session cannot be fully labelled before its last pair exists, so the end
        page (and a simulated participant's stop rule) always finds the behaviour clips there."""
        from trainer.render.pool import PairRequest

        env_id, m = self.env_id, len(session.states)
        self.run.create_session(session.index, session.step, m)
        ids = session.segment_ids()
        r0 = session.pairs.seg0.true_reward.sum(1)
        r1 = session.pairs.seg1.true_reward.sum(1)
        reqs = [
            PairRequest(
                env_id,
                session.contexts[i, 0],
                session.states[i, 0],
                session.contexts[i, 1],
                session.states[i, 1],
                f"s{session.index}-q{i}",
            )
            for i in range(m)
        ]
        slots: list[int | None] = list(range(m))  # the pair position each request fills; None: the behaviour
        # the agent's recent behaviour for the end-of-session page: the last steps of the latest episodes
        if len(session.behaviour_states) >= 2:
            slots.insert(m - 1, None)
            reqs.insert(
                m - 1,
                PairRequest(
                    env_id,
                    session.behaviour_contexts[-2],
                    session.behaviour_states[-2],
                    session.behaviour_contexts[-1],
                    session.behaviour_states[-1],
                    f"s{session.index}-b",
                ),
            )
        for pos, rendered in zip(slots, self.pool.iter_session(reqs, self.clip_dir), strict=True):
            self.run.put_clip(rendered.clip0, rendered.sha256_0)
            self.run.put_clip(rendered.clip1, rendered.sha256_1)
            if pos is None:
                success = [float(x) for x in session.behaviour_success[-2:]]
                self.run.add_behaviour(session.index, [rendered.sha256_0, rendered.sha256_1], success)
                continue
            self.run.add_pair(
                session.index,
                {
                    "position": pos,
                    "segment0": ids[pos][0],
                    "segment1": ids[pos][1],
                    "clip0": rendered.sha256_0,
                    "clip1": rendered.sha256_1,
                    "true_return0": float(r0[pos]),
                    "true_return1": float(r1[pos]),
                },
            )

    def collect(self, session: QuerySession) -> TeacherAnswer:
        m = len(session.states)
        while True:
            got = self.run.session_labels(session.index, wait_s=min(20.0, self.lease_s / 2))
            if got["complete"]:
                break
        labels = np.full(m, np.nan, np.float32)
        for lab in got["labels"]:
            if lab["y"] is not None:
                labels[lab["position"]] = lab["y"]
        self.participant_finished = bool(got["participant_finished"])
        return TeacherAnswer(labels=labels, answered=~np.isnan(labels))


class Heartbeat(threading.Thread):
    """Renews the lease every lease/3 seconds with the latest progress; sets ``stop`` when the server says so."""

    def __init__(self, run: RunClient, lease_s: float) -> None:
        super().__init__(daemon=True, name=f"heartbeat-{run.run_id}")
        self.client, self.period = run, max(lease_s / 3.0, 0.2)
        self.progress: dict[str, Any] = {"phase": "starting"}
        self.stop = threading.Event()
        self.lost = threading.Event()
        self._done = threading.Event()

    def beat(self) -> None:
        try:
            got = self.client.heartbeat({k: v for k, v in self.progress.items() if v is not None})
            if got.get("stop"):
                self.stop.set()
        except RunLost:
            self.lost.set()
            self.stop.set()
        except (ApiError, OSError) as e:  # the server is away: keep training, the lease may lapse
            log.warning("heartbeat failed: %s", e)

    def run(self) -> None:
        while not self._done.wait(self.period):
            self.beat()

    def close(self) -> None:
        self._done.set()


TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def end_reason(ended_by_participant: bool, tcfg: TrainConfig, feedback_used: int) -> str:
    """Why a run ended, as the server records it: "participant ended" (the participant, or an admin, ended it);
    "budget" (the feedback budget was spent); "steps" (the step limit came first, budget left). A study's counts
    need the last two told apart: a count that ran out of steps is a lower bound."""
    if ended_by_participant:
        return "participant ended"
    if tcfg.algo != "sac" and tcfg.feedback_budget is not None and feedback_used >= tcfg.feedback_budget:
        return "budget"
    return "steps"


def run_one(client: TrainerClient, claim: dict[str, Any], cfg: WorkerConfig, pool: Any) -> str:
    """Train one claimed run to its end; returns how it ended."""
    run = client.run(claim["run_id"], claim["token"])
    run_dir = Path(cfg.data_dir) / "runs" / f"run-{claim['run_id']}"
    opts = {k: v for k, v in claim["config"].items() if k in TRAIN_FIELDS}
    unknown = sorted(set(claim["config"]) - TRAIN_FIELDS)
    try:
        if unknown:
            raise ValueError(f"unknown trainer options {unknown}")
        tcfg = resolve(
            TrainConfig(
                **{
                    **opts,
                    "out": str(run_dir),
                    "resume": (run_dir / "checkpoint.pt").exists(),
                    "stop_at_budget": True,
                    "progress": False,
                }
            )
        )
    except (TypeError, ValueError) as e:
        run.finish(f"bad config: {e}"[:32], failed=True)
        return "failed"
    teacher = RemoteTeacher(run, pool, run_dir / "clips", claim["lease_seconds"], tcfg.env)
    hb = Heartbeat(run, claim["lease_seconds"])
    hb.beat()
    hb.start()
    metrics_seen = 0

    def on_progress(info: dict[str, Any]) -> None:
        nonlocal metrics_seen
        hb.progress = info
        metrics_seen = post_new_metrics(run, run_dir, metrics_seen)

    def stop() -> bool:
        return hb.stop.is_set() or teacher.participant_finished

    log.info("run %s: %s %s (resume=%s) in %s", claim["run_id"], tcfg.algo, tcfg.env, tcfg.resume, run_dir)
    try:
        train(tcfg, teacher=teacher, on_progress=on_progress, stop=stop)
    except RunLost:
        hb.lost.set()
    finally:
        hb.close()
    if hb.lost.is_set():
        log.warning("run %s: lost to another worker", claim["run_id"])
        return "lost"
    post_new_metrics(run, run_dir, metrics_seen)
    summary = json.loads((run_dir / "summary.json").read_text())
    reason = end_reason(teacher.participant_finished or hb.stop.is_set(), tcfg, summary["feedback_used"])
    run.finish(reason, step=summary["step"], feedback_used=summary["feedback_used"])
    return reason


def post_new_metrics(run: RunClient, run_dir: Path, seen: int) -> int:
    from trainer.rundir import read_csv

    rows = read_csv(run_dir / "metrics.csv")
    for row in rows[seen:]:
        sr = float(row["success_rate"])
        run.post_metric(
            int(row["step"]),
            int(row["feedback_used"]),
            sr if math.isfinite(sr) else 0.0,
            {k: v for k, v in row.items() if k not in ("step", "feedback_used", "success_rate")},
        )
    return len(rows)


def run_worker(cfg: WorkerConfig) -> int:
    """Claim and train runs until stopped (or one run with ``once``)."""
    from trainer.render.pool import RenderPool
    from trainer.render.settings import RenderSettings

    # SIGTERM (docker stop, a supervisor) unwinds like Ctrl-C: the render pool and its processes are closed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    token = cfg.worker_token or os.environ.get("PREFSTUDY_WORKER_TOKEN", "dev-worker-token")
    worker_id = cfg.worker_id or f"{socket.gethostname()}-{os.getpid()}"
    client = TrainerClient(cfg.server, token)
    settings = RenderSettings(width=cfg.render_width, height=cfg.render_height)
    if cfg.render_fps:
        settings = dataclasses.replace(settings, fps=cfg.render_fps)
    pool = RenderPool(settings, workers=cfg.render_workers or None)
    idle_since = time.monotonic()
    try:
        while True:
            claim = client.claim(worker_id)
            if claim is None:
                if cfg.max_idle_s and time.monotonic() - idle_since > cfg.max_idle_s:
                    return 0
                time.sleep(cfg.poll_s)
                continue
            how = run_one(client, claim, cfg, pool)
            log.info("run %s ended: %s", claim["run_id"], how)
            idle_since = time.monotonic()
            if cfg.once:
                return 0
    finally:
        pool.close()
        client.close()
