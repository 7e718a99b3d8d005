"""A session's pairs rendered on all cores: one process per core, each with its own renderer and
``LP_NUM_THREADS=1``; the two clips of the first pair go out first, so a participant can start on it while the rest
render."""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import re
import threading
import weakref
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.envs import parse_env_id
from trainer.render.encode import clip_sha256, encode_mp4
from trainer.render.renderer import SegmentRenderer
from trainer.render.settings import RenderSettings, check_context, check_pair_lengths, check_states, clip_frame_count

_QUERY_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


@dataclass(frozen=True, eq=False)
class PairRequest:
    """One query: two segments of the same env and length. Clips go to ``<out_dir>/<query_id>_{0,1}.mp4``."""

    env_id: str
    context0: np.ndarray
    states0: np.ndarray
    context1: np.ndarray
    states1: np.ndarray
    query_id: str

    def __post_init__(self) -> None:
        parse_env_id(self.env_id)
        qid = str(self.query_id)
        if not _QUERY_ID.fullmatch(qid):
            raise ValueError(f"query_id must be 1-128 characters of [A-Za-z0-9._-]; got {self.query_id!r}")
        object.__setattr__(self, "query_id", qid)
        s0 = check_states(self.states0, env_id=self.env_id)
        s1 = check_states(self.states1, env_id=self.env_id)
        check_pair_lengths(s0.shape[0], s1.shape[0])
        if s0.shape[1] != s1.shape[1]:
            raise ValueError(f"the two segments of a pair have different state sizes: {s0.shape[1]}, {s1.shape[1]}")
        object.__setattr__(self, "states0", s0)
        object.__setattr__(self, "states1", s1)
        object.__setattr__(self, "context0", check_context(self.context0, env_id=self.env_id))
        object.__setattr__(self, "context1", check_context(self.context1, env_id=self.env_id))

    @property
    def steps(self) -> int:
        return int(self.states0.shape[0])

    @classmethod
    def of(cls, pair: PairRequest | Sequence[Any]) -> PairRequest:
        """A PairRequest from one, or from (env_id, context0, states0, context1, states1, query_id)."""
        if isinstance(pair, PairRequest):
            return pair
        if len(pair) != 6:
            raise ValueError(
                "a pair is (env_id, context0, states0, context1, states1, query_id); "
                f"got a sequence of {len(pair)} items"
            )
        return cls(*pair)


@dataclass(frozen=True)
class RenderedPair:
    """The two clips of a query, ready to upload."""

    query_id: str
    clip0: Path
    clip1: Path
    sha256_0: str
    sha256_1: str
    frames: int
    """Frames in each clip (the two are equal): steps plus the held last frame."""


@dataclass(frozen=True)
class _ClipDone:
    path: Path
    sha256: str
    frames: int


# Per-worker-process state, set by _worker_init.
_WORKER_RENDERER: SegmentRenderer | None = None
_WORKER_BARRIER: Any = None


def _die_with_parent() -> None:
    """Linux: end this render process when the process that started the pool dies (even by kill -9)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_init(
    settings: RenderSettings, warm_envs: tuple[str, ...], barrier: Any, lp_threads: int, nice: int = 0
) -> None:
    global _WORKER_RENDERER, _WORKER_BARRIER
    _die_with_parent()
    if nice:
        os.nice(nice)
    # Before the first GL context: llvmpipe reads its thread count when the EGL display starts.
    os.environ["LP_NUM_THREADS"] = str(lp_threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER_BARRIER = barrier
    _WORKER_RENDERER = SegmentRenderer(settings)
    for env_id in warm_envs:
        _WORKER_RENDERER.shapes(env_id)


def _worker_ready(warm_envs: tuple[str, ...]) -> dict[str, tuple[int, int]]:
    # One of these per worker: the barrier makes each land on a different process, so all have started.
    if _WORKER_BARRIER is not None:
        _WORKER_BARRIER.wait(timeout=600)
    assert _WORKER_RENDERER is not None
    return {env_id: _WORKER_RENDERER.shapes(env_id) for env_id in warm_envs}


def _worker_clip(env_id: str, context: np.ndarray, states: np.ndarray, path: str) -> _ClipDone:
    assert _WORKER_RENDERER is not None, "worker not initialised"
    frames = _WORKER_RENDERER.render_states(env_id, context, states)
    fps = _WORKER_RENDERER.settings.fps
    out = encode_mp4(frames, path, fps=fps)
    return _ClipDone(path=out, sha256=clip_sha256(out), frames=clip_frame_count(len(frames), fps))


def _cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


_LIVE_POOLS: weakref.WeakSet[RenderPool] = weakref.WeakSet()


@atexit.register
def _close_live_pools() -> None:
    for pool in list(_LIVE_POOLS):
        pool.close()


class RenderPool:
    """Worker processes (spawned, one per core by default) that render and encode a session's clips.

    Each worker holds its own :class:`SegmentRenderer` with ``LP_NUM_THREADS=1`` (cores / workers when fewer
    workers than cores): llvmpipe on one core each is faster in total than one process on all cores. The pool
    starts its workers in the constructor, building the envs in ``warm_envs`` there too, so the first session
    does not wait for start-up. A clip is the unit of work, submitted in order, so the two clips of the first
    pair render side by side first.

    ``nice`` lowers the workers' scheduling priority (``os.nice``): a trainer that keeps training while people
    label (the pipelined loop) then gets the cores whenever it wants them, and rendering takes what is left.

    Workers are spawned, so a script that makes a pool needs the ``if __name__ == "__main__":`` guard. Use as a
    context manager or call :meth:`close`.
    """

    def __init__(
        self,
        settings: RenderSettings | None = None,
        workers: int | None = None,
        *,
        warm_envs: Sequence[str] = (),
        nice: int = 0,
    ) -> None:
        self.settings = settings if settings is not None else RenderSettings()
        cores = _cores()
        n = workers if workers is not None else cores
        if n < 1:
            raise ValueError(f"workers must be >= 1; got {n}")
        warm = tuple(warm_envs)
        for env_id in warm:
            parse_env_id(env_id)
        self.workers = n
        ctx = mp.get_context("spawn")
        barrier = ctx.Barrier(n)
        self._executor = ProcessPoolExecutor(
            max_workers=n,
            mp_context=ctx,
            initializer=_worker_init,
            initargs=(self.settings, warm, barrier, max(1, cores // n), nice),
        )
        self._closed = False
        _LIVE_POOLS.add(self)
        ready = [self._executor.submit(_worker_ready, warm) for _ in range(n)]
        #: (state_dim, context size) per warmed env id, to check requests before they are sent.
        self.shapes: dict[str, tuple[int, int]] = {}
        try:
            for f in ready:
                self.shapes.update(f.result())
        except BaseException:
            self.close()
            raise

    def _check(self, pair: PairRequest) -> None:
        known = self.shapes.get(pair.env_id)
        if known is None:
            return  # the worker checks it
        state_dim, context_size = known
        for states in (pair.states0, pair.states1):
            check_states(states, env_id=pair.env_id, state_dim=state_dim)
        for context in (pair.context0, pair.context1):
            check_context(context, env_id=pair.env_id, size=context_size)

    def render_session(
        self, pairs: Sequence[PairRequest | Sequence[Any]], out_dir: str | Path
    ) -> list[Future[RenderedPair]]:
        """Submit a session's pairs, in order; returns one future per pair, in the same order.

        Every pair is checked before anything is submitted (ValueError). Clips are written to
        ``out_dir/<query_id>_{0,1}.mp4``. The first pair's clips are first in the queue, one per worker.
        """
        if self._closed:
            raise RuntimeError("this RenderPool is closed")
        requests = [PairRequest.of(p) for p in pairs]
        ids = [r.query_id for r in requests]
        if len(set(ids)) != len(ids):
            raise ValueError("query ids in a session must be distinct (they name the clip files)")
        for r in requests:
            self._check(r)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        futures: list[Future[RenderedPair]] = []
        for r in requests:
            f0 = self._executor.submit(_worker_clip, r.env_id, r.context0, r.states0, str(out / f"{r.query_id}_0.mp4"))
            f1 = self._executor.submit(_worker_clip, r.env_id, r.context1, r.states1, str(out / f"{r.query_id}_1.mp4"))
            futures.append(_join_pair(r.query_id, f0, f1))
        return futures

    def iter_session(self, pairs: Sequence[PairRequest | Sequence[Any]], out_dir: str | Path) -> Iterator[RenderedPair]:
        """Like :meth:`render_session`, but yields each pair, in order, as soon as it is ready."""
        for f in self.render_session(pairs, out_dir):
            yield f.result()

    def close(self) -> None:
        """Cancel what has not started, wait for what has, stop the workers (freeing their GL contexts)."""
        if self._closed:
            return
        self._closed = True
        self._executor.shutdown(wait=True, cancel_futures=True)
        _LIVE_POOLS.discard(self)

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _join_pair(query_id: str, f0: Future[_ClipDone], f1: Future[_ClipDone]) -> Future[RenderedPair]:
    """A future that is done when both clip futures are (failed as soon as either fails)."""
    joined: Future[RenderedPair] = Future()
    joined.set_running_or_notify_cancel()
    lock = threading.Lock()

    def on_done(_: Future[_ClipDone]) -> None:
        with lock:
            if joined.done():
                return
            for f in (f0, f1):
                if f.done():
                    if f.cancelled():
                        joined.set_exception(RuntimeError(f"rendering of pair {query_id} was cancelled"))
                        return
                    exc = f.exception()
                    if exc is not None:
                        joined.set_exception(exc)
                        return
            if not (f0.done() and f1.done()):
                return
            c0, c1 = f0.result(), f1.result()
            if c0.frames != c1.frames:
                joined.set_exception(RuntimeError(f"pair {query_id}: clips of {c0.frames} and {c1.frames} frames"))
                return
            joined.set_result(
                RenderedPair(
                    query_id=query_id,
                    clip0=c0.path,
                    clip1=c1.path,
                    sha256_0=c0.sha256,
                    sha256_1=c1.sha256,
                    frames=c0.frames,
                )
            )

    f0.add_done_callback(on_done)
    f1.add_done_callback(on_done)
    return joined
