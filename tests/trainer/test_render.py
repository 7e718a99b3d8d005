"""Clips from stored states: the mp4 format, pixel identity with live rendering, request checks, the pool.

Real envs, tiny budgets (a few steps per segment).
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest

from trainer.cli import main as cli_main
from trainer.envs import make_env
from trainer.lab.clip import RenderCommand, render_command, rollout_states
from trainer.options import field_docs
from trainer.render.encode import clip_sha256, encode_mp4
from trainer.render.pool import PairRequest, RenderPool
from trainer.render.renderer import SegmentRenderer
from trainer.render.settings import MAX_SIZE, RenderSettings, clip_frame_count, hold_frames

MW = "metaworld/door-open"
DMC = "dmc/quadruped-lift-front-right-leg"
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def renderer():
    r = SegmentRenderer(RenderSettings())
    yield r
    r.close()


def ffmpeg_stream_info(path: Path) -> str:
    """The 'Stream ... Video:' line of ``ffmpeg -i`` (ffmpeg ships in the imageio-ffmpeg wheel)."""
    proc = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True
    )
    lines = [line for line in proc.stderr.splitlines() if "Video:" in line]
    assert len(lines) == 1, proc.stderr
    return lines[0]


# ----------------------------------------------------------------------------------------------------------
# The clip format
# ----------------------------------------------------------------------------------------------------------


def test_cli_writes_h264_yuv420p_clip_with_held_last_frame(tmp_path, capsys):
    out = tmp_path / "clip.mp4"
    steps = 12
    assert cli_main(["render", "--env", DMC, "--steps", str(steps), "--out", str(out), "--seed", "2"]) == 0
    assert str(out) in capsys.readouterr().out

    info = ffmpeg_stream_info(out)
    assert re.search(r"Video: h264\b", info), info
    assert "yuv420p" in info, info
    assert re.search(r"\b224x224\b", info), info
    assert re.search(r"\b25 fps\b", info), info
    assert hold_frames(25) == 5  # 0.2 s at 25 fps
    nframes, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert nframes == steps + 5 == clip_frame_count(steps, 25)

    data = out.read_bytes()
    assert data.find(b"moov") < data.find(b"mdat"), "+faststart puts the index before the media data"
    png = iio.imread(out.with_suffix(".png"))
    assert png.shape == (224, 224, 3) and png.dtype == np.uint8
    assert len(clip_sha256(out)) == 64 and clip_sha256(out) == clip_sha256(out)
    assert not list(tmp_path.glob(".*part")), "no temporary file is left behind"


def test_encode_holds_last_frame_and_keeps_size(tmp_path):
    frames = np.zeros((4, 32, 48, 3), dtype=np.uint8)
    frames[-1] = 255
    out = encode_mp4(frames, tmp_path / "c.mp4", fps=10, hold_last_s=0.2)
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert tuple(meta["size"]) == (48, 32)
    got = [np.frombuffer(b, dtype=np.uint8).reshape(32, 48, 3) for b in reader]
    assert len(got) == 4 + 2
    assert all(f.mean() > 240 for f in got[3:]) and got[0].mean() < 15


# ----------------------------------------------------------------------------------------------------------
# Stored states re-render exactly what was on screen live
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [MW, DMC])
def test_stored_states_rerender_pixel_identical_to_live(renderer, env_id):
    # The rollout env is a different instance, with another seed, than the one the renderer holds.
    env = make_env(env_id, seed=3)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    context = env.episode_context()
    camera = renderer.camera_for(env)
    states, live = [], []
    for _ in range(8):
        states.append(env.physics_state())
        live.append(renderer.render_live(env, camera))
        env.step(rng.uniform(-1.0, 1.0, size=env.act_dim).astype(np.float32))
    stored = renderer.render_states(env_id, context, np.array(states))
    assert stored.shape == (8, 224, 224, 3) and stored.dtype == np.uint8
    assert np.array_equal(stored, np.stack(live)), "re-rendering must be pixel-identical"
    assert not np.array_equal(stored[0], stored[-1]), "the segment moves"

    if env_id == MW:
        # The context matters: with another variation's object placement the frames differ.
        env.reset()
        other = env.episode_context()
        assert not np.allclose(other, context)
        assert not np.array_equal(renderer.render_states(env_id, other, np.array(states[:1])), stored[:1])
    env.close()


def test_corner_camera_comes_out_upright():
    with SegmentRenderer(RenderSettings(width=64, height=64, camera="corner4")) as r:
        env = r.env(MW)
        env.reset(seed=0)
        cam = r.camera_for(env)
        assert cam.rotate_180  # Meta-World's corner cameras are upside down raw
        context, states = env.episode_context(), env.physics_state()[None]
        frame = r.render_states(MW, context, states)[0]
    black = frame.max(axis=-1) < 8  # no skybox: the background above the table is black
    assert black[:16].mean() > black[-16:].mean(), "the black background must be at the top"


def test_quadruped_camera_follows_the_torso(renderer):
    env = renderer.env(DMC)
    env.reset(seed=5)
    state = env.physics_state()
    far = state.copy()
    far[:2] += (4.0, -3.0)  # the root free joint's x, y come first in qpos
    frames = renderer.render_states(DMC, np.zeros(0), np.stack([state, far]))
    for frame in frames:
        center = frame[80:144, 80:144].astype(int)
        orange = (center[..., 0] > center[..., 2] + 60).mean()
        assert orange > 0.2, "the quadruped's body is in the middle of the frame"


# ----------------------------------------------------------------------------------------------------------
# Malformed requests
# ----------------------------------------------------------------------------------------------------------


def test_malformed_requests_raise_clear_errors(renderer, tmp_path):
    state_dim, context_size = renderer.shapes(DMC)
    ok = np.zeros((3, state_dim))
    ctx = np.zeros(context_size)
    with pytest.raises(ValueError, match="unknown env id"):
        renderer.render_states("metaworld/juggle", ctx, ok)
    with pytest.raises(ValueError, match="at least one step"):
        renderer.render_states(DMC, ctx, np.zeros((0, state_dim)))
    with pytest.raises(ValueError, match=f"{state_dim} values per physics state"):
        renderer.render_states(DMC, ctx, np.zeros((3, state_dim + 1)))
    with pytest.raises(ValueError, match="2-D array"):
        renderer.render_states(DMC, ctx, np.zeros(state_dim))
    with pytest.raises(ValueError, match="NaN"):
        renderer.render_states(DMC, ctx, np.full((3, state_dim), np.nan))
    with pytest.raises(ValueError, match="episode context"):
        renderer.render_states(DMC, np.zeros(context_size + 2), ok)
    with pytest.raises(ValueError, match="no camera"):
        SegmentRenderer(RenderSettings(camera="nope")).render_states(DMC, ctx, ok)

    with pytest.raises(ValueError, match=f"between 16 and {MAX_SIZE}"):
        RenderSettings(width=MAX_SIZE + 2)
    with pytest.raises(ValueError, match="between"):
        RenderSettings(height=0)
    with pytest.raises(ValueError, match="even"):
        RenderSettings(width=225)
    with pytest.raises(ValueError, match="same number of steps"):
        PairRequest(DMC, ctx, ok, ctx, ok[:2], "q1")
    with pytest.raises(ValueError, match="query_id"):
        PairRequest(DMC, ctx, ok, ctx, ok, "../evil")
    with pytest.raises(ValueError, match="positive"):
        render_command(RenderCommand(env=DMC, steps=0, out=str(tmp_path / "x.mp4")))
    with pytest.raises(ValueError, match="positive"):
        render_command(RenderCommand(env=DMC, steps=-5, out=str(tmp_path / "x.mp4")))
    with pytest.raises(ValueError, match="unknown policy"):
        render_command(RenderCommand(env=DMC, policy="expert", out=str(tmp_path / "x.mp4")))
    with pytest.raises(ValueError, match="unknown env id"):
        render_command(RenderCommand(env="dmc/cartpole", out=str(tmp_path / "x.mp4")))
    with pytest.raises(ValueError, match="uint8"):
        encode_mp4(np.zeros((2, 16, 16, 3)), tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="even"):
        encode_mp4(np.zeros((2, 15, 16, 3), dtype=np.uint8), tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()


def test_every_cli_field_has_a_docstring():
    for cls in (RenderSettings, RenderCommand):
        docs = field_docs(cls)
        assert {f.name for f in fields(cls)} <= set(docs), cls


# ----------------------------------------------------------------------------------------------------------
# The pool: a session's pairs on all cores, first pair first
# ----------------------------------------------------------------------------------------------------------


def test_pool_renders_session_first_pair_first(tmp_path):
    env = make_env(DMC, seed=1)
    segments = [rollout_states(env, 6, seed=k) for k in range(4)]
    pairs: list[PairRequest | tuple] = [
        PairRequest(DMC, *segments[0], *segments[1], query_id="q0"),
        (DMC, *segments[2], *segments[3], "q1"),
    ]
    settings = RenderSettings(width=64, height=64)
    with RenderPool(settings, workers=2, warm_envs=[DMC]) as pool:
        assert pool.shapes[DMC] == (env.state_dim, 0)
        state_dim = env.state_dim
        with pytest.raises(ValueError, match="values per physics state"):
            wrong = np.zeros((6, state_dim + 1))
            pool.render_session([(DMC, segments[0][0], wrong, segments[1][0], wrong, "bad")], tmp_path)
        with pytest.raises(ValueError, match="same number of steps"):
            pool.render_session([(DMC, *segments[0], segments[1][0], segments[1][1][:5], "bad")], tmp_path)

        done_at: dict[int, float] = {}
        futures = pool.render_session(pairs, tmp_path)
        for i, f in enumerate(futures):
            f.add_done_callback(functools.partial(lambda i, _f: done_at.setdefault(i, time.perf_counter()), i))
        results = [f.result(timeout=120) for f in futures]
    assert done_at[0] <= done_at[1], "the first pair is ready first"
    assert [r.query_id for r in results] == ["q0", "q1"]
    for r in results:
        for clip, sha in ((r.clip0, r.sha256_0), (r.clip1, r.sha256_1)):
            assert clip.exists() and clip_sha256(clip) == sha
            assert imageio_ffmpeg.count_frames_and_secs(str(clip))[0] == r.frames == clip_frame_count(6, 25)
    assert results[0].sha256_0 != results[0].sha256_1
    assert not list(tmp_path.glob("bad_*")), "a bad session submits nothing"
    env.close()


# ----------------------------------------------------------------------------------------------------------
# No EGL noise at exit
# ----------------------------------------------------------------------------------------------------------


def test_no_egl_errors_at_interpreter_exit():
    # mujoco imported first (before MUJOCO_GL is set by trainer) and the renderer never closed by hand.
    code = (
        "import mujoco, numpy as np\n"
        "from trainer.render.renderer import SegmentRenderer\nfrom trainer.render.settings import RenderSettings\n"
        f"r = SegmentRenderer(RenderSettings(width=32, height=32))\n"
        f"d, _ = r.shapes({DMC!r})\n"
        f"f = r.render_states({DMC!r}, np.zeros(0), r.env({DMC!r}).physics_state()[None])\n"
        "assert f.shape == (1, 32, 32, 3)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "EGL" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
