"""The in-process renderer: stored physics states of a segment -> frames, off-screen through EGL.

Rendering is off-screen through EGL (``MUJOCO_GL=egl``, the default set in ``trainer/render/__init__.py``), which
on a machine without a GPU is Mesa's llvmpipe on the CPU. Shadows, reflections and the skybox are off by default
(about 4x faster than MuJoCo's defaults), and one ``mujoco.Renderer`` per env model is created once and reused for
every frame of every clip (numbers in ``docs/rendering.md``).
"""

from __future__ import annotations

import atexit
import math
import os
import warnings
import weakref
from dataclasses import dataclass, field

import mujoco
import numpy as np

from trainer.envs import PrefEnv, make_env, parse_env_id
from trainer.render.settings import (
    DEFAULT_CAMERAS,
    CameraSpec,
    ClipCamera,
    FreeCamera,
    RenderSettings,
    check_context,
    check_states,
)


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
