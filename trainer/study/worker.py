"""``prefstudy worker``: claims runs from the study server and drives pebble.py with the remote teacher.

A worker holds a run under a lease that a background thread renews with heartbeats carrying the run's progress.
If the worker dies, the lease expires and another worker (sharing ``--data-dir``) claims the run and resumes from its
checkpoint; a session that was already asked is waited for again, never asked twice.
"""

from __future__ import annotations

import dataclasses
import io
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

import httpx
import numpy as np

from trainer.config import TrainConfig, resolve
from trainer.pebble import train
from trainer.queries import QuerySession
from trainer.rundir import write_json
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
    """Render processes (0 = one per core). They run at a lower priority (nice 10), so the pipelined trainer keeps
    training at full speed while a session's clips render."""
    device: str = "auto"
    """Where the trainer's networks live: auto (cuda when available), cpu or cuda; a study's own device option is
    used when this is auto."""
    tensorboard: str | None = None
    """Also write each run's metrics and feedback rows as TensorBoard event files into DIR/run-<id> (the run
    directory's CSVs stay the source of truth)."""


class RemoteTeacher:
    """Asks people: renders a session's clips, uploads them pair by pair (the first pair first), then collects the
    labels by long-polling. Labels follow the trainer's convention: y = P(right clip preferred); 'can't tell' and
    unanswered pairs count as skipped."""

    def __init__(self, run: RunClient, pool: Any, clip_dir: Path, lease_s: float, env_id: str) -> None:
        self.run, self.pool, self.clip_dir, self.lease_s, self.env_id = run, pool, clip_dir, lease_s, env_id
        self.participant_finished = False
        self._cancelled = threading.Event()
        self.margin: float | None = None

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        """People need no margin, but the study keeps it with each session (B-Pref's: the mean return of the last
        training episodes scaled to a segment), so a teacher fitted to them has the trainer's scale of its skip and
        equal thresholds."""
        margin = mean_episode_return * segment_length / max(episode_length, 1)
        self.margin = float(margin) if math.isfinite(margin) else None

    def submit(self, session: QuerySession) -> None:
        """Render and upload the session's pairs, the first first, and the recent-behaviour clips for its end page
        just before the last pair: the session cannot be fully labelled before its last pair exists, so the end
        page (and a simulated participant's stop rule) always finds the behaviour clips there."""
        from trainer.render.pool import PairRequest

        env_id, m = self.env_id, len(session.states)
        made = self.run.create_session(
            session.index, session.step, m, render=self.render_settings(), margin=self.margin
        )
        on_server = int(made.get("pairs", 0))
        if on_server > 0:
            session.first_pair_up.set()
        if on_server >= m:
            return  # a resumed session whose pairs were all uploaded before the worker stopped
        ids = session.segment_ids()
        r0 = session.pairs.seg0.true_reward.sum(1)
        r1 = session.pairs.seg1.true_reward.sum(1)

        def pair(pos: int, clip0: str, clip1: str) -> dict[str, Any]:
            return {
                "position": pos,
                "segment0": ids[pos][0],
                "segment1": ids[pos][1],
                "clip0": clip0,
                "clip1": clip1,
                "true_return0": float(r0[pos]),
                "true_return1": float(r1[pos]),
            }

        # pairs go up with their segments' arrays (a pair a participant can label has them on the server: a release
        # needs them), as many at a time as are ready: one request and one write transaction on the server each
        ready: list[tuple[dict[str, Any], bytes | None]] = []

        def add(pos: int, clip0: str, clip1: str) -> None:
            ready.append((pair(pos, clip0, clip1), segment_arrays(session, pos)))

        def flush() -> None:
            if ready:
                self.run.add_pairs(session.index, ready)
                ready.clear()
                session.first_pair_up.set()

        if self.pool is None:  # an oracle-only study: nothing is rendered (only the oracle labeller answers)
            sha = self.placeholder_clip()
            for position in range(on_server, m):
                if position == m - 1 and len(session.behaviour_states) >= 2:
                    flush()  # the pairs before it first
                    success = [float(x) for x in session.behaviour_success[-2:]]
                    self.run.add_behaviour(session.index, [sha, sha], success)
                add(position, sha, sha)
                if position == on_server:
                    flush()  # the first pair at once: the participant starts with it
            flush()
            return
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
        # pairs go up in position order, so a resumed session needs only those from ``on_server`` on
        todo = [i for i, pos in enumerate(slots) if pos is None or pos >= on_server]
        reqs, slots = [reqs[i] for i in todo], [slots[i] for i in todo]
        futures = self.pool.render_session(reqs, self.clip_dir)
        first = True  # the first pair of this call goes up alone and at once: the participant waits for it
        for k, (pos, future) in enumerate(zip(slots, futures, strict=True)):
            try:
                rendered = future.result()
            except Exception:
                try:
                    flush()  # what was rendered before goes up
                except Exception:  # the render error is the one to report; the pairs go up when it resumes
                    log.exception("session %d: the rendered pairs could not be uploaded", session.index)
                raise
            self.run.put_clip(rendered.clip0, rendered.sha256_0)
            self.run.put_clip(rendered.clip1, rendered.sha256_1)
            if pos is None:
                flush()  # the pairs before it first
                success = [float(x) for x in session.behaviour_success[-2:]]
                self.run.add_behaviour(session.index, [rendered.sha256_0, rendered.sha256_1], success)
                continue
            add(pos, rendered.sha256_0, rendered.sha256_1)
            if first or k + 1 == len(futures) or not futures[k + 1].done():
                flush()  # the first pair, or nothing more is ready: what is goes up now, no pair waits for a render
            first = False
        flush()

    def render_settings(self) -> dict[str, Any] | None:
        """How this worker renders the session's clips (the server keeps them with the session; a release names
        them); None for an oracle-only study's placeholder clip."""
        if self.pool is None:
            return None
        from trainer.render.settings import DEFAULT_CAMERAS, HOLD_LAST_S

        settings = dataclasses.asdict(self.pool.settings)
        if settings["camera"] is None:
            settings["camera"] = f"default: {DEFAULT_CAMERAS.get(self.env_id)!r}"
        return {**settings, "hold_last_s": HOLD_LAST_S, "codec": "h264 yuv420p (mp4)", "env_id": self.env_id}

    def placeholder_clip(self) -> str:
        """An oracle-only study's one clip: a single black 16 x 16 frame, encoded once and stored once by its hash
        (the server's pairs always name clips); uploaded again for every session (idempotent)."""
        from trainer.render.encode import clip_sha256, encode_mp4

        path = self.clip_dir / "placeholder.mp4"
        if not path.exists():
            self.clip_dir.mkdir(parents=True, exist_ok=True)
            encode_mp4(np.zeros((1, 16, 16, 3), np.uint8), path, fps=25, hold_last_s=0.0)
        sha = clip_sha256(path)
        self.run.put_clip(path, sha)
        return sha

    def collect(self, session: QuerySession) -> TeacherAnswer:
        m = len(session.states)
        while True:
            got = self.run.session_labels(session.index, wait_s=min(20.0, self.lease_s / 2))
            if got["complete"]:
                break
            if self._cancelled.is_set():
                raise RunEnded(f"run {self.run.run_id} ended while session {session.index} was open")
        labels = np.full(m, np.nan, np.float32)
        ids = session.segment_ids()
        for lab in got["labels"]:
            pos = lab["position"]
            shown = (lab.get("segment0"), lab.get("segment1"))
            if not 0 <= pos < m or shown != ids[pos]:
                raise WrongPairs(
                    f"run {self.run.run_id} session {session.index}: the label at position {pos} is for segments "
                    f"{shown}, but this session asked {ids[pos] if 0 <= pos < m else 'nothing there'}"
                )
            if lab["y"] is not None:
                labels[lab["position"]] = lab["y"]
        self.participant_finished = bool(got["participant_finished"])
        return TeacherAnswer(labels=labels, answered=~np.isnan(labels))

    def trained(
        self, session: QuerySession, *, loop: str, asked_step: int, answered_step: int, trained_step: int
    ) -> None:
        self.run.session_trained(
            session.index, loop=loop, asked_step=asked_step, answered_step=answered_step, trained_step=trained_step
        )

    def cancel(self) -> None:
        """Stop waiting for labels (the run ended); a pending ``collect`` raises :class:`RunEnded`."""
        self._cancelled.set()


def segment_arrays(session: QuerySession, pos: int) -> bytes:
    """The arrays of pair ``pos``'s two segments as the server takes them: an ``np.savez_compressed`` archive of
    ``obs0 act0 reward0 obs1 act1 reward1`` (float32; observations and actions [T, dim], per-step true rewards
    [T])."""
    s0, s1 = session.pairs.seg0, session.pairs.seg1
    arrays = {
        "obs0": s0.obs[pos],
        "act0": s0.act[pos],
        "reward0": s0.true_reward[pos],
        "obs1": s1.obs[pos],
        "act1": s1.act[pos],
        "reward1": s1.true_reward[pos],
    }
    buf = io.BytesIO()
    members: dict[str, Any] = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()}
    np.savez_compressed(buf, **members)
    return buf.getvalue()


class RunEnded(Exception):
    """The run ended while a session was still open."""


class WrongPairs(RuntimeError):
    """The server's labels are for other segments than the session asked (never trained on)."""


class Heartbeat(threading.Thread):
    """Renews the lease every lease/3 seconds with the latest progress; sets ``stop`` when the server says so, and
    ``lost`` when the server gives the run to another worker or when no heartbeat has succeeded for a whole lease
    (the server may have handed the run on by then: training must stop before another worker resumes it)."""

    def __init__(self, run: RunClient, lease_s: float) -> None:
        super().__init__(daemon=True, name=f"heartbeat-{run.run_id}")
        self.client, self.lease_s, self.period = run, lease_s, max(lease_s / 3.0, 0.2)
        self.progress: dict[str, Any] = {"phase": "starting"}
        self.stop = threading.Event()
        self.lost = threading.Event()
        self._done = threading.Event()
        self.last_ok = time.monotonic()
        self.on_lost: list[Any] = []

    def beat(self) -> None:
        try:
            got = self.client.heartbeat({k: v for k, v in self.progress.items() if v is not None})
            self.last_ok = time.monotonic()
            if got.get("stop"):
                self.stop.set()
        except RunLost:
            self._lose("the server gave the run to another worker")
        except Exception as e:  # the server is away (any error: HTTP, transport, timeout): the lease may lapse
            log.warning("heartbeat failed: %s", e)
        if not self.lost.is_set() and time.monotonic() - self.last_ok > self.lease_s:
            self._lose(f"no heartbeat succeeded for {self.lease_s:.0f} s (the lease)")

    def _lose(self, why: str) -> None:
        log.warning("run %s: stopping: %s", self.client.run_id, why)
        self.lost.set()
        self.stop.set()
        for fn in self.on_lost:
            fn()

    def run(self) -> None:
        while not self._done.wait(self.period):
            self.beat()

    def close(self) -> None:
        self._done.set()


class ClaimTag:
    """The claim a run directory belongs to (``claim.json``: the worker and a hash of its run token), written when a
    worker starts on it and checked about once a second while it trains: a second line of defence where the
    directory lock cannot hold (a file system without working ``flock``)."""

    def __init__(self, run_dir: Path, claim: dict[str, Any]) -> None:
        import hashlib

        self.path = run_dir / "claim.json"
        self.tag = {"run_id": claim["run_id"], "token_sha256": hashlib.sha256(claim["token"].encode()).hexdigest()}
        write_json(self.path, self.tag)

    def still_ours(self) -> bool:
        try:
            return json.loads(self.path.read_text()) == self.tag
        except (OSError, ValueError):
            return False


class RunDirLock:
    """An exclusive lock on a run directory (``flock`` on ``.lock``), held while a worker trains the run, so two
    workers sharing ``--data-dir`` never train one run at once. A worker that claims a run whose previous worker is
    still alive waits for it to stop (it does within a lease of its last heartbeat)."""

    def __init__(self, run_dir: Path) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / ".lock"
        self._f = self.path.open("a+")

    def acquire(self, timeout_s: float) -> bool:
        import fcntl

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.2)

    def release(self) -> None:
        self._f.close()  # closing the file releases the lock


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


WORKER_OPTIONS = {"clips"}
"""Study options for the worker rather than the trainer: ``clips = false`` (an oracle-only study: no rendering;
every pair shows one placeholder clip, so only simulated participants, who read true returns, can answer)."""


RENDER_NICE = 10
"""How much lower the render processes' priority is than the trainer's."""


def trainer_threads(loop: str, clips: bool) -> int:
    """torch threads for a run (unless its study sets them): all cores, except that a pipelined run that renders
    leaves one core to the render processes (torch's threads spin while they wait, so sharing a core with a renderer
    slows both)."""
    return max(1, cores() - 1) if loop == "pipelined" and clips else 0


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def train_claimed_run(client: TrainerClient, claim: dict[str, Any], cfg: WorkerConfig, pool: Any) -> str:
    """Train one claimed run to its end; returns how it ended."""
    run = client.run(claim["run_id"], claim["token"])
    run_dir = Path(cfg.data_dir) / "runs" / f"run-{claim['run_id']}"
    config = dict(claim["config"])
    clips = bool(config.pop("clips", True))
    opts = {k: v for k, v in config.items() if k in TRAIN_FIELDS}
    unknown = sorted(set(config) - TRAIN_FIELDS - WORKER_OPTIONS)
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
                    "device": cfg.device if cfg.device != "auto" else opts.get("device", "auto"),
                    "tensorboard": str(Path(cfg.tensorboard) / f"run-{claim['run_id']}") if cfg.tensorboard else None,
                    "threads": opts.get("threads", trainer_threads(opts.get("loop", "synchronous"), clips)),
                }
            )
        )
    except (TypeError, ValueError) as e:
        run.finish(f"bad config: {e}"[:32], failed=True)
        return "failed"
    lease_s = float(claim["lease_seconds"])
    lock = RunDirLock(run_dir)
    if not lock.acquire(timeout_s=2 * lease_s):
        log.warning("run %s: its directory is still locked by another worker; leaving it", claim["run_id"])
        lock.release()
        return "lost"
    try:
        # resume only after the lock: the previous worker may have written its last checkpoint meanwhile
        tcfg = dataclasses.replace(tcfg, resume=(run_dir / "checkpoint.pt").exists())
        return _train_locked(run, claim, tcfg, run_dir, lease_s, pool, clips)
    finally:
        lock.release()


def _train_locked(
    run: RunClient, claim: dict[str, Any], tcfg: TrainConfig, run_dir: Path, lease_s: float, pool: Any, clips: bool
) -> str:
    teacher = RemoteTeacher(run, pool if clips else None, run_dir / "clips", lease_s, tcfg.env)
    hb = Heartbeat(run, lease_s)
    hb.on_lost.append(teacher.cancel)
    hb.beat()
    hb.start()
    metrics_seen = 0
    tag = ClaimTag(run_dir, claim)

    def on_progress(info: dict[str, Any]) -> None:
        nonlocal metrics_seen
        hb.progress = info
        try:
            metrics_seen = post_new_metrics(run, run_dir, metrics_seen)
        except RunLost:
            hb.lost.set()
            hb.stop.set()
        if not tag.still_ours():  # another worker has taken the run directory over (a lock that did not hold)
            log.warning("run %s: its directory now belongs to another claim; stopping", claim["run_id"])
            hb.lost.set()
            hb.stop.set()

    def stop() -> bool:
        return hb.stop.is_set() or teacher.participant_finished

    log.info("run %s: %s %s (resume=%s) in %s", claim["run_id"], tcfg.algo, tcfg.env, tcfg.resume, run_dir)
    try:
        train(tcfg, teacher=teacher, on_progress=on_progress, stop=stop)
    except RunLost:
        hb.lost.set()
    except (RunEnded, ApiError, httpx.TransportError) as e:
        if not hb.lost.is_set() and not hb.stop.is_set():
            raise
        log.warning("run %s: training stopped: %s", claim["run_id"], e)
    finally:
        hb.close()
        teacher.cancel()
    if hb.lost.is_set():
        log.warning("run %s: lost (another worker may resume it from its checkpoint)", claim["run_id"])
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
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with SIGINT ignored (a background job)
    token = cfg.worker_token or os.environ.get("PREFSTUDY_WORKER_TOKEN", "dev-worker-token")
    worker_id = cfg.worker_id or f"{socket.gethostname()}-{os.getpid()}"
    client = TrainerClient(cfg.server, token)
    settings = RenderSettings(width=cfg.render_width, height=cfg.render_height)
    if cfg.render_fps:
        settings = dataclasses.replace(settings, fps=cfg.render_fps)
    pool = RenderPool(settings, workers=cfg.render_workers or None, nice=RENDER_NICE)
    idle_since = time.monotonic()
    try:
        while True:
            claim = client.claim(worker_id)
            if claim is None:
                if cfg.max_idle_s and time.monotonic() - idle_since > cfg.max_idle_s:
                    return 0
                time.sleep(cfg.poll_s)
                continue
            how = train_claimed_run(client, claim, cfg, pool)
            log.info("run %s ended: %s", claim["run_id"], how)
            idle_since = time.monotonic()
            if cfg.once:
                return 0
    finally:
        pool.close()
        client.close()
