"""``prefstudy render``: roll an env out, store its physics states, and render a clip (and a PNG of its middle
frame) from them, the way a query's clips are made."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainer.envs import PrefEnv, make_env, parse_env_id
from trainer.render.encode import encode_mp4
from trainer.render.renderer import SegmentRenderer
from trainer.render.settings import RenderSettings

POLICIES = ("random",)


@dataclass
class RenderCommand:
    """Roll out a policy, store the physics states, and render a clip from the stored states."""

    env: str
    """Env id, one of: metaworld/<task> (hammer, door-open, drawer-open, window-open, button-press,
    sweep-into, door-unlock, plate-slide) or dmc/quadruped-lift-front-right-leg."""
    steps: int = 50
    """Segment length in env steps (one frame each), from the start of an episode."""
    out: str = "clip.mp4"
    """Path of the mp4; a PNG of the mid-clip frame is written next to it (same name, .png)."""
    seed: int = 0
    """Seed of the env (Meta-World task variation) and of the policy."""
    policy: str = "random"
    """Policy to roll out: 'random' (uniform actions in [-1, 1])."""
    width: int = 224
    """Frame width in pixels."""
    height: int = 224
    """Frame height in pixels."""
    fps: int = 25
    """Playback frame rate."""
    camera: str | None = None
    """A camera of the env's model, or None for the per-env default."""


def rollout_states(env: PrefEnv, steps: int, *, seed: int, policy: str = "random") -> tuple[np.ndarray, np.ndarray]:
    """Reset ``env`` and act for ``steps`` steps; returns (episode context, states [steps, state_dim]).

    ``states[t]`` is the physics state in which action ``t`` was taken (the first is the state after reset).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; known: {', '.join(POLICIES)}")
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    if steps > env.max_episode_steps:
        raise ValueError(f"{env.env_id} episodes are {env.max_episode_steps} steps; got steps={steps}")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    context = env.episode_context()
    states = np.empty((steps, env.state_dim), dtype=np.float64)
    for t in range(steps):
        states[t] = env.physics_state()
        env.step(rng.uniform(-1.0, 1.0, size=env.act_dim).astype(np.float32))
    return context, states


def render_command(cmd: RenderCommand) -> Path:
    """Run ``cmd``: roll out, render the stored states, write the mp4 and the mid-clip PNG (returns the mp4)."""
    import imageio.v3 as iio

    parse_env_id(cmd.env)
    if not isinstance(cmd.steps, int) or cmd.steps < 1:
        raise ValueError(f"steps must be a positive integer; got {cmd.steps!r}")
    if cmd.policy not in POLICIES:
        raise ValueError(f"unknown policy {cmd.policy!r}; known: {', '.join(POLICIES)}")
    settings = RenderSettings(width=cmd.width, height=cmd.height, fps=cmd.fps, camera=cmd.camera)
    env = make_env(cmd.env, seed=cmd.seed)
    try:
        context, states = rollout_states(env, cmd.steps, seed=cmd.seed, policy=cmd.policy)
    finally:
        env.close()
    with SegmentRenderer(settings) as renderer:
        frames = renderer.render_states(cmd.env, context, states)
    out = encode_mp4(frames, cmd.out, fps=settings.fps)
    iio.imwrite(out.with_suffix(".png"), frames[len(frames) // 2])
    return out
