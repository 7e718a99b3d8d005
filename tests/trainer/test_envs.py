"""Real Meta-World and DMC envs: ids, episode length, success, state capture/restore, the scripted DMC reward."""

import mujoco
import numpy as np
import pytest

from trainer.envs import (
    TOE_LIFT_HEIGHT,
    TOE_REST_HEIGHT,
    UnknownEnvError,
    lift_front_right_leg_reward,
    make_env,
)


def test_unknown_env_id_is_a_clear_error():
    with pytest.raises(UnknownEnvError, match=r"unknown env id 'metaworld/fly'.*metaworld/window-open"):
        make_env("metaworld/fly")


@pytest.mark.parametrize("env_id", ["metaworld/window-open", "metaworld/sweep-into"])
def test_metaworld_episode_and_goal_observable(env_id):
    env = make_env(env_id, seed=1)
    obs, _ = env.reset()
    assert obs.shape == (39,) and obs.dtype == np.float32
    assert np.any(obs[36:39] != 0)  # goal observable
    for t in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated and "success" in info
        assert truncated == (t == 499)
    assert env.max_episode_steps == 500


def _rollout_states(env, n, seed=0):
    rng = np.random.default_rng(seed)
    env.reset()
    ctx = env.episode_context()
    states, geoms = [], []
    for _ in range(n):
        states.append(env.physics_state())
        geoms.append(env.data.geom_xpos.copy())
        env.step(rng.uniform(-1, 1, env.act_dim))
    return ctx, states, geoms


@pytest.mark.parametrize("env_id", ["metaworld/hammer", "metaworld/plate-slide", "dmc/quadruped-lift-front-right-leg"])
def test_restore_reproduces_the_stored_scene(env_id):
    live = make_env(env_id, seed=2)
    ctx, states, geoms = _rollout_states(live, 30)
    other = make_env(env_id, seed=99)  # a different env instance with another task draw
    other.reset()
    for t in (0, 17, 29):
        other.restore(ctx, states[t])
        np.testing.assert_array_equal(other.physics_state(), states[t])
        # every geom (objects placed from the task's random vector included) sits where it was
        np.testing.assert_allclose(other.data.geom_xpos, geoms[t], atol=1e-9)


def test_lift_front_right_leg_reward_by_hand():
    mid = (TOE_REST_HEIGHT + TOE_LIFT_HEIGHT) / 2  # 0.165 m: halfway -> lift 0.5
    assert lift_front_right_leg_reward(TOE_REST_HEIGHT, 1.0) == (0.0, False)
    assert lift_front_right_leg_reward(0.0, 1.0) == (0.0, False)  # below rest clips at 0
    assert lift_front_right_leg_reward(mid, 1.0)[0] == pytest.approx(0.5)
    assert lift_front_right_leg_reward(TOE_LIFT_HEIGHT, 1.0) == (1.0, True)
    assert lift_front_right_leg_reward(0.5, 1.0) == (1.0, True)  # above the target clips at 1
    # upright (1 + cos tilt)/2: lying on its side (cos = 0) halves it and is no success; upside down pays 0
    assert lift_front_right_leg_reward(TOE_LIFT_HEIGHT, 0.0) == (0.5, False)
    assert lift_front_right_leg_reward(TOE_LIFT_HEIGHT, -1.0) == (0.0, False)
    assert lift_front_right_leg_reward(TOE_LIFT_HEIGHT, 0.8)[1] is False


def test_dmc_quadruped_starts_upright_and_reward_matches_physics():
    env = make_env("dmc/quadruped-lift-front-right-leg", seed=0)
    obs, _ = env.reset()
    assert obs.shape == (78,) and env.act_dim == 12 and env.max_episode_steps == 500
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, r, _, _, info = env.step(rng.uniform(-1, 1, 12))
        phys = env._physics
        expected, success = lift_front_right_leg_reward(info["toe_height"], float(phys.torso_upright()))
        assert r == pytest.approx(expected) and info["success"] == float(success)
    # standing still the toe is near its rest height: almost no reward
    env.reset()
    for _ in range(100):
        _, r, _, _, info = env.step(np.zeros(12))
    assert r < 0.2
    # lifting the toe by hand (moving the whole body up) is rewarded
    with env._physics.reset_context():
        env._physics.named.data.qpos["root"][2] += 0.3
    mujoco.mj_forward(env.model, env.data)
    z = float(env._physics.named.data.site_xpos["toe_front_right", "z"])
    assert lift_front_right_leg_reward(z, float(env._physics.torso_upright()))[0] == pytest.approx(1.0)
