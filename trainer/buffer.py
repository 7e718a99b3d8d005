"""Replay buffer (preallocated arrays) and the episode window that queries and action distances are drawn from.

Memory: the replay buffer holds only what SAC needs (obs, action, next obs, rewards, not-done) in float32, about
340 bytes per step for Meta-World (1M steps: ~340 MB). Physics states, needed only to re-render queried segments,
live in :class:`EpisodeWindow`, a ring of the last ``capacity`` complete episodes (100, as B-Pref draws queries).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions for a SAC update."""

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor  # [B, 1]
    next_obs: torch.Tensor
    not_done: torch.Tensor  # [B, 1]


class ReplayBuffer:
    """Transitions in preallocated numpy arrays, sampled through zero-copy torch views.

    ``reward`` is what SAC trains on: the true reward (algo ``sac``) or the reward model's prediction (PEBBLE, after
    every relabel). Rows added since the last relabel have no prediction yet; they are labelled in one batch by
    :meth:`label_pending` (at each episode end) and only labelled rows ``[0, n_labelled)`` are sampled, which
    avoids a reward-model forward pass on every env step.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.true_reward = np.zeros((capacity, 1), np.float32)
        self.reward = np.zeros((capacity, 1), np.float32)
        self.not_done = np.ones((capacity, 1), np.float32)
        self._tensors = {k: torch.from_numpy(getattr(self, k)) for k in self._fields}
        self.size = 0
        self.n_labelled = 0

    _fields = ("obs", "next_obs", "act", "true_reward", "reward", "not_done")
    _saved = ("obs", "next_obs", "act", "true_reward", "not_done")

    def add(self, obs: np.ndarray, act: np.ndarray, true_reward: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.size
        if i >= self.capacity:
            raise RuntimeError(f"replay buffer full ({self.capacity} transitions)")
        self.obs[i] = obs
        self.act[i] = act
        self.true_reward[i, 0] = true_reward
        self.next_obs[i] = next_obs
        self.not_done[i, 0] = 0.0 if done else 1.0
        self.size = i + 1

    def label_pending(self, reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None) -> None:
        """Give rows ``[n_labelled, size)`` their training reward: ``reward_fn(obs, act)`` or the true reward."""
        lo, hi = self.n_labelled, self.size
        if hi > lo:
            self._fill(lo, hi, reward_fn)
        self.n_labelled = hi

    def relabel(self, reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None) -> None:
        """Replace every stored training reward (PEBBLE's full-buffer relabelling after a reward update)."""
        self._fill(0, self.size, reward_fn)
        self.n_labelled = self.size

    def _fill(self, lo: int, hi: int, reward_fn, chunk: int = 65536) -> None:
        if reward_fn is None:
            self.reward[lo:hi] = self.true_reward[lo:hi]
            return
        with torch.no_grad():
            for a in range(lo, hi, chunk):
                b = min(a + chunk, hi)
                t = self._tensors
                t["reward"][a:b] = reward_fn(t["obs"][a:b], t["act"][a:b]).reshape(-1, 1)

    def stored_obs(self) -> torch.Tensor:
        """Every stored observation, a zero-copy [size, obs_dim] view (the k-NN state entropy's reference set)."""
        return self._tensors["obs"][: self.size]

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        if self.n_labelled == 0:
            raise RuntimeError("no labelled transitions to sample")
        idx = torch.randint(0, self.n_labelled, (batch_size,), generator=generator)
        t = self._tensors
        return Batch(t["obs"][idx], t["act"][idx], t["reward"][idx], t["next_obs"][idx], t["not_done"][idx])

    # ---- checkpointing: rows are appended to chunk files, so a checkpoint writes only what is new
    def save_new_rows(self, directory: Path, saved_upto: int) -> tuple[int, str | None]:
        """Write rows ``[saved_upto, size)`` to a new chunk file; returns (new saved_upto, file name or None)."""
        if self.size <= saved_upto:
            return saved_upto, None
        name = f"buffer_{saved_upto:09d}_{self.size:09d}.npz"
        tmp = directory / (name + ".tmp.npz")
        np.savez(tmp, **{k: getattr(self, k)[saved_upto : self.size] for k in self._saved})
        tmp.replace(directory / name)
        return self.size, name

    def load_chunks(self, directory: Path, names: list[str]) -> None:
        self.size = 0
        for name in names:
            with np.load(directory / name) as z:
                n = z["obs"].shape[0]
                for k in self._saved:
                    getattr(self, k)[self.size : self.size + n] = z[k]
                self.size += n
        self.n_labelled = 0


class Segments(NamedTuple):
    """A batch of segments of length H: inputs of the reward model, what a teacher judges, and what gets rendered."""

    obs: np.ndarray  # [N, H, obs_dim]
    act: np.ndarray  # [N, H, act_dim]
    true_reward: np.ndarray  # [N, H]
    episode: np.ndarray  # [N] global episode index
    start: np.ndarray  # [N] first step within the episode


class EpisodeWindow:
    """Ring of the last ``capacity`` complete episodes (all of length ``episode_len``), with physics states.

    Slot ``k`` holds episode ``episode_id[k]``; the episode being collected fills slot ``(write % capacity)`` and
    becomes visible only when :meth:`end_episode` is called.
    """

    def __init__(
        self, capacity: int, episode_len: int, obs_dim: int, act_dim: int, state_dim: int, context_dim: int
    ) -> None:
        self.capacity, self.T = capacity, episode_len
        self.obs = np.zeros((capacity, episode_len, obs_dim), np.float32)
        self.act = np.zeros((capacity, episode_len, act_dim), np.float32)
        self.true_reward = np.zeros((capacity, episode_len), np.float32)
        self.success = np.zeros((capacity, episode_len), np.float32)
        self.state = np.zeros((capacity, episode_len, state_dim), np.float64)
        self.context = np.zeros((capacity, context_dim), np.float64)
        self.episode_id = np.full(capacity, -1, np.int64)
        self.n_episodes = 0  # complete episodes ever written
        self._step_in_episode = 0

    _arrays = ("obs", "act", "true_reward", "success", "state", "context", "episode_id")

    @property
    def _slot(self) -> int:
        return self.n_episodes % self.capacity

    def begin_episode(self, context: np.ndarray) -> None:
        self.context[self._slot] = context
        self._step_in_episode = 0

    def add_step(self, obs, act, true_reward: float, success: float, state: np.ndarray) -> None:
        s, t = self._slot, self._step_in_episode
        if t >= self.T:
            raise RuntimeError(f"episode longer than the window's episode length {self.T}")
        self.obs[s, t], self.act[s, t], self.true_reward[s, t] = obs, act, true_reward
        self.success[s, t], self.state[s, t] = success, state
        self._step_in_episode = t + 1

    def end_episode(self) -> None:
        if self._step_in_episode != self.T:
            raise RuntimeError(f"episode ended after {self._step_in_episode} steps; the window needs {self.T}")
        self.episode_id[self._slot] = self.n_episodes
        self.n_episodes += 1

    @property
    def n_complete(self) -> int:
        return min(self.n_episodes, self.capacity)

    def recent_slots(self, k: int) -> np.ndarray:
        """Slots of the ``k`` most recent complete episodes, oldest first."""
        k = min(k, self.n_complete)
        ids = np.arange(self.n_episodes - k, self.n_episodes)
        return ids % self.capacity

    def slot_of(self, episode: np.ndarray) -> np.ndarray:
        slots = np.asarray(episode) % self.capacity
        if np.any(self.episode_id[slots] != episode):
            raise KeyError("episode no longer in the window")
        return slots

    def sample_segments(self, n: int, length: int, rng: np.random.Generator) -> Segments:
        """``n`` segments: an episode uniformly among the complete ones, a uniform start within it."""
        if self.n_complete == 0:
            raise RuntimeError("no complete episode to draw segments from")
        if not 0 < length <= self.T:
            raise ValueError(f"segment length {length} must be in [1, {self.T}]")
        slots = self.recent_slots(self.capacity)[rng.integers(0, self.n_complete, n)]
        starts = rng.integers(0, self.T - length + 1, n)
        return self.gather(slots, starts, length)

    def gather(self, slots: np.ndarray, starts: np.ndarray, length: int) -> Segments:
        t = starts[:, None] + np.arange(length)[None, :]
        s = slots[:, None]
        return Segments(
            self.obs[s, t],
            self.act[s, t],
            self.true_reward[s, t],
            self.episode_id[slots].copy(),
            starts.copy(),
        )

    def states(self, episode: int, start: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """(context, physics states [length, state_dim]) of one segment, for rendering."""
        slot = int(self.slot_of(np.array([episode]))[0])
        return self.context[slot].copy(), self.state[slot, start : start + length].copy()

    def state_dict(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in self._arrays}, "n_episodes": self.n_episodes}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        for k in self._arrays:
            getattr(self, k)[...] = sd[k]
        self.n_episodes = int(sd["n_episodes"])
        self._step_in_episode = 0
