"""PEBBLE's unsupervised pre-training reward: the k-NN state entropy of each next state, scaled by a running std."""

from __future__ import annotations

import math

import torch

from trainer.buffer import Batch, ReplayBuffer


def state_entropy_reward(batch: Batch, buffer: ReplayBuffer, k: int, stats: RunningStd) -> torch.Tensor:
    """PEBBLE's intrinsic reward: distance from each next state to its k-th nearest neighbour among all stored
    states (raw observation space), divided by a running std. [B, 1]."""
    full = buffer.stored_obs()
    best = None
    with torch.no_grad():
        for lo in range(0, full.shape[0], 16384):
            d = torch.cdist(batch.next_obs, full[lo : lo + 16384])
            best = d if best is None else torch.cat([best, d], dim=1)
            best = best.topk(min(k + 1, best.shape[1]), dim=1, largest=False).values
    assert best is not None
    knn = best[:, -1:]  # the (k+1)-th smallest: the state itself is at distance 0
    stats.update(knn)
    return knn / stats.std


class RunningStd:
    """Running mean/variance over batches (Chan et al.'s parallel update)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: torch.Tensor) -> None:
        bm, bv, bc = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        delta, tot = bm - self.mean, self.count + bc
        self.mean += delta * bc / tot
        self.var = (self.var * self.count + bv * bc + delta**2 * self.count * bc / tot) / tot
        self.count = tot

    @property
    def std(self) -> float:
        return math.sqrt(self.var) + 1e-8
