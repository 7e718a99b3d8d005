"""Environment ids -> gymnasium-style envs with physics-state capture and restore.

Ids:
  ``metaworld/<task>``  Meta-World v3, 500-step episodes, success from ``info['success']``. One of
                        :data:`METAWORLD_TASKS`. Observation mode (:data:`METAWORLD_OBS_MODES`, a recorded choice of
                        every run): ``goal-observable`` (the default: MT1's 50 fixed variations, 39-d obs with the
                        goal xyz at obs[36:39]) or ``goal-hidden`` (as B-Pref and SURF ran Meta-World: obs[36:39]
                        zeroed, and a new object/goal placement drawn continuously at every reset from the env's
                        seeded generator instead of one of 50 fixed variations).
  ``dmc/quadruped-lift-front-right-leg``  DMC quadruped with the paper's human-study task (Appendix I). DMC has no
                        such task, so :class:`LiftFrontRightLeg` defines a scripted reward for oracle runs (see there).

Every env exposes, besides ``reset``/``step``:
  ``physics_state()``  flat float64 vector that, with ``episode_context()``, is enough to re-render the step later;
  ``restore(context, state)``  puts the simulator into that state (for rendering, never mid-training);
  ``model`` / ``data``  the MuJoCo structs a renderer draws from; ``rng_state()`` / ``set_rng_state()`` for resume.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np

METAWORLD_TASKS = (
    "hammer",
    "door-open",
    "drawer-open",
    "window-open",
    "button-press",
    "sweep-into",
    "door-unlock",
    "plate-slide",
)
DMC_TASKS = ("quadruped-lift-front-right-leg",)
METAWORLD_OBS_MODES = ("goal-observable", "goal-hidden")
"""Meta-World observation modes: see the module docstring."""
ENV_IDS = tuple(f"metaworld/{t}" for t in METAWORLD_TASKS) + tuple(f"dmc/{t}" for t in DMC_TASKS)


class UnknownEnvError(ValueError):
    """An env id that prefstudy does not know."""


@dataclass(frozen=True)
class EnvSpec:
    env_id: str
    family: str  # "metaworld" or "dmc"
    task: str


def parse_env_id(env_id: str) -> EnvSpec:
    family, _, task = env_id.partition("/")
    if env_id not in ENV_IDS:
        raise UnknownEnvError(f"unknown env id {env_id!r}; known ids: {', '.join(ENV_IDS)}")
    return EnvSpec(env_id=env_id, family=family, task=task)


class PrefEnv(gym.Env):
    """Common surface of every prefstudy env (float32 obs, actions in [-1, 1])."""

    env_id: str
    family: str
    max_episode_steps: int
    model: mujoco.MjModel
    data: mujoco.MjData
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box

    @property
    def obs_dim(self) -> int:
        return int(self.observation_space.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.action_space.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.physics_state().shape[0])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        raise NotImplementedError

    def physics_state(self) -> np.ndarray:
        raise NotImplementedError

    def episode_context(self) -> np.ndarray:
        raise NotImplementedError

    def restore(self, context: np.ndarray, state: np.ndarray) -> None:
        raise NotImplementedError

    def rng_state(self) -> dict[str, Any]:
        raise NotImplementedError

    def set_rng_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        return None


# ----------------------------------------------------------------------------------------------------------------
# Meta-World
# ----------------------------------------------------------------------------------------------------------------


class MetaWorldEnv(PrefEnv):
    """A Meta-World v3 task. ``goal-observable``: MT1's 50 fixed variations from ``seed``, one drawn at every reset.
    ``goal-hidden``: the goal is zeroed in the observation and the placement is drawn anew at every reset from the
    env's own generator (seeded by ``seed``), as B-Pref's goal-hidden envs do.

    Built from the raw Sawyer env rather than ``gym.make('Meta-World/MT1')`` so that no checker or statistics wrapper
    runs on every step, and so that the variation draw uses our own seeded generator (resumable).
    """

    def __init__(self, task: str, seed: int = 0, obs_mode: str = "goal-observable") -> None:
        import metaworld

        if obs_mode not in METAWORLD_OBS_MODES:
            raise ValueError(
                f"Meta-World observation mode must be one of {', '.join(METAWORLD_OBS_MODES)}, got {obs_mode!r}"
            )
        name = f"{task}-v3"
        bench = metaworld.MT1(name, seed=seed)
        self._env = bench.train_classes[name]()
        self._env.seed(seed)
        self._tasks = list(bench.train_tasks)
        self._task_rng = np.random.default_rng(seed)
        self.obs_mode = obs_mode
        self._continuous = obs_mode == "goal-hidden"
        self.env_id = f"metaworld/{task}"
        self.family = "metaworld"
        self.max_episode_steps = int(self._env.max_path_length)
        self.model = self._env.model
        self.data = self._env.data
        obs_space = self._env.observation_space
        assert isinstance(obs_space, gym.spaces.Box)
        self.observation_space = gym.spaces.Box(
            low=obs_space.low.astype(np.float32), high=obs_space.high.astype(np.float32), dtype=np.float32
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=self._env.action_space.shape, dtype=np.float32)
        self._steps = 0
        # A task must be set before the first physics_state() call (state_dim) is meaningful.
        self._env.set_task(self._tasks[0])
        if self._continuous:  # the task's fixed parameters stay; the placement is drawn anew at every reset
            self._env._freeze_rand_vec = False
            self._env.seeded_rand_vec = True
            self._env._partially_observable = True
            self._env.__dict__.pop("sawyer_observation_space", None)  # a cached property that depends on it

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:  # a seed fixes the placement in both modes: goal-hidden draws it from the env's generator
            self._task_rng = np.random.default_rng(seed)
            if self._continuous:
                self._env.seed(seed)
        if not self._continuous:
            self._env.set_task(self._tasks[int(self._task_rng.integers(len(self._tasks)))])
        obs, info = self._env.reset()
        self._steps = 0
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._env.step(np.asarray(action, dtype=np.float64))
        self._steps += 1
        info["success"] = float(info.get("success", 0.0))
        return obs.astype(np.float32), float(reward), bool(terminated), bool(truncated), info

    def physics_state(self) -> np.ndarray:
        """qpos, qvel, then the hand's mocap position and quaternion (invisible, but part of the scene)."""
        d = self.data
        return np.concatenate([d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel()]).astype(np.float64)

    def episode_context(self) -> np.ndarray:
        rv = self._env._last_rand_vec
        return np.asarray(rv, dtype=np.float64).copy()

    def restore(self, context: np.ndarray, state: np.ndarray) -> None:
        # (qpos, qvel) alone is not enough: objects are placed from the task's random vector (docs/rendering.md).
        self._env._last_rand_vec = np.asarray(context, dtype=np.float64).copy()
        self._env._freeze_rand_vec = True
        self._env.reset()
        self._env._freeze_rand_vec = not self._continuous  # goal-hidden: later resets draw anew again
        nq, nv, nm = self.model.nq, self.model.nv, self.model.nmocap
        self._env.set_env_state((state[:nq].copy(), state[nq : nq + nv].copy()))
        self.data.mocap_pos[:] = state[nq + nv : nq + nv + 3 * nm].reshape(nm, 3)
        self.data.mocap_quat[:] = state[nq + nv + 3 * nm :].reshape(nm, 4)
        for site in self._env._target_site_config:
            self._env._set_pos_site(*site)
        mujoco.mj_forward(self.model, self.data)

    def rng_state(self) -> dict[str, Any]:
        from metaworld.wrappers import get_env_rng_checkpoint

        return {"task_rng": self._task_rng.bit_generator.state, "env": get_env_rng_checkpoint(self._env)}

    def set_rng_state(self, state: dict[str, Any]) -> None:
        from metaworld.wrappers import set_env_rng

        self._task_rng.bit_generator.state = state["task_rng"]
        set_env_rng(self._env, state["env"])

    def close(self) -> None:
        self._env.close()


# ----------------------------------------------------------------------------------------------------------------
# DeepMind Control: quadruped, lift the front-right leg
# ----------------------------------------------------------------------------------------------------------------

#: Height (m) of a toe standing on the floor, measured for the quadruped at rest (about 0.078).
TOE_REST_HEIGHT = 0.08
#: Height (m) at which the front-right toe counts as fully raised.
TOE_LIFT_HEIGHT = 0.25


def lift_front_right_leg_reward(toe_height: float, torso_upright: float) -> tuple[float, bool]:
    """The scripted reward of ``dmc/quadruped-lift-front-right-leg``, in [0, 1] per step.

    ``lift`` rises linearly from 0 with the toe at rest (TOE_REST_HEIGHT) to 1 at TOE_LIFT_HEIGHT and above;
    ``upright`` is DMC's own quadruped upright term, (1 + cos(tilt)) / 2 clipped to [0, 1] (1 upright, 0 upside down),
    so lifting the leg by falling over or rolling does not pay. Reward = lift * upright. Success: the toe at or above
    TOE_LIFT_HEIGHT while the torso's z-axis is within about 25 degrees of vertical (torso_upright >= 0.9).
    """
    lift = float(np.clip((toe_height - TOE_REST_HEIGHT) / (TOE_LIFT_HEIGHT - TOE_REST_HEIGHT), 0.0, 1.0))
    upright = float(np.clip((1.0 + torso_upright) / 2.0, 0.0, 1.0))
    success = toe_height >= TOE_LIFT_HEIGHT and torso_upright >= 0.9
    return lift * upright, bool(success)


def _make_lift_task_class():
    from dm_control.suite import quadruped

    class LiftFrontRightLeg(quadruped.Move):
        """Quadruped starts upright (random heading) and should raise its front-right leg."""

        def __init__(self, random=None):
            super().__init__(desired_speed=0.0, random=random)

        def initialize_episode(self, physics):
            yaw = self.random.uniform(-np.pi, np.pi)
            orientation = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            quadruped._find_non_contacting_height(physics, orientation)
            quadruped.base.Task.initialize_episode(self, physics)

        def get_reward(self, physics):
            z = float(physics.named.data.site_xpos["toe_front_right", "z"])
            return lift_front_right_leg_reward(z, float(physics.torso_upright()))[0]

    return LiftFrontRightLeg


class DMCQuadrupedLiftEnv(PrefEnv):
    """``dmc/quadruped-lift-front-right-leg``: 78-d flat observation, 12 actions scaled to [-1, 1], 500 steps (10 s)."""

    time_limit_s = 10.0

    def __init__(self, seed: int = 0) -> None:
        from dm_control.rl import control
        from dm_control.suite import common, quadruped

        physics = quadruped.Physics.from_xml_string(quadruped.make_model(floor_size=10), common.ASSETS)
        task = _make_lift_task_class()(random=np.random.RandomState(seed))
        self._env = control.Environment(
            physics, task, time_limit=self.time_limit_s, control_timestep=quadruped._CONTROL_TIMESTEP
        )
        self._physics = physics
        self.env_id = "dmc/quadruped-lift-front-right-leg"
        self.family = "dmc"
        self.max_episode_steps = round(self.time_limit_s / quadruped._CONTROL_TIMESTEP)
        spec = self._env.action_spec()
        self._act_lo = spec.minimum.astype(np.float64)
        self._act_hi = spec.maximum.astype(np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=spec.shape, dtype=np.float32)
        obs_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        self.model = physics.model.ptr
        self.data = physics.data.ptr
        self._steps = 0

    @staticmethod
    def _flat(obs) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in obs.values()])

    def _info(self) -> dict[str, Any]:
        z = float(self._physics.named.data.site_xpos["toe_front_right", "z"])
        _, success = lift_front_right_leg_reward(z, float(self._physics.torso_upright()))
        return {"success": float(success), "toe_height": z}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        ts = self._env.reset()
        self._steps = 0
        return self._flat(ts.observation), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        ts = self._env.step(self._act_lo + (a + 1.0) * 0.5 * (self._act_hi - self._act_lo))
        self._steps += 1
        truncated = ts.last()
        return self._flat(ts.observation), float(ts.reward or 0.0), False, bool(truncated), self._info()

    def physics_state(self) -> np.ndarray:
        return np.asarray(self._physics.get_state(), dtype=np.float64).copy()

    def episode_context(self) -> np.ndarray:
        return np.zeros(0, dtype=np.float64)

    def restore(self, context: np.ndarray, state: np.ndarray) -> None:
        with self._physics.reset_context():
            self._physics.set_state(np.asarray(state, dtype=np.float64))

    def rng_state(self) -> dict[str, Any]:
        return {"task_random": self._env.task.random.get_state()}

    def set_rng_state(self, state: dict[str, Any]) -> None:
        self._env.task.random.set_state(state["task_random"])

    def close(self) -> None:
        self._env.close()


def make_env(env_id: str, seed: int = 0, obs_mode: str = "goal-observable") -> PrefEnv:
    """Build the env named by ``env_id`` (see the module docstring), seeded; ``obs_mode`` applies to Meta-World
    (:data:`METAWORLD_OBS_MODES`) and is ignored by DMC, whose observation has no goal."""
    spec = parse_env_id(env_id)
    if spec.family == "metaworld":
        return MetaWorldEnv(spec.task, seed=seed, obs_mode=obs_mode)
    return DMCQuadrupedLiftEnv(seed=seed)
