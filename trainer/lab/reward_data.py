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

DMC (``quadruped-lift-front-right-leg``, :class:`DMCDataSpec`) has no scripted expert: the command first trains SAC
on the true reward (:func:`train_sac`: ``trainer/sac.py``, the env wrapper and the replay buffer of online runs,
one update per env step after random seed steps) and keeps its actor at a few step counts (:class:`SACDataSpec`,
cached as one ``.pt`` named by a hash of everything that determines it). The behaviour levels (:func:`dmc_levels`)
are those checkpoints' stochastic policies, latest first, the latest with 50% random actions, and random actions;
the action-distance policy is the latest checkpoint. Every reset draws a new heading from the env's generator
(seeded from the data seed), and the policies sample their actions, so no two trajectories repeat. Success is the
task's own (``trainer/envs.py``: the front-right toe at 0.25 m or higher with the torso upright), the flag online
evaluation counts.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from trainer.envs import DMC_TASKS, METAWORLD_TASKS, MetaWorldEnv, make_env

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
            known = ", ".join((*POLICIES, *DMC_TASKS))
            raise ValueError(f"reward bench task must be one of {known}, got {self.task!r}")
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


def load_or_generate(
    spec: DataSpec | DMCDataSpec, cache: Path | None, log: TextIO | None = None
) -> tuple[BenchData, bool]:
    """The data of ``spec`` from ``cache`` (an npz named by its ``key()``), generated and written there when
    absent; returns (data, whether it came from the cache). ``cache=None`` always generates (a DMC spec then also
    trains its SAC run afresh). ``log``: where a DMC spec's SAC run prints its progress."""
    path = None if cache is None else cache / f"{spec.key()}.npz"
    if path is not None and path.is_file():
        with np.load(path) as z:
            return BenchData(*(z[k] for k in ("obs", "act", "reward", "success", "level", "split"))), True
    data = generate(spec) if isinstance(spec, DataSpec) else generate_dmc(spec, cache, log)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")  # one per writer
        np.savez_compressed(tmp, **asdict(data))
        tmp.replace(path)  # a killed run never leaves a half-written cache file under the real name
    return data, False


def level_returns(data: BenchData, names: tuple[str, ...]) -> dict[str, float]:
    """Mean true return of each behaviour level's trajectories (training and held-out), by level name."""
    keep = data.split != SPLITS["policy"]
    out = {}
    for li, name in enumerate(names):
        m = keep & (data.level == li)
        if m.any():
            out[name] = float(data.reward[m].sum(1).mean())
    return out


def level_success(data: BenchData, names: tuple[str, ...]) -> dict[str, float]:
    """Fraction of each level's trajectories (training and held-out) that reach success at some step."""
    keep = data.split != SPLITS["policy"]
    out = {}
    for li, name in enumerate(names):
        m = keep & (data.level == li)
        if m.any():
            out[name] = float((data.success[m].max(1) > 0).mean())
    return out


# ---------------------------------------------------------------------------------------------------------------
# DMC: graded trajectories from checkpoints of a SAC run on the true reward
# ---------------------------------------------------------------------------------------------------------------


def dmc_episode_steps() -> int:
    """Steps per episode of the DMC quadruped env (its time limit over its control time step), without building one."""
    from dm_control.suite import quadruped

    from trainer.envs import DMCQuadrupedLiftEnv

    return round(DMCQuadrupedLiftEnv.time_limit_s / quadruped._CONTROL_TIMESTEP)


@dataclass(frozen=True)
class SACDataSpec:
    """The SAC run on a DMC task's true reward whose actors make the reward bench's graded trajectories: actor and
    critic ``depth`` x ``hidden``, minibatch ``batch_size``, Adam ``lr``, ``seed_steps`` uniform random actions,
    then one update per env step, the actor kept after each of ``checkpoints`` env steps (the last ends the run).
    Smaller and shorter than the paper's DMC agent (2 x 1024, 1M steps): the bench needs graded behaviour, not a
    solved task. Its hash names the cache file; one run serves every seed of the bench."""

    task: str
    checkpoints: tuple[int, ...] = (2500, 5000, 10000, 20000)
    seed: int = 0
    seed_steps: int = 1000
    hidden: int = 256
    depth: int = 3
    batch_size: int = 512
    lr: float = 3e-4
    init: str = "orthogonal"

    def check(self) -> None:
        """Refuse settings the run cannot use, naming the reward bench's option. The first update comes once the
        seed steps are over and the first episode has ended (rows get their reward at episode ends), so at most
        the first checkpoint may come before it: two untrained checkpoints would be one policy under two names."""
        if self.task not in DMC_TASKS:
            raise ValueError(f"a SAC data run needs a DMC task ({', '.join(DMC_TASKS)}), got {self.task!r}")
        c = list(self.checkpoints)
        if not c or any(v <= 0 for v in c) or c != sorted(set(c)):
            raise ValueError(f"--dmc-sac-checkpoints must be positive and strictly increasing, got {self.checkpoints}")
        if not 0 < self.seed_steps < c[-1]:
            raise ValueError(
                f"--dmc-sac-seed-steps must be in (0, {c[-1]}) (the last of --dmc-sac-checkpoints), got "
                f"{self.seed_steps}"
            )
        for name in ("hidden", "depth", "batch_size"):
            if getattr(self, name) <= 0:
                option = "--dmc-sac-batch" if name == "batch_size" else f"--dmc-sac-{name}"
                raise ValueError(f"{option} must be positive, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"--dmc-sac-lr must be positive, got {self.lr}")
        first = self.first_update
        untrained = [v for v in c if v <= first]
        if len(untrained) > 1 or untrained == c:
            raise ValueError(
                f"--dmc-sac-checkpoints {','.join(map(str, c))}: the SAC run's first update is at env step "
                f"{first + 1} (after the {self.seed_steps} --dmc-sac-seed-steps and the first "
                f"{dmc_episode_steps()}-step episode), so checkpoints {', '.join(map(str, untrained))} would all be "
                f"its initial actor; at most the first checkpoint may be {first} or less, and the last must be more"
            )

    @property
    def first_update(self) -> int:
        """Env steps done before the run's first SAC update (which comes with step ``first_update + 1``)."""
        return max(self.seed_steps, dmc_episode_steps())

    @property
    def steps(self) -> int:
        return self.checkpoints[-1]

    def key(self) -> str:
        blob = json.dumps({**asdict(self), "v": 1}, sort_keys=True)
        return f"sac-{self.task}-s{self.seed}-{hashlib.sha256(blob.encode()).hexdigest()[:10]}"


@dataclass(frozen=True)
class PolicyLevel:
    """A DMC behaviour: the stochastic policy of the SAC actor kept at env step ``checkpoint`` (None: no policy),
    its action replaced with probability ``random`` by a uniform action in [-1, 1]^A."""

    name: str
    checkpoint: int | None
    random: float


def dmc_levels(sac: SACDataSpec) -> tuple[PolicyLevel, ...]:
    """The checkpoints' policies from the latest to the earliest, the latest with 50% random actions, random."""
    last = sac.checkpoints[-1]
    own = tuple(PolicyLevel(f"sac-{c}", c, 0.0) for c in reversed(sac.checkpoints))
    return (*own, PolicyLevel(f"sac-{last}-mix-0.5", last, 0.5), PolicyLevel("random", None, 1.0))


@dataclass(frozen=True)
class DMCDataSpec:
    """One (DMC task, seed) data set: ``per_level`` training and ``test_per_level`` held-out trajectories of
    ``episode_length`` steps per :func:`dmc_levels` level, and ``k`` rollouts of the action-distance policy (the
    latest checkpoint's). Its hash, which includes the SAC run's, names the cache file."""

    task: str
    seed: int
    sac: SACDataSpec = field(default_factory=lambda: SACDataSpec("quadruped-lift-front-right-leg"))
    episode_length: int = 250
    per_level: int = 3
    test_per_level: int = 2
    k: int = 5

    @property
    def levels(self) -> tuple[PolicyLevel, ...]:
        return dmc_levels(self.sac)

    @property
    def ad_level(self) -> str:
        return self.levels[0].name

    def check(self) -> None:
        if self.task not in DMC_TASKS or self.sac.task != self.task:
            raise ValueError(f"DMC reward bench task must be one of {', '.join(DMC_TASKS)}, got {self.task!r}")
        self.sac.check()
        options = {"k": "--ad-window"}
        for name in ("episode_length", "per_level", "test_per_level", "k"):
            if getattr(self, name) <= 0:
                option = options.get(name, f"--{name.replace('_', '-')}")
                raise ValueError(f"{option} must be positive, got {getattr(self, name)}")
        if self.episode_length > dmc_episode_steps():
            raise ValueError(
                f"--episode-length {self.episode_length} exceeds the {self.task} env's {dmc_episode_steps()} steps"
            )

    def key(self) -> str:
        blob = json.dumps({**asdict(self), "levels": [asdict(lv) for lv in self.levels], "v": 1}, sort_keys=True)
        return f"{self.task}-s{self.seed}-{hashlib.sha256(blob.encode()).hexdigest()[:10]}"


def train_sac(spec: SACDataSpec, log: TextIO | None = None, every: int = 1000) -> dict:
    """Train SAC on ``spec.task``'s true reward and return ``{"actors": {step: actor state dict}, "log": {...}}``
    (the log: wall time, env steps/s, the mean return of the last 5 training episodes at each checkpoint). The loop
    is the online trainer's for algo ``sac`` (``trainer/pebble.py``): uniform random actions for the seed steps,
    then the policy's sampled action and one SAC update per env step on minibatches of the replay buffer, whose
    rows get their (true) reward at each episode end. A progress line every ``every`` steps goes to ``log``."""
    import torch

    from trainer.buffer import ReplayBuffer
    from trainer.sac import SAC, SACConfig

    spec.check()
    log = sys.stderr if log is None else log
    torch.manual_seed(spec.seed)
    env = make_env(f"dmc/{spec.task}", seed=spec.seed)
    cfg = SACConfig(hidden=spec.hidden, depth=spec.depth, batch_size=spec.batch_size, lr=spec.lr, init=spec.init)
    agent = SAC(env.obs_dim, env.act_dim, cfg)
    buffer = ReplayBuffer(spec.steps, env.obs_dim, env.act_dim)
    rng = np.random.default_rng(spec.seed)
    sample_gen = torch.Generator().manual_seed(spec.seed + 1)
    actors: dict[int, dict] = {}
    at: dict[str, float] = {}
    returns: list[float] = []
    episode_return = 0.0
    obs, _ = env.reset()
    t0 = time.perf_counter()
    last = (0, t0)
    first_update: int | None = None
    print(
        f"SAC on {spec.task}'s true reward for the reward bench's data ({spec.depth} x {spec.hidden}, batch "
        f"{spec.batch_size}, lr {spec.lr}, {spec.steps} steps, checkpoints at {', '.join(map(str, spec.checkpoints))})",
        file=log,
        flush=True,
    )
    for step in range(spec.steps):
        if step < spec.seed_steps:
            action = rng.uniform(-1.0, 1.0, env.act_dim).astype(np.float32)
        else:
            action = agent.act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, done=terminated)
        episode_return += reward
        obs = next_obs
        if step >= spec.seed_steps and buffer.n_labelled > 0:
            if first_update is None:  # the time left is measured from here: the updates set the pace
                first_update, last = step, (step, time.perf_counter())
            agent.update(buffer.sample(cfg.batch_size, sample_gen))
        if terminated or truncated:
            buffer.label_pending(None)
            returns.append(episode_return)
            episode_return = 0.0
            obs, _ = env.reset()
        done = step + 1
        recent = float(np.mean(returns[-5:])) if returns else float("nan")
        if done in spec.checkpoints:
            actors[done] = {k: v.detach().clone() for k, v in agent.actor.state_dict().items()}
            at[str(done)] = recent
        if done % every == 0 or done == spec.steps:
            now = time.perf_counter()
            rate = (done - last[0]) / max(now - last[1], 1e-9)  # since the last line (or the first update)
            timed = first_update is not None and last[0] >= first_update  # no random-only steps in the rate
            last = (done, now)
            left = f"about {(spec.steps - done) / rate / 60:.1f} min left" if timed else "no updates yet"
            print(
                f"  SAC {spec.task}: step {done}/{spec.steps}, {rate:.1f} env steps/s, mean return of the last 5 "
                f"episodes {recent:.1f}; {left}",
                file=log,
                flush=True,
            )
    env.close()
    wall = time.perf_counter() - t0
    info = {"wall_s": round(wall, 1), "steps_per_s": round(spec.steps / wall, 2), "train_return_at": at}
    return {"actors": actors, "log": info}


def load_or_train_sac(spec: SACDataSpec, cache: Path | None, log: TextIO | None = None) -> tuple[dict, bool]:
    """:func:`train_sac`'s result from ``cache`` (``<key>.pt``), trained and written there (atomically, from a
    temporary file of this process's own) when absent; returns (result, whether it came from the cache). Processes
    sharing ``cache`` train a run once: the others wait on its lock file (``<key>.lock``), then read the result."""
    import torch

    if cache is None:
        return train_sac(spec, log), False
    path = cache / f"{spec.key()}.pt"
    if path.is_file():
        return torch.load(path, weights_only=True), True
    cache.mkdir(parents=True, exist_ok=True)
    with (cache / f"{spec.key()}.lock").open("a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(
                f"SAC on {spec.task}: another process trains this run; waiting for it",
                file=log or sys.stderr,
                flush=True,
            )
            fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():  # the other process finished it
            return torch.load(path, weights_only=True), True
        got = train_sac(spec, log)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.pt")  # one per writer
        torch.save({**got, "spec": asdict(spec)}, tmp)
        tmp.replace(path)  # atomic: a reader sees no file or a whole one
    return got, False


def generate_dmc(spec: DMCDataSpec, cache: Path | None, log: TextIO | None = None) -> BenchData:
    """Roll out every trajectory of ``spec`` (train: levels in turn; test likewise; then the policy's k) in the
    task's env seeded from the data seed; each level's policy samples its action from a generator of the data
    seed (tanh of mean + std x N(0, 1), the SAC actor's own distribution)."""
    import torch

    from trainer.sac import Actor, SACConfig

    spec.check()
    sac, _ = load_or_train_sac(spec.sac, cache, log)
    env = make_env(f"dmc/{spec.task}", seed=1_000_003 + spec.seed)
    cfg = SACConfig(hidden=spec.sac.hidden, depth=spec.sac.depth)
    actors = {}
    for step, sd in sac["actors"].items():
        net = Actor(env.obs_dim, env.act_dim, cfg)
        net.load_state_dict(sd)
        actors[int(step)] = net.eval()
    rng = np.random.default_rng([spec.seed, 19, 3])
    levels = spec.levels
    plan: list[tuple[int, int]] = []
    for split, count in (("train", spec.per_level), ("test", spec.test_per_level)):
        plan += [(li, SPLITS[split]) for li in range(len(levels)) for _ in range(count)]
    plan += [(0, SPLITS["policy"])] * spec.k
    a_dim, length = env.act_dim, spec.episode_length
    parts = []
    with torch.no_grad():
        for li, _ in plan:
            level = levels[li]
            actor = actors[level.checkpoint] if level.checkpoint is not None else None
            obs, _ = env.reset()
            out = (
                np.zeros((length, env.obs_dim), np.float32),
                np.zeros((length, a_dim), np.float32),
                np.zeros(length, np.float32),
                np.zeros(length, np.float32),
            )
            for t in range(length):
                if actor is not None:
                    mu, log_std = actor.dist_params(torch.from_numpy(obs).unsqueeze(0))
                    u = mu[0].numpy() + np.exp(log_std[0].numpy()) * rng.standard_normal(a_dim)
                    a = np.tanh(u)
                else:
                    a = rng.uniform(-1.0, 1.0, a_dim)
                if 0 < level.random < 1 and rng.random() < level.random:
                    a = rng.uniform(-1.0, 1.0, a_dim)
                a = np.clip(a, -1.0, 1.0).astype(np.float32)
                out[0][t], out[1][t] = obs, a
                obs, reward, _, _, info = env.step(a)
                out[2][t], out[3][t] = reward, info["success"]
            parts.append(out)
    env.close()
    o, a, r, s = (np.stack(x) for x in zip(*parts, strict=True))
    return BenchData(o, a, r, s, np.array([li for li, _ in plan], np.int64), np.array([sp for _, sp in plan], np.int64))
