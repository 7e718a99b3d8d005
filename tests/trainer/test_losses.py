"""Hand-computed values for every reward-learning loss (trainer/losses.py)."""

import math

import numpy as np
import pytest
import torch

from trainer.losses import (
    action_distance_dataset,
    action_distance_loss,
    bradley_terry_cross_entropy,
    preference_accuracy,
    reward_objective,
)


def test_bradley_terry_cross_entropy_by_hand():
    # returns (1, 0): P[s0 > s1] = e/(e+1) -> -log = log(1 + e^-1) = 0.313262; P[s1 > s0] -> log(1 + e) = 1.313262
    r0 = torch.tensor([1.0, 1.0, 1.0])
    r1 = torch.tensor([0.0, 0.0, 0.0])
    a, b = math.log(1 + math.exp(-1)), math.log(1 + math.exp(1))
    assert bradley_terry_cross_entropy(r0, r1, torch.tensor([0.0, 0.0, 0.0])).item() == pytest.approx(a, abs=1e-6)
    assert bradley_terry_cross_entropy(r0, r1, torch.tensor([1.0, 1.0, 1.0])).item() == pytest.approx(b, abs=1e-6)
    # y = 0.5 is the mean of the two; a batch [0, 1, 0.5] averages all three: (a + b + (a + b)/2) / 3 = (a+b)/2
    y = torch.tensor([0.0, 1.0, 0.5])
    assert bradley_terry_cross_entropy(r0, r1, y).item() == pytest.approx((a + b) / 2, abs=1e-6)


def test_cross_entropy_is_per_member():
    r0 = torch.tensor([[2.0, 0.0], [0.0, 0.0]])  # [E=2, B=2]
    r1 = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    y = torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    out = bradley_terry_cross_entropy(r0, r1, y)
    # member 0: (log(1+e^-2) + log 2) / 2 ; member 1: log 2
    assert out.shape == (2,)
    assert out[0].item() == pytest.approx((math.log(1 + math.exp(-2)) + math.log(2)) / 2, abs=1e-6)
    assert out[1].item() == pytest.approx(math.log(2), abs=1e-6)


def test_preference_accuracy_ignores_equal_labels():
    r0 = torch.tensor([1.0, 0.0, 3.0, 0.0])
    r1 = torch.tensor([0.0, 2.0, 4.0, 5.0])
    y = torch.tensor([0.0, 1.0, 0.0, 0.5])  # right, right, wrong, (equal: not counted)
    assert preference_accuracy(r0, r1, y).item() == pytest.approx(2 / 3)


def test_action_distance_loss_equation_7_by_hand():
    # pair 1: ||(0,0)-(3,4)||^2 = 25, d_y = 20 -> (25-20)^2 = 25; pair 2: ||(1,1)-(1,2)||^2 = 1, d_y = 3 -> 4
    ei = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    ej = torch.tensor([[3.0, 4.0], [1.0, 2.0]])
    d = torch.tensor([20.0, 3.0])
    assert action_distance_loss(ei, ej, d).item() == pytest.approx((25 + 4) / 2)


def test_reward_objective_equation_8():
    ce, ad = torch.tensor(0.5), torch.tensor(2.0)
    assert reward_objective(ce, [(20.0, ad)]).item() == pytest.approx(0.5 + 40.0)
    assert reward_objective(ce).item() == pytest.approx(0.5)


def test_action_distance_dataset_algorithm_2():
    ds = action_distance_dataset(n_traj=2, length=4)
    # every i < j in a 4-step trajectory: (0,1) (0,2) (0,3) (1,2) (1,3) (2,3) -> 6 pairs, targets j - i
    assert len(ds.target) == 2 * 6
    np.testing.assert_array_equal(ds.target[:6], [1, 2, 3, 1, 2, 1])
    np.testing.assert_array_equal(ds.traj, [0] * 6 + [1] * 6)
    assert np.all(ds.i < ds.j)
    # the paper's k = 5 trajectories of 500 steps
    assert len(action_distance_dataset(5, 500).target) == 5 * 500 * 499 // 2
