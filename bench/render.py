"""Clip rendering: prefstudy's renderer against the naive way, frames/s and time until a session is ready.

Ours: stored physics states rendered after the fact by ``trainer.render`` (one reused ``mujoco.Renderer``,
shadows/reflections/skybox off), a session's clips on all cores through ``RenderPool`` (warm, as a trainer
worker keeps it), the first pair's two clips first.

Naive: what a first implementation does: the env built with ``render_mode='rgb_array'`` and ``env.render()``
called at every step of the rollout, MuJoCo's default look (shadows, reflections, skybox on), clips written
one after another with ``imageio``'s defaults. For Meta-World that is
``gym.make('Meta-World/MT1', env_name=..., render_mode='rgb_array', width=W, height=H)``; for DMC
``physics.render(H, W)`` of dm_control's own quadruped. The naive side is only charged for the segment steps
(a real rollout would render every step of every episode), so its session time is a lower bound.

Session: ``--pairs`` pairs of ``--steps``-step segments (10 pairs of 50 steps: 1,000 frames). Prints frames/s of
each, seconds until the first pair and the whole session are ready, and the ratios.

    python bench/render.py [--env metaworld/door-open] [--pairs 10] [--steps 50] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from trainer.envs import ENV_IDS, make_env, parse_env_id
from trainer.render.pool import PairRequest, RenderedPair, RenderPool
from trainer.render.renderer import SegmentRenderer
from trainer.render.settings import RenderSettings


def make_segments(env_id: str, n: int, steps: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` random-policy segments (context, states), a new episode every 4 segments (not timed)."""
    env = make_env(env_id, seed=seed)
    rng = np.random.default_rng(seed)
    segments = []
    for k in range(n):
        if k % 4 == 0:
            env.reset()
        context = env.episode_context()
        states = np.empty((steps, env.state_dim))
        for t in range(steps):
            states[t] = env.physics_state()
            _, _, _, truncated, _ = env.step(rng.uniform(-1.0, 1.0, size=env.act_dim).astype(np.float32))
            if truncated:
                env.reset()
        segments.append((context, states))
    env.close()
    return segments


# ----------------------------------------------------------------------------------------------------------
# Ours
# ----------------------------------------------------------------------------------------------------------


def ours_fps(env_id: str, segments: list[tuple[np.ndarray, np.ndarray]], settings: RenderSettings) -> float:
    """Frames/s of one in-process SegmentRenderer (llvmpipe on all cores), warm."""
    with SegmentRenderer(settings) as renderer:
        renderer.render_states(env_id, segments[0][0], segments[0][1][:5])
        t0 = time.perf_counter()
        frames = sum(len(renderer.render_states(env_id, c, s)) for c, s in segments)
        return frames / (time.perf_counter() - t0)


def _stamp(done_at: dict[int, float], i: int) -> Callable[[Future[RenderedPair]], None]:
    """A done-callback that records when future ``i`` finished."""

    def callback(_: Future[RenderedPair]) -> None:
        done_at.setdefault(i, time.perf_counter())

    return callback


def ours_session(
    env_id: str, segments: list[tuple[np.ndarray, np.ndarray]], settings: RenderSettings, workers: int, out: Path
) -> tuple[float, float, float]:
    """(pool start s, first pair ready s, session ready s) with a warm RenderPool."""
    t0 = time.perf_counter()
    with RenderPool(settings, workers=workers, warm_envs=[env_id]) as pool:
        start_s = time.perf_counter() - t0
        pairs = [
            PairRequest(env_id, *segments[2 * i], *segments[2 * i + 1], query_id=f"q{i}")
            for i in range(len(segments) // 2)
        ]
        done_at: dict[int, float] = {}
        t0 = time.perf_counter()
        futures = pool.render_session(pairs, out)
        for i, f in enumerate(futures):
            f.add_done_callback(_stamp(done_at, i))
        for f in futures:
            f.result()
    return start_s, done_at[0] - t0, max(done_at.values()) - t0


# ----------------------------------------------------------------------------------------------------------
# Naive
# ----------------------------------------------------------------------------------------------------------


class NaiveEnv:
    """The env as a first implementation renders it: render() after every step, default look."""

    def __init__(self, env_id: str, width: int, height: int, seed: int) -> None:
        spec = parse_env_id(env_id)
        self.family = spec.family
        self.rng = np.random.default_rng(seed)
        self.env: Any
        if spec.family == "metaworld":
            import gymnasium as gym
            import metaworld  # noqa: F401  (registers the Meta-World envs)

            self.env = gym.make(
                "Meta-World/MT1",
                env_name=f"{spec.task}-v3",
                seed=seed,
                render_mode="rgb_array",
                width=width,
                height=height,
            )
            self.act_dim = int(np.prod(self.env.action_space.shape or (1,)))
        else:
            from dm_control import suite

            self.env = suite.load("quadruped", "walk", task_kwargs={"random": seed})
            self.act_dim = int(self.env.action_spec().shape[0])
        self.size = (height, width)
        self.steps = 0

    def reset(self) -> None:
        self.env.reset()
        self.steps = 0

    def step_and_render(self) -> np.ndarray:
        a = self.rng.uniform(-1.0, 1.0, size=self.act_dim)
        if self.steps >= 499:  # Meta-World truncates at 500; DMC's episodes are 1,000 steps
            self.reset()
        self.steps += 1
        if self.family == "metaworld":
            self.env.step(a.astype(np.float32))
            return np.asarray(self.env.render())
        self.env.step(a)
        return self.env.physics.render(*self.size, camera_id=0)

    def close(self) -> None:
        self.env.close()


def naive_clip(env: NaiveEnv, steps: int, path: Path, fps: int) -> float:
    """Roll out ``steps`` steps rendering each, write the clip; returns the seconds spent rendering."""
    import imageio.v3 as iio

    frames, render_s = [], 0.0
    for _ in range(steps):
        t = time.perf_counter()
        frames.append(env.step_and_render())
        render_s += time.perf_counter() - t
    iio.imwrite(path, np.stack(frames), fps=fps)
    return render_s


def naive_session(
    env_id: str, pairs: int, steps: int, settings: RenderSettings, out: Path
) -> tuple[float, float, float]:
    """(frames/s while rendering, first pair ready s, session ready s), one process, one clip after another."""
    env = NaiveEnv(env_id, settings.width, settings.height, seed=0)
    env.reset()
    env.step_and_render()  # the renderer's GL context is made on the first render(): not charged
    render_s = 0.0
    t0 = time.perf_counter()
    first = 0.0
    for i in range(pairs):
        for j in range(2):
            render_s += naive_clip(env, steps, out / f"naive{i}_{j}.mp4", settings.fps)
        if i == 0:
            first = time.perf_counter() - t0
    total = time.perf_counter() - t0
    env.close()
    return 2 * pairs * steps / render_s, first, total


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--env", default="metaworld/door-open", choices=ENV_IDS)
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--height", type=int, default=224)
    args = parser.parse_args(argv)
    settings = RenderSettings(width=args.width, height=args.height)
    segments = make_segments(args.env, 2 * args.pairs, args.steps, seed=1)
    frames = 2 * args.pairs * args.steps
    print(
        f"{args.env}, {args.width}x{args.height}, session of {args.pairs} pairs x {args.steps} steps "
        f"({frames} frames), {os.cpu_count()} cores, workers={args.workers}"
    )

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        fps_one = ours_fps(args.env, segments[:4], settings)
        start_s, first_s, total_s = ours_session(args.env, segments, settings, args.workers, out)
        naive_fps, naive_first, naive_total = naive_session(args.env, args.pairs, args.steps, settings, out)

    pool_fps = frames / total_s
    rows = [
        ("frames/s, one process", f"{fps_one:8.1f}", f"{naive_fps:8.1f}", f"{fps_one / naive_fps:6.1f}x"),
        (
            f"frames/s, session ({args.workers} workers)",
            f"{pool_fps:8.1f}",
            f"{naive_fps:8.1f}",
            f"{pool_fps / naive_fps:6.1f}x",
        ),
        ("first pair ready, s", f"{first_s:8.2f}", f"{naive_first:8.2f}", f"{naive_first / first_s:6.1f}x"),
        ("session ready, s", f"{total_s:8.2f}", f"{naive_total:8.2f}", f"{naive_total / total_s:6.1f}x"),
    ]
    print(f"{'':34s} {'ours':>8s} {'naive':>8s} {'ratio':>7s}")
    for name, a, b, r in rows:
        print(f"{name:34s} {a} {b} {r}")
    print(f"(pool start-up, once per worker process, not in the session times: {start_s:.2f} s)")
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"(load average at the end: {load}; other work on the machine slows both sides)")
    print(
        f"targets: >= 60 frames/s -> {'met' if max(fps_one, pool_fps) >= 60 else 'MISSED'}; "
        f"first pair < 2 s -> {'met' if first_s < 2 else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
