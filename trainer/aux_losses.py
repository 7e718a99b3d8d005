"""Reward-learning losses as pure functions of tensors, each with the paper's equation number.

Shapes carry a leading ensemble axis E where the reward model is an ensemble; every loss returns one value per
member ([E]); the caller sums over members (each member is trained on its own minibatch, as in B-Pref).
Label convention (trainer/teachers.py): ``y`` is the probability that the SECOND segment is preferred.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F


def preference_logits(ret0: torch.Tensor, ret1: torch.Tensor) -> torch.Tensor:
    """Stack summed predicted rewards of the two segments as logits [..., 2] (Eq. 2 is their softmax)."""
    return torch.stack([ret0, ret1], dim=-1)


def bradley_terry_cross_entropy(ret0: torch.Tensor, ret1: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 1 with P from Eq. 2: -E[(1-y) log P[s0 > s1] + y log P[s1 > s0]], the mean over the last axis.

    ret0, ret1: [..., B] summed predicted rewards of each segment; y: [..., B] in {0, 0.5, 1}.
    """
    logp = F.log_softmax(preference_logits(ret0, ret1), dim=-1)
    return -((1.0 - y) * logp[..., 0] + y * logp[..., 1]).mean(-1)


def preference_accuracy(ret0: torch.Tensor, ret1: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Fraction of non-equal labels whose preferred segment has the higher predicted return, per member."""
    strict = (y != 0.5).to(ret0.dtype)
    correct = ((ret1 > ret0).to(ret0.dtype) == (y > 0.5).to(ret0.dtype)).to(ret0.dtype) * strict
    return correct.sum(-1) / strict.sum(-1).clamp_min(1.0)


def action_distance_loss(emb_i: torch.Tensor, emb_j: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 7: E[(||R_e(s_i, a_i) - R_e(s_j, a_j)||^2 - d_y)^2], the squared embedding distance against d_y.

    emb_i, emb_j: [..., B, D]; target: [..., B] (d_y = |j - i| for ADLoss, ||s_j - s_i||^2 for L2EmbeddingLoss).
    """
    dist2 = (emb_i - emb_j).pow(2).sum(-1)
    return (dist2 - target).pow(2).mean(-1)


def reward_objective(
    ce: torch.Tensor, aux: torch.Tensor | None = None, lambda_ce: float = 1.0, lambda_aux: float = 20.0
) -> torch.Tensor:
    """Eq. 8: L_reward = lambda_CE L_CE(D_h) + lambda_ad L_ad(D_ad) (lambda_ad = 20, Table 5)."""
    return lambda_ce * ce if aux is None else lambda_ce * ce + lambda_aux * aux


class ActionDistancePairs(NamedTuple):
    """Algorithm 2's dataset D_ad over trajectories of equal length T: every pair i < j and its target |j - i|."""

    traj: np.ndarray  # [P] index of the trajectory among the k recent ones
    i: np.ndarray  # [P]
    j: np.ndarray  # [P]
    target: np.ndarray  # [P] float32, j - i


def action_distance_dataset(n_traj: int, length: int) -> ActionDistancePairs:
    """All (i, j), i < j, within each of ``n_traj`` trajectories of ``length`` steps (Section 4.4.1): with k = 5
    trajectories of 500 steps that is 5 * 500 * 499 / 2 = 623,750 pairs."""
    i, j = np.triu_indices(length, k=1)
    p = i.shape[0]
    traj = np.repeat(np.arange(n_traj), p)
    i_all, j_all = np.tile(i, n_traj), np.tile(j, n_traj)
    return ActionDistancePairs(traj, i_all, j_all, (j_all - i_all).astype(np.float32))
