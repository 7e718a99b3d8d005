"""The reward bench's data: trajectories of graded quality from Meta-World's scripted expert policies, with their
true rewards and success, generated once per (task, seed, settings) and cached as npz.

Each trajectory follows one behaviour :class:`Level`: at every step the expert's action (``metaworld.policies``,
e.g. ``SawyerWindowOpenV3Policy``) plus Gaussian noise of std ``noise``, replaced with probability ``random`` by a
uniform random action, clipped to [-1, 1]. :data:`LEVELS` runs from the expert to uniform random actions.

Three splits per (task, seed):

- ``train``: ``per_level`` trajectories of every level; the pool query pairs are drawn from;
- ``test``: ``test_per_level`` more of every level, from the same env stream but never queried: held-out pairs;
- ``policy``: ``k`` rollouts of the *action-distance policy* (level ``ad_level``, the noisy expert by default).
  Offline there is no agent, so this stochastic policy, pi(a|s) = N(expert(s), noise^2) clipped, stands for the
  online agent's current policy: its ``k`` trajectories are the most recent episodes of the window, the ones
  ADLoss's Algorithm 2 (and Rdynamics, L2EmbeddingLoss, BISIM) draw from.

The three splits never share an object placement (:func:`placements`): in ``goal-observable`` mode MT1 has 50 fixed
placements and the ``expert`` level is deterministic, so two expert rollouts from one placement are bit-identical;
each split gets its own subset of the 50 (distinct placements per trajectory while there are enough), so no
held-out segment can repeat a training or policy one. In ``goal-hidden`` mode every reset draws a new continuous
placement from the env's generator (seeded by the data seed), so the splits never share one either.

With ``obs_mode='goal-hidden'`` the goal is zeroed in what the reward model sees, but the expert is handed the true
goal (the scripted policies read it from obs[36:39]; :func:`expert_input`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from trainer.envs import METAWORLD_TASKS, MetaWorldEnv

POLICIES = {
    "hammer": "SawyerHammerV3Policy",
    "door-open": "SawyerDoorOpenV3Policy",
    "drawer-open": "SawyerDrawerOpenV3Policy",
    "window-open": "SawyerWindowOpenV3Policy",
    "button-press": "SawyerButtonPressV3Policy",
    "sweep-into": "SawyerSweepIntoV3Policy",
    "door-unlock": "SawyerDoorUnlockV3Policy",
    "plate-slide": "SawyerPlateSlideV3Policy",
}
"""The scripted expert of every Meta-World task prefstudy knows (metaworld 3.1.1 ships one per v3 task)."""

SPLITS = {"train": 0, "test": 1, "policy": 2}


@dataclass(frozen=True)
class Level:
    """A behaviour: the expert's action + N(0, noise^2) per dimension, replaced with probability ``random`` by a
    uniform action in [-1, 1]^A; clipped to [-1, 1]."""

    name: str
    noise: float
    random: float


LEVELS = (
    Level("expert", 0.0, 0.0),
    Level("noise-0.5", 0.5, 0.0),
    Level("noise-2", 2.0, 0.0),
    Level("mix-0.5", 0.1, 0.5),
    Level("mix-0.85", 0.1, 0.85),
    Level("random", 0.0, 1.0),
)
LEVEL_NAMES = tuple(lv.name for lv in LEVELS)


@dataclass(frozen=True)
class DataSpec:
    """What one (task, seed) data set is made of; its hash names the cache file."""

    task: str
    seed: int
    obs_mode: str = "goal-observable"
    episode_length: int = 250
    per_level: int = 3
    test_per_level: int = 2
    k: int = 5
    ad_level: str = "noise-0.5"

    def check(self) -> None:
        if self.task not in POLICIES or self.task not in METAWORLD_TASKS:
            raise ValueError(f"reward bench task must be one of {', '.join(POLICIES)}, got {self.task!r}")
        if self.ad_level not in LEVEL_NAMES:
            raise ValueError(f"action-distance policy level must be one of {', '.join(LEVEL_NAMES)}")
        for name in ("episode_length", "per_level", "test_per_level", "k"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")

    def key(self) -> str:
        # v2: the splits draw from disjoint placements (v1 drew every trajectory's placement from all 50)
        blob = json.dumps({**asdict(self), "levels": [asdict(lv) for lv in LEVELS], "v": 2}, sort_keys=True)
        return f"{self.task}-{self.obs_mode}-s{self.seed}-{hashlib.sha256(blob.encode()).hexdigest()[:10]}"


@dataclass
class BenchData:
    """Trajectories [N, T, ...] of one (task, seed): obs, actions, true rewards, success, level index, split."""

    obs: np.ndarray  # [N, T, obs_dim] float32
    act: np.ndarray  # [N, T, act_dim] float32
    reward: np.ndarray  # [N, T] float32
    success: np.ndarray  # [N, T] float32
    level: np.ndarray  # [N] int index into LEVELS
    split: np.ndarray  # [N] int, SPLITS values

    def part(self, split: str) -> BenchData:
        m = self.split == SPLITS[split]
        return BenchData(self.obs[m], self.act[m], self.reward[m], self.success[m], self.level[m], self.split[m])

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])


def placements(counts: dict[str, int], available: int, rng: np.random.Generator) -> dict[str, list[int]]:
    """A placement index (into MT1's ``available`` fixed placements) for every trajectory of every split, no
    placement shared between splits: a random permutation of the placements cut into one block per split, each
    block as large as its split's count when all fit (every trajectory its own placement), else proportional to
    it (at least one each; a split then cycles through its block)."""
    names = [k for k, v in counts.items() if v > 0]
    if len(names) > available:
        raise ValueError(f"{len(names)} splits need disjoint placements but the task has only {available}")
    total = sum(counts[k] for k in names)
    if total <= available:
        sizes = {k: counts[k] for k in names}
    else:  # largest remainder, at least one each
        share = {k: available * counts[k] / total for k in names}
        sizes = {k: max(1, int(share[k])) for k in names}
        for k in sorted(names, key=lambda k: share[k] - int(share[k]), reverse=True):
            if sum(sizes.values()) >= available:
                break
            sizes[k] += 1
        while sum(sizes.values()) > available:  # the at-least-one rule overshot: shrink the largest block
            big = max(names, key=lambda k: sizes[k])
            sizes[big] -= 1
    perm = [int(i) for i in rng.permutation(available)]
    out: dict[str, list[int]] = {}
    at = 0
    for k in names:
        block = perm[at : at + sizes[k]]
        at += sizes[k]
        out[k] = [block[j % len(block)] for j in range(counts[k])]
    return out


def expert_input(env: MetaWorldEnv, obs: np.ndarray, hidden: bool) -> np.ndarray:
    """What the scripted expert reads: the observation, with the true goal put back at obs[36:39] when the reward
    model's observation hides it (the goal-observable observation of the same state)."""
    seen = obs.astype(np.float64)
    if hidden:
        seen[36:39] = env._env._target_pos
    return seen


def reset_to(env: MetaWorldEnv, placement: int | None) -> np.ndarray:
    """Reset ``env`` to MT1's fixed ``placement`` (goal-observable), or to a fresh draw (``None``: goal-hidden)."""
    if placement is None:
        return env.reset()[0]
    env._env.set_task(env._tasks[placement])
    obs, _ = env._env.reset()
    env._steps = 0
    return obs.astype(np.float32)


def rollout(
    env: MetaWorldEnv,
    policy,
    level: Level,
    length: int,
    rng: np.random.Generator,
    hidden: bool,
    placement: int | None = None,
) -> tuple[np.ndarray, ...]:
    """One trajectory of ``length`` steps under ``level`` (obs, act, reward, success) from ``placement``."""
    obs = reset_to(env, placement)
    a_dim = env.act_dim
    out_o = np.zeros((length, env.obs_dim), np.float32)
    out_a = np.zeros((length, a_dim), np.float32)
    out_r = np.zeros(length, np.float32)
    out_s = np.zeros(length, np.float32)
    for t in range(length):
        seen = expert_input(env, obs, hidden)
        a = np.asarray(policy.get_action(seen), dtype=np.float64) + level.noise * rng.standard_normal(a_dim)
        if level.random > 0 and rng.random() < level.random:
            a = rng.uniform(-1.0, 1.0, a_dim)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        out_o[t], out_a[t] = obs, a
        obs, r, _, _, info = env.step(a)
        out_r[t], out_s[t] = r, info["success"]
    return out_o, out_a, out_r, out_s


def generate(spec: DataSpec) -> BenchData:
    """Roll out every trajectory of ``spec`` (train: levels in turn; test likewise; then the policy's k), each split
    from its own placements (:func:`placements`; goal-hidden: fresh continuous draws)."""
    import warnings

    import metaworld.policies

    spec.check()
    env = MetaWorldEnv(spec.task, seed=spec.seed, obs_mode=spec.obs_mode)
    if spec.episode_length > env.max_episode_steps:
        raise ValueError(f"episode_length {spec.episode_length} exceeds the env's {env.max_episode_steps} steps")
    policy = getattr(metaworld.policies, POLICIES[spec.task])()
    rng = np.random.default_rng([spec.seed, 19])
    hidden = spec.obs_mode == "goal-hidden"
    plan: list[tuple[int, int]] = []
    for split, count in (("train", spec.per_level), ("test", spec.test_per_level)):
        plan += [(li, SPLITS[split]) for li in range(len(LEVELS)) for _ in range(count)]
    plan += [(LEVEL_NAMES.index(spec.ad_level), SPLITS["policy"])] * spec.k
    counts = {name: sum(1 for _, sp in plan if sp == code) for name, code in SPLITS.items()}
    where = placements(counts, len(env._tasks), np.random.default_rng([spec.seed, 19, 2]))
    nth = dict.fromkeys(SPLITS.values(), 0)
    parts = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the scripted policies warn about clipped gains
        for li, sp in plan:
            name = next(k for k, v in SPLITS.items() if v == sp)
            at = None if hidden else where[name][nth[sp]]
            nth[sp] += 1
            parts.append(rollout(env, policy, LEVELS[li], spec.episode_length, rng, hidden, at))
    env.close()
    o, a, r, s = (np.stack(x) for x in zip(*parts, strict=True))
    levels = np.array([li for li, _ in plan], np.int64)
    splits = np.array([sp for _, sp in plan], np.int64)
    return BenchData(o, a, r, s, levels, splits)


def load_or_generate(spec: DataSpec, cache: Path | None) -> tuple[BenchData, bool]:
    """The data of ``spec`` from ``cache`` (an npz named by :meth:`DataSpec.key`), generated and written there when
    absent; returns (data, whether it came from the cache). ``cache=None`` always generates."""
    path = None if cache is None else cache / f"{spec.key()}.npz"
    if path is not None and path.is_file():
        with np.load(path) as z:
            return BenchData(*(z[k] for k in ("obs", "act", "reward", "success", "level", "split"))), True
    data = generate(spec)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **asdict(data))
        tmp.replace(path)  # a killed run never leaves a half-written cache file under the real name
    return data, False
