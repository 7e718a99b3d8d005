"""Query selection, the buffer and its relabelling, the reward model's training, the SAC update."""

import numpy as np
import pytest
import torch

from trainer.aux_terms import ActionDistanceTerm
from trainer.buffer import EpisodeWindow, ReplayBuffer
from trainer.queries import disagreement_scores, entropy_scores, select_queries, select_top
from trainer.reward_model import PreferenceData, RewardModel
from trainer.sac import SAC, SACConfig


def make_window(episodes=3, T=6, obs_dim=2, act_dim=1):
    w = EpisodeWindow(capacity=4, episode_len=T, obs_dim=obs_dim, act_dim=act_dim, state_dim=3, context_dim=1)
    for e in range(episodes):
        w.begin_episode(np.array([float(e)]))
        for t in range(T):
            w.add_step(np.full(obs_dim, 10 * e + t), np.zeros(act_dim), float(10 * e + t), 0.0, np.full(3, t))
        w.end_episode()
    return w


def test_disagreement_keeps_highest_std_pairs():
    probs = torch.tensor([[0.5, 0.9, 0.1, 0.7], [0.5, 0.1, 0.2, 0.7]])  # population std: 0, 0.4, 0.05, 0
    scores = disagreement_scores(probs)
    np.testing.assert_allclose(scores.numpy(), [0.0, 0.4, 0.05, 0.0], atol=1e-6)
    w = make_window()
    seg = w.gather(np.array([0, 1, 2, 0]), np.array([0, 1, 2, 3]), 2)
    top = select_top(seg, seg, scores, 2)
    np.testing.assert_array_equal(top.seg0.start, [1, 2])  # pairs 1 then 2


def test_entropy_scores_by_hand():
    probs = torch.tensor([[0.5], [0.5]])
    assert entropy_scores(probs).item() == np.float32(np.log(2))


def test_window_segments_and_ring():
    w = make_window(episodes=6)  # capacity 4: episodes 2..5 remain
    assert w.n_complete == 4
    np.testing.assert_array_equal(w.episode_id[w.recent_slots(2)], [4, 5])
    seg = w.sample_segments(50, 3, np.random.default_rng(0))
    assert seg.obs.shape == (50, 3, 2)
    assert set(seg.episode.tolist()) <= {2, 3, 4, 5}
    # obs at step t of episode e is 10 e + t: segments are contiguous and aligned with their rewards
    np.testing.assert_array_equal(seg.obs[:, :, 0], seg.true_reward)
    np.testing.assert_array_equal(seg.obs[:, 0, 0], 10 * seg.episode + seg.start)
    ctx, states = w.states(5, 2, 3)
    assert ctx[0] == 5.0 and states[:, 0].tolist() == [2, 3, 4]


def test_relabelling_replaces_rewards():
    buf = ReplayBuffer(10, obs_dim=2, act_dim=1)
    for i in range(6):
        buf.add(np.array([i, 1.0]), np.array([0.5]), float(i), np.zeros(2), False)
    buf.label_pending(None)
    np.testing.assert_array_equal(buf.reward[:6, 0], np.arange(6))
    buf.relabel(lambda o, a: o.sum(-1) + a.sum(-1))  # i + 1 + 0.5
    np.testing.assert_allclose(buf.reward[:6, 0], np.arange(6) + 1.5)
    buf.add(np.array([9.0, 0.0]), np.array([0.0]), 0.0, np.zeros(2), True)
    assert buf.n_labelled == 6  # the new row is not sampled until labelled
    buf.label_pending(lambda o, a: -o.sum(-1))
    assert buf.reward[6, 0] == -9.0 and buf.not_done[6, 0] == 0.0
    batch = buf.sample(32, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (32, 2) and batch.reward.shape == (32, 1)


def test_reward_model_learns_preferences_and_ad_term_goes_down():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = RewardModel(obs_dim=2, act_dim=1, ensemble=3, hidden=32, depth=3)
    w = make_window(episodes=4, T=10)
    data = PreferenceData(64, 3, 2, 1)
    s0, s1 = w.sample_segments(64, 3, rng), w.sample_segments(64, 3, rng)
    y = (s1.true_reward.sum(1) > s0.true_reward.sum(1)).astype(np.float32)
    data.add(s0, s1, y)
    gen = torch.Generator().manual_seed(0)
    traj = np.concatenate([w.obs[w.recent_slots(2)], w.act[w.recent_slots(2)]], -1) / 40.0
    term = ActionDistanceTerm(traj, weight=1.0, batch_size=64, target="normalized")
    before = term.loss(model, torch.Generator().manual_seed(1)).sum().item()
    stats = model.fit(data, [term], gen, max_epochs=60)
    after = term.loss(model, torch.Generator().manual_seed(1)).sum().item()
    assert stats.accuracy > 0.9
    assert after < before
    # predict is the ensemble mean of tanh outputs
    r = model.predict(torch.zeros(4, 2), torch.zeros(4, 1))
    assert r.shape == (4,) and torch.all(r.abs() <= 1)


def test_select_queries_shapes_and_unknown_method():
    w = make_window()
    model = RewardModel(2, 1, hidden=16)
    q = select_queries("disagreement", w, 5, 3, np.random.default_rng(0), model)
    assert q.seg0.obs.shape == (5, 3, 2) and q.seg1.act.shape == (5, 3, 1)
    try:
        select_queries("best", w, 5, 3, np.random.default_rng(0), model)
    except ValueError as e:
        assert "uniform, disagreement, entropy" in str(e)
    else:
        raise AssertionError("unknown sampling accepted")


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_sac_update_moves_q_towards_target(precision):
    torch.manual_seed(0)
    agent = SAC(3, 2, SACConfig(hidden=32, batch_size=16, precision=precision))
    from trainer.buffer import Batch

    b = Batch(
        torch.randn(16, 3),
        torch.rand(16, 2) * 2 - 1,
        torch.ones(16, 1),
        torch.randn(16, 3),
        torch.zeros(16, 1),
    )
    first = agent.update(b).critic_loss
    for _ in range(200):
        last = agent.update(b).critic_loss
    assert last < first * 0.1  # terminal transitions: Q -> r = 1
    a = agent.act(np.zeros(3))
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)
    # fused twin critics: two independent members
    q, _ = agent.critic(torch.randn(5, 5))
    assert q.shape == (2, 5, 1)
