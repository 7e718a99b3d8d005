"""How clips look: render settings, the per-env cameras, frame counts, and validation of stored states.

Frame ``i`` of a clip shows ``states[i]``. The camera of a clip is fixed for the whole clip (see
:data:`DEFAULT_CAMERAS`); images are always upright.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from trainer.envs import DMC_TASKS, METAWORLD_TASKS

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
