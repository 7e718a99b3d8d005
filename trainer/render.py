"""Clips of stored segments, rendered after the fact, off-screen, as H.264 mp4.

Only the segments a query shows are rendered, never every rollout frame: the trainer stores each step's
``env.physics_state()`` (and the episode's ``env.episode_context()``), and a query's two segments are drawn
later from those. Rendering is off-screen through EGL (``MUJOCO_GL=egl``, the default set here), which on a
machine without a GPU is Mesa's llvmpipe on the CPU.

Speed on the CPU comes from three things (numbers in ``docs/rendering.md`` and ``bench/render.py``):

* shadows, reflections and the skybox are off by default (about 4x faster than MuJoCo's defaults);
* one ``mujoco.Renderer`` per env model, created once and reused for every frame of every clip;
* :class:`RenderPool` renders a session's clips on all cores (one process per core, each with its own
  renderer and ``LP_NUM_THREADS=1``), and the two clips of the first pair go out first, so a participant can
  start on it while the rest render.

Frame ``i`` of a clip shows ``states[i]``. The camera of a clip is fixed for the whole clip (see
:data:`DEFAULT_CAMERAS`); images are always upright.

Entry points: :class:`SegmentRenderer` (in-process), :class:`RenderPool` (a session's pairs on all cores),
:func:`encode_mp4`, :func:`clip_sha256`, and :func:`render_command` (``prefstudy render`` / ``python -m
trainer.render``).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import atexit
import hashlib
import math
import multiprocessing as mp
import re
import sys
import threading
import warnings
import weakref
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import imageio_ffmpeg
import mujoco
import numpy as np

from trainer.envs import DMC_TASKS, METAWORLD_TASKS, PrefEnv, make_env, parse_env_id

#: Largest width or height accepted (pixels); the model's off-screen buffer is enlarged to fit.
MAX_SIZE = 1024
#: Smallest width or height accepted (pixels).
MIN_SIZE = 16
#: Longest segment accepted (steps); episodes are 500 steps.
MAX_SEGMENT_STEPS = 1000
#: Seconds the last frame of every clip is held (rl-teacher's convention).
HOLD_LAST_S = 0.2


# ------------------------------------------------------------------------------------------------------------
# Settings and cameras
# ------------------------------------------------------------------------------------------------------------


@dataclass
class RenderSettings:
    """How clips look. Defaults suit a human study on a CPU-only machine."""

    width: int = 224
    """Frame width in pixels (even, 16 to 1024)."""
    height: int = 224
    """Frame height in pixels (even, 16 to 1024)."""
    fps: int = 25
    """Playback frame rate of the mp4. One frame per env step, so a 50-step segment plays for 2 s (+0.2 s
    hold); slower than real time (Meta-World runs at 80 steps/s, DMC quadruped at 50) so people can follow
    it."""
    camera: str | None = None
    """A camera defined in the env's model (e.g. 'corner4', 'topview' for Meta-World; 'x', 'y' for DMC), or
    None for the per-env default chosen for people to judge the task (see DEFAULT_CAMERAS). Upside-down model
    cameras are turned upright."""
    shadows: bool = False
    """Draw shadows (about 4x slower on the CPU together with reflections)."""
    reflections: bool = False
    """Draw reflections on the floor and table."""
    skybox: bool = False
    """Draw the skybox (without it the background is black)."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{name} must be an integer number of pixels; got {value!r}")
            if not MIN_SIZE <= value <= MAX_SIZE:
                raise ValueError(f"{name} must be between {MIN_SIZE} and {MAX_SIZE} pixels; got {value}")
            if value % 2:
                raise ValueError(f"{name} must be even (H.264 with yuv420p needs even sizes); got {value}")
        if not isinstance(self.fps, int) or isinstance(self.fps, bool) or not 1 <= self.fps <= 120:
            raise ValueError(f"fps must be an integer between 1 and 120; got {self.fps!r}")
        if self.camera is not None and (not isinstance(self.camera, str) or not self.camera):
            raise ValueError(f"camera must be a camera name or None; got {self.camera!r}")


@dataclass(frozen=True)
class FreeCamera:
    """A camera looking at a fixed point: always upright, independent of the model's cameras."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    """Degrees; the direction the camera looks in, counter-clockwise from +x."""
    elevation: float
    """Degrees; negative looks down."""


@dataclass(frozen=True)
class FollowCamera:
    """A camera that follows a body: it looks at the body's position every frame, from a side of the body
    fixed at the clip's first frame (so the view does not spin with the body within a clip)."""

    body: str
    distance: float
    elevation: float
    side: float
    """Where the camera stands: degrees from the body's forward (x) axis, counter-clockwise (-90: right)."""


CameraSpec = FreeCamera | FollowCamera | str

#: Meta-World: the whole table from the robot's front right, over its shoulder, so the gripper, the object
#: and the goal are in view for every task (the doors, drawers and windows face the robot). Chosen by looking
#: at frames.
METAWORLD_CAMERA = FreeCamera(lookat=(-0.05, 0.75, 0.1), distance=1.5, azimuth=150.0, elevation=-40.0)
#: DMC quadruped: follows the torso, from the front-right (65 degrees right of its heading) so the
#: front-right leg is nearest to the camera and its lift is seen in profile; the heading is random at every
#: reset.
QUADRUPED_CAMERA = FollowCamera(body="torso", distance=2.8, elevation=-22.0, side=-65.0)

#: The camera of each env id when ``RenderSettings.camera`` is None.
DEFAULT_CAMERAS: dict[str, CameraSpec] = {
    **{f"metaworld/{task}": METAWORLD_CAMERA for task in METAWORLD_TASKS},
    **{f"dmc/{task}": QUADRUPED_CAMERA for task in DMC_TASKS},
}


@dataclass
class ClipCamera:
    """The camera of one clip, resolved from its first frame."""

    mjv: mujoco.MjvCamera
    follow_body: int = -1
    """Body whose position the camera looks at every frame (-1: none)."""
    rotate_180: bool = False
    """The model camera is upside down; frames are turned 180 degrees."""


def env_slug(env_id: str) -> str:
    """A file-name form of an env id: 'metaworld/door-open' -> 'metaworld_door-open'."""
    parse_env_id(env_id)
    return env_id.replace("/", "_")


def hold_frames(fps: int, hold_last_s: float = HOLD_LAST_S) -> int:
    """How many extra copies of the last frame hold it for ``hold_last_s`` seconds at ``fps``."""
    return round(hold_last_s * fps)


def clip_frame_count(steps: int, fps: int, hold_last_s: float = HOLD_LAST_S) -> int:
    """Frames in the mp4 of a ``steps``-step segment: one per step plus the held last frame."""
    return steps + hold_frames(fps, hold_last_s)


# ------------------------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------------------------


def check_states(states: np.ndarray, *, env_id: str, state_dim: int | None = None) -> np.ndarray:
    """``states`` as a float64 [steps, state_dim] array, or a ValueError saying what is wrong with it."""
    arr = np.asarray(states)
    if arr.ndim != 2:
        raise ValueError(f"states must be a 2-D array [steps, state_dim]; got shape {arr.shape}")
    if arr.shape[0] < 1:
        raise ValueError("a segment needs at least one step; got 0 steps")
    if arr.shape[0] > MAX_SEGMENT_STEPS:
        raise ValueError(f"a segment has at most {MAX_SEGMENT_STEPS} steps; got {arr.shape[0]}")
    if state_dim is not None and arr.shape[1] != state_dim:
        raise ValueError(
            f"{env_id} has {state_dim} values per physics state (env.physics_state()); "
            f"the states given have {arr.shape[1]}"
        )
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ValueError(f"states must be real numbers; got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError("states contain NaN or infinite values")
    return arr


def check_context(context: np.ndarray, *, env_id: str, size: int | None = None) -> np.ndarray:
    """``context`` as a flat float64 array (``env.episode_context()``), or a ValueError."""
    arr = np.asarray(context, dtype=np.float64).reshape(-1)
    if size is not None and arr.size != size:
        raise ValueError(f"{env_id} has an episode context of {size} values (env.episode_context()); got {arr.size}")
    if not np.isfinite(arr).all():
        raise ValueError("context contains NaN or infinite values")
    return arr


def check_pair_lengths(steps0: int, steps1: int) -> None:
    """Both clips of a pair must have the same frame count, so both segments the same number of steps."""
    if steps0 != steps1:
        raise ValueError(
            f"the two segments of a pair must have the same number of steps (so their clips have the same "
            f"frame count); got {steps0} and {steps1}"
        )


# ------------------------------------------------------------------------------------------------------------
# In-process renderer
# ------------------------------------------------------------------------------------------------------------


def _ensure_egl_backend() -> None:
    """Make ``mujoco.Renderer`` use EGL when MUJOCO_GL was unset at the time mujoco was first imported.

    mujoco picks its GL backend once, at import; a program that imported mujoco before this module (so before
    ``MUJOCO_GL=egl`` was set) would get GLFW, which needs a display. An explicit MUJOCO_GL choice is kept.
    """
    from mujoco import gl_context

    chosen_at_import = str(getattr(gl_context, "_MUJOCO_GL", "egl"))
    if chosen_at_import == "" and os.environ.get("MUJOCO_GL", "").lower() == "egl":
        from mujoco import egl

        gl_context.GLContext = egl.GLContext
        gl_context._MUJOCO_GL = "egl"


@dataclass
class _Slot:
    """What is held for one env id: the env (stored states are put in its simulator) and its renderer."""

    env: PrefEnv
    renderer: mujoco.Renderer
    state_dim: int
    context_size: int
    fast_spec: int | None
    """The mj_getState spec whose vector equals ``env.physics_state()`` (checked on a live state), or None.
    With it, after a clip's first frame is put in place by ``env.restore`` (which sets what the context
    places), later frames need only mj_setState + mj_forward: Meta-World's restore resets the env, about 7 ms
    a frame, longer than drawing it."""
    option: mujoco.MjvOption = field(default_factory=mujoco.MjvOption)
    scratch: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = field(default_factory=dict)


#: Candidate layout of ``physics_state()``: MuJoCo's state vector of these parts, in MuJoCo's order.
_FAST_SPEC = int(
    mujoco.mjtState.mjSTATE_QPOS
    | mujoco.mjtState.mjSTATE_QVEL
    | mujoco.mjtState.mjSTATE_ACT
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)


def _fast_state_spec(env: PrefEnv) -> int | None:
    """``_FAST_SPEC`` if ``env.physics_state()`` is exactly that MuJoCo state vector, checked after a few random
    steps (so positions, velocities and mocap are all non-trivial), else None (then every frame goes through
    ``env.restore``). Only the env held for rendering is stepped."""
    model = env.model
    if mujoco.mj_stateSize(model, _FAST_SPEC) != env.state_dim:
        return None
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(3):
        env.step(rng.uniform(-1.0, 1.0, size=env.act_dim).astype(np.float32))
    ours = np.empty(mujoco.mj_stateSize(model, _FAST_SPEC))
    mujoco.mj_getState(model, env.data, ours, _FAST_SPEC)
    return _FAST_SPEC if np.array_equal(ours, env.physics_state()) else None


_LIVE_RENDERERS: weakref.WeakSet[SegmentRenderer] = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_live_renderers() -> None:
    """Free every GL context before the interpreter tears EGL down (else EGL errors print at exit)."""
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


def _register_atexit() -> None:
    # Registered after the first GL context exists, so after mujoco.egl registered its eglTerminate: atexit
    # runs last-registered first, so the contexts are freed while the display is still up.
    global _ATEXIT_REGISTERED
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_live_renderers)
        _ATEXIT_REGISTERED = True


def _free_renderer(renderer: mujoco.Renderer) -> None:
    try:
        renderer.close()
    except Exception:
        # EGL already gone (interpreter exit): nothing left to free; keep __del__ from trying again.
        renderer._gl_context = None
        renderer._mjr_context = None


class SegmentRenderer:
    """Renders segments of stored physics states to frames, off-screen.

    Holds one env instance per env id (built on first use) and one ``mujoco.Renderer`` for its model, reused
    for every frame. Not thread-safe; use one per process (see :class:`RenderPool`). Call :meth:`close` (or
    use it as a context manager) to free the GL contexts; an atexit hook closes any left open.
    """

    def __init__(self, settings: RenderSettings | None = None, *, seed: int = 0) -> None:
        self.settings = settings if settings is not None else RenderSettings()
        self._seed = seed
        self._slots: dict[str, _Slot] = {}
        self._closed = False
        _LIVE_RENDERERS.add(self)

    # -- plumbing --------------------------------------------------------------------------------------------

    def _slot(self, env_id: str) -> _Slot:
        if self._closed:
            raise RuntimeError("this SegmentRenderer is closed")
        slot = self._slots.get(env_id)
        if slot is not None:
            return slot
        parse_env_id(env_id)  # UnknownEnvError (a ValueError) for unknown ids
        env = make_env(env_id, seed=self._seed)
        model = env.model
        s = self.settings
        # The off-screen buffer bounds the image size; enlarge it in this render-only model if needed.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), s.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), s.height)
        _ensure_egl_backend()
        renderer = mujoco.Renderer(model, height=s.height, width=s.width)
        flags = renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(s.shadows)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(s.reflections)
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(s.skybox)
        state_dim = env.state_dim
        _register_atexit()
        slot = _Slot(
            env=env,
            renderer=renderer,
            state_dim=state_dim,
            context_size=int(env.episode_context().size),
            fast_spec=_fast_state_spec(env),
        )
        if slot.fast_spec is None:
            warnings.warn(
                f"{env_id}: physics_state() is not a plain MuJoCo state vector; every frame goes through "
                "env.restore (correct, but slower for Meta-World)",
                stacklevel=2,
            )
        self._slots[env_id] = slot
        return slot

    def env(self, env_id: str) -> PrefEnv:
        """The env instance held for ``env_id`` (built, with its renderer, on first use)."""
        return self._slot(env_id).env

    def shapes(self, env_id: str) -> tuple[int, int]:
        """(state_dim, context size) that :meth:`render_states` expects for ``env_id``."""
        slot = self._slot(env_id)
        return slot.state_dim, slot.context_size

    def _resolve_camera(self, env: PrefEnv, data: mujoco.MjData) -> ClipCamera:
        spec: CameraSpec = self.settings.camera or DEFAULT_CAMERAS[env.env_id]
        model = env.model
        cam = mujoco.MjvCamera()
        if isinstance(spec, str):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec)
            if cam_id < 0:
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise ValueError(f"{env.env_id} has no camera {spec!r}; its cameras: {', '.join(names)}")
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = cam_id
            # The image's up is the camera's y axis; pointing down in the world means the image comes out
            # upside down (Meta-World's corner cameras). Turning it 180 degrees makes it upright (a camera
            # frame is right-handed, so no mirror is involved).
            up_z = float(data.cam_xmat[cam_id].reshape(3, 3)[2, 1])
            return ClipCamera(mjv=cam, rotate_180=up_z < 0.0)
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.trackbodyid = -1
        cam.distance = spec.distance
        cam.elevation = spec.elevation
        if isinstance(spec, FreeCamera):
            cam.lookat[:] = spec.lookat
            cam.azimuth = spec.azimuth
            return ClipCamera(mjv=cam)
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec.body)
        if body < 0:
            raise ValueError(f"{env.env_id} has no body {spec.body!r} to follow")
        xmat = data.xmat[body].reshape(3, 3)
        heading = math.degrees(math.atan2(float(xmat[1, 0]), float(xmat[0, 0])))
        # The camera stands at `side` from the heading and looks back at the body.
        cam.azimuth = (heading + spec.side + 180.0) % 360.0
        cam.lookat[:] = data.xpos[body]
        return ClipCamera(mjv=cam, follow_body=body)

    def _draw(self, slot: _Slot, model: mujoco.MjModel, data: mujoco.MjData, cam: ClipCamera, out: np.ndarray):
        if cam.follow_body >= 0:
            cam.mjv.lookat[:] = data.xpos[cam.follow_body]
        renderer = slot.renderer
        # update_scene with the model the data belongs to (the held env's, or a live env's of the same id).
        mujoco.mjv_updateScene(model, data, slot.option, None, cam.mjv, int(mujoco.mjtCatBit.mjCAT_ALL), renderer.scene)
        renderer.render(out=out)
        if cam.rotate_180:
            out[:] = out[::-1, ::-1]

    # -- public ----------------------------------------------------------------------------------------------

    def render_states(self, env_id: str, context: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Frames [steps, height, width, 3] uint8 of a stored segment: frame i shows ``states[i]``.

        ``context`` is the episode's ``env.episode_context()`` (Meta-World places objects from it; empty for
        DMC), ``states`` its ``env.physics_state()`` rows. Raises ValueError for an unknown env id or
        malformed input.
        """
        parse_env_id(env_id)
        arr = check_states(states, env_id=env_id)
        slot = self._slot(env_id)
        arr = check_states(arr, env_id=env_id, state_dim=slot.state_dim)
        ctx = check_context(context, env_id=env_id, size=slot.context_size)
        env, model, data = slot.env, slot.env.model, slot.env.data
        s = self.settings
        frames = np.empty((arr.shape[0], s.height, s.width, 3), dtype=np.uint8)
        env.restore(ctx, arr[0])
        cam = self._resolve_camera(env, data)
        for i in range(arr.shape[0]):
            if i > 0:
                if slot.fast_spec is not None:
                    mujoco.mj_setState(model, data, arr[i], slot.fast_spec)
                    mujoco.mj_forward(model, data)
                else:
                    env.restore(ctx, arr[i])
            self._draw(slot, model, data, cam, frames[i])
        return frames

    def camera_for(self, env: PrefEnv) -> ClipCamera:
        """The camera a clip starting at ``env``'s current state gets (for :meth:`render_live`)."""
        slot = self._slot(env.env_id)
        _, data = self._refreshed(slot, env)
        return self._resolve_camera(env, data)

    def render_live(self, env: PrefEnv, camera: ClipCamera) -> np.ndarray:
        """One frame [height, width, 3] of ``env``'s current simulator state, as rendered live in a rollout.

        ``env`` may be any env of a known id (not necessarily the held one); its simulation is not disturbed:
        the state is copied into a scratch MjData whose derived quantities are recomputed (after ``mj_step``
        they lag the state by one substep). Used by tests and benchmarks; the trainer renders stored states.
        """
        slot = self._slot(env.env_id)
        model, data = self._refreshed(slot, env)
        frame = np.empty((self.settings.height, self.settings.width, 3), dtype=np.uint8)
        self._draw(slot, model, data, camera, frame)
        return frame

    def _refreshed(self, slot: _Slot, env: PrefEnv) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = env.model
        cached = slot.scratch.get(id(model))
        if cached is None or cached[0] is not model:
            cached = (model, mujoco.MjData(model))
            slot.scratch[id(model)] = cached
        scratch = cached[1]
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, env.data, state, spec)
        mujoco.mj_setState(model, scratch, state, spec)
        mujoco.mj_forward(model, scratch)
        return model, scratch

    def close(self) -> None:
        """Free the GL contexts and the envs. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for slot in self._slots.values():
            _free_renderer(slot.renderer)
            close = getattr(slot.env, "close", None)
            if close is not None:
                close()
        self._slots.clear()
        _LIVE_RENDERERS.discard(self)

    def __enter__(self) -> SegmentRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------------------
# Encoding
# ------------------------------------------------------------------------------------------------------------


def encode_mp4(
    frames: np.ndarray, path: str | Path, fps: int = 25, hold_last_s: float = HOLD_LAST_S, *, crf: int = 23
) -> Path:
    """Write ``frames`` [n, h, w, 3] uint8 as an H.264 (libx264, yuv420p, ``+faststart``) mp4; returns the path.

    The last frame is held for ``hold_last_s`` seconds (``hold_frames(fps)`` extra frames), so a clip of an
    ``n``-step segment has ``clip_frame_count(n, fps)`` frames. Written to a temporary name and renamed, so a
    partial file never appears under ``path``.
    """
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"frames must be an array [n, height, width, 3]; got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8; got {arr.dtype}")
    n, h, w, _ = arr.shape
    if n < 1:
        raise ValueError("a clip needs at least one frame; got 0")
    if h % 2 or w % 2:
        raise ValueError(f"H.264 with yuv420p needs even frame sizes; got {w}x{h}")
    if not isinstance(fps, int) or not 1 <= fps <= 120:
        raise ValueError(f"fps must be an integer between 1 and 120; got {fps!r}")
    if hold_last_s < 0:
        raise ValueError(f"hold_last_s must be >= 0; got {hold_last_s}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.part")
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (w, h),
        fps=fps,
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        quality=None,
        macro_block_size=2,
        output_params=["-crf", str(crf), "-preset", "fast", "-movflags", "+faststart", "-f", "mp4"],
    )
    writer.send(None)  # start ffmpeg
    try:
        for frame in arr:
            writer.send(np.ascontiguousarray(frame))
        last = np.ascontiguousarray(arr[-1])
        for _ in range(hold_frames(fps, hold_last_s)):
            writer.send(last)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    writer.close()
    os.replace(tmp, out)
    return out


def clip_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a clip's bytes (the server stores each clip once, by this hash)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------------------
# A session's pairs on all cores
# ------------------------------------------------------------------------------------------------------------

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


def _worker_init(settings: RenderSettings, warm_envs: tuple[str, ...], barrier: Any, lp_threads: int) -> None:
    global _WORKER_RENDERER, _WORKER_BARRIER
    _die_with_parent()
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

    Workers are spawned, so a script that makes a pool needs the ``if __name__ == "__main__":`` guard. Use as a
    context manager or call :meth:`close`.
    """

    def __init__(
        self,
        settings: RenderSettings | None = None,
        workers: int | None = None,
        *,
        warm_envs: Sequence[str] = (),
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
            initargs=(self.settings, warm, barrier, max(1, cores // n)),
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


# ------------------------------------------------------------------------------------------------------------
# `prefstudy render`: roll out, store states, render from them
# ------------------------------------------------------------------------------------------------------------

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


def main(argv: Sequence[str] | None = None) -> int:
    from trainer.cli import config_from_args

    cmd = config_from_args(RenderCommand, list(sys.argv[1:] if argv is None else argv), "python -m trainer.render")
    try:
        out = render_command(cmd)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from exc
    print(f"{out}  ({clip_frame_count(cmd.steps, cmd.fps)} frames, sha256 {clip_sha256(out)[:12]})")
    print(out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
