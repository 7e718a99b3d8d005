"""Reward-learning losses as pure functions of tensors, each with the paper's equation number.

Shapes carry a leading ensemble axis E where the reward model is an ensemble; every loss returns one value per
member ([E]); the caller sums over members (each member is trained on its own minibatch, as in B-Pref).
Label convention (trainer/teachers.py): ``y`` is the probability that the SECOND segment is preferred.
"""

from __future__ import annotations

from collections.abc import Sequence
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


def surf_pseudo_labels(ret0: torch.Tensor, ret1: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """SURF's pseudo-labels (Park et al. 2022; Table 4: tau = 0.95) for unlabelled pairs, from each member's own
    prediction P = softmax(ret0, ret1) (Eq. 2): the label is its argmax (1 = the second segment; a tie goes to the
    first), kept (mask 1) when that probability is >= ``tau``. No gradient flows through either output.

    ret0, ret1: [..., B] summed predicted rewards -> (y [..., B] in {0, 1}, mask [..., B] in {0, 1}).
    """
    with torch.no_grad():
        confidence, label = F.softmax(preference_logits(ret0, ret1), dim=-1).max(-1)
        return label.to(ret0.dtype), (confidence >= tau).to(ret0.dtype)


def masked_cross_entropy(ret0: torch.Tensor, ret1: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """SURF's semi-supervised term: Eq. 1 per pair against the pseudo-labels ``y``, times ``mask``, averaged over
    ALL B pairs (a masked pair counts as zero in the mean, it is not dropped from the denominator).

    ret0, ret1, y, mask: [..., B] -> [...].
    """
    logp = F.log_softmax(preference_logits(ret0, ret1), dim=-1)
    ce = -((1.0 - y) * logp[..., 0] + y * logp[..., 1])
    return (ce * mask).mean(-1)


def forward_dynamics_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 10: MSE(y, s_{t+1}), the squared error averaged over the B samples and the D target dimensions.

    pred, target: [..., B, D] -> [...]. Rdynamics' head predicts the next state; BISIM's head the next embedding.
    """
    return (pred - target).pow(2).mean((-2, -1))


def state_distance_targets(s_i: torch.Tensor, s_j: torch.Tensor) -> torch.Tensor:
    """F.2 (L2EmbeddingLoss): the targets d_y = ||s_j - s_i||^2 that replace |j - i| in Eq. 7. [..., D] -> [...]."""
    return (s_j - s_i).pow(2).sum(-1)


def bisimulation_loss(
    z_i: torch.Tensor,
    z_j: torch.Tensor,
    r_i: torch.Tensor,
    r_j: torch.Tensor,
    next_i: torch.Tensor,
    next_j: torch.Tensor,
    gamma: float = 0.99,
) -> torch.Tensor:
    """Eq. 11: E[(||z_i - z_j||_1 - |r_i - r_j| - gamma ||z'_i - z'_j||_2)^2] over the B pairs.

    z_i, z_j: [..., B, D] embeddings; r_i, r_j: [..., B] predicted rewards; next_i, next_j: [..., B, D] predicted
    next embeddings. The bisimulation target |r_i - r_j| + gamma ||z'_i - z'_j|| is held fixed (no gradient), as in
    Kemertas & Aumentado-Armstrong's (and DBC's) update: only the embedding distance moves towards it. -> [...].
    """
    target = ((r_i - r_j).abs() + gamma * (next_i - next_j).norm(dim=-1)).detach()
    return ((z_i - z_j).abs().sum(-1) - target).pow(2).mean(-1)


def preference_centroids(
    r0: torch.Tensor, r1: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assumption G.1 over a labelled minibatch: the preferred segment of each pair joins set g, the other set b;
    returns the centroids E_g[R(tau_g)], E_b[R(tau_b)] of the per-step reward vectors R(tau) and whether the
    minibatch had any strict label. Equal labels (y = 0.5) prefer neither segment and are left out of both sets.

    r0, r1: [..., K, H] per-step predicted rewards; y: [..., K] -> (mu_g [..., H], mu_b [..., H], valid [...]).
    """
    second = (y > 0.5).unsqueeze(-1)
    w = (y != 0.5).to(r0.dtype).unsqueeze(-1)  # [..., K, 1]
    count = w.sum(-2)  # [..., 1]
    good = torch.where(second, r1, r0)
    bad = torch.where(second, r0, r1)
    mu_g = (w * good).sum(-2) / count.clamp_min(1.0)
    mu_b = (w * bad).sum(-2) / count.clamp_min(1.0)
    return mu_g, mu_b, (count.squeeze(-1) > 0).to(r0.dtype)


def triplet_pseudo_labels(anchor: torch.Tensor, mu_g: torch.Tensor, mu_b: torch.Tensor) -> torch.Tensor:
    """Eq. 12: an unlabelled segment is labelled g when its reward vector R(tau) is strictly closer (L2) to the g
    centroid than to the b centroid, b otherwise (ties go to b).

    anchor: [..., A, H]; mu_g, mu_b: [..., H] -> bool [..., A] (True = g). No gradient.
    """
    with torch.no_grad():
        d_g = (anchor - mu_g.unsqueeze(-2)).norm(dim=-1)
        d_b = (anchor - mu_b.unsqueeze(-2)).norm(dim=-1)
        return d_g < d_b


def triplet_loss(anchor: torch.Tensor, mu_g: torch.Tensor, mu_b: torch.Tensor, margin: float) -> torch.Tensor:
    """Eq. 13 with Eq. 12's pseudo-labels: mean over the A anchors of
    max(0, ||R(tau) - E_y[R(tau_y)]||^2 - ||R(tau) - E_{1-y}[R(tau_{1-y})]||^2 + m), where y is the anchor's own
    set (positive) and 1 - y the other (negative).

    anchor: [..., A, H]; mu_g, mu_b: [..., H] -> [...].
    """
    is_g = triplet_pseudo_labels(anchor, mu_g, mu_b).unsqueeze(-1)
    mu_g, mu_b = mu_g.unsqueeze(-2), mu_b.unsqueeze(-2)
    positive = torch.where(is_g, mu_g, mu_b)
    negative = torch.where(is_g, mu_b, mu_g)
    d_pos = (anchor - positive).pow(2).sum(-1)
    d_neg = (anchor - negative).pow(2).sum(-1)
    return F.relu(d_pos - d_neg + margin).mean(-1)


def reward_objective(ce: torch.Tensor, weighted_aux: Sequence[tuple[float, torch.Tensor]] = ()) -> torch.Tensor:
    """Eq. 8: L_reward = lambda_CE L_CE(D_h) + sum of lambda_aux L_aux, with lambda_CE = 1 and each auxiliary term's
    weight (ADLoss: lambda_ad = 20, Table 5). Every baseline combines its term with the cross-entropy this way."""
    total = ce
    for weight, loss in weighted_aux:
        total = total + weight * loss
    return total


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
