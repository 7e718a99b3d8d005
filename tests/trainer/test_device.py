"""--device for the whole learner: SAC, the reward model (ensemble, heads, Adam state) and the auxiliary terms' data
live on the configured device; on a CPU machine --device cpu and --device auto are the same run, for every kind of
auxiliary term. Placement is checked on torch's ``meta`` device (shapes only, no data), which every machine has, so
a missing move shows here without a GPU."""

import numpy as np
import pytest
import torch

import trainer.pebble as pebble
from trainer.aux_terms import (
    ActionDistanceTerm,
    BisimulationTerm,
    ForwardDynamicsTerm,
    L2EmbeddingTerm,
    SemiSupervisedTerm,
    TripletTerm,
)
from trainer.buffer import EpisodeWindow
from trainer.config import torch_device
from trainer.reward_model import LabelledBatch, RewardModel

from .test_pebble import rows, tiny

META = torch.device("meta")


def window(obs_dim: int = 3, act_dim: int = 2, episodes: int = 4, length: int = 20) -> EpisodeWindow:
    rng = np.random.default_rng(0)
    w = EpisodeWindow(8, length, obs_dim, act_dim, state_dim=2, context_dim=1)
    for _ in range(episodes):
        w.begin_episode(np.zeros(1))
        for _ in range(length):
            w.add_step(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), float(rng.normal()), 0.0, np.zeros(2))
        w.end_episode()
    return w


def test_reward_model_lives_on_the_device_given():
    model = RewardModel(3, 2, ensemble=2, hidden=8, device=META)
    head = model.head("dynamics", 3)
    assert model.device == META
    assert {p.device for p in model.net.parameters()} == {META}
    assert {p.device for p in head.parameters()} == {META}
    assert {p.device for g in model.opt.param_groups for p in g["params"]} == {META}
    rewards, emb = model.member_forward(torch.zeros(2, 5, 5))  # a host batch is moved to the model
    assert rewards.device == emb.device == META and tuple(emb.shape) == (2, 5, 8)
    cpu = RewardModel(3, 2, ensemble=2, hidden=8, device=torch_device("auto"))
    assert torch_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert {p.device for p in cpu.net.parameters()} == {torch_device("auto")}


def test_auxiliary_terms_move_their_data_to_the_reward_models_device():
    w = window()
    slots = w.recent_slots(3)
    traj = np.concatenate([w.obs[slots], w.act[slots]], -1)
    model = RewardModel(3, 2, ensemble=2, hidden=8, batch_size=4, device=META)
    x = torch.zeros(2, 4, 6, 5, device=META)
    labelled = LabelledBatch(x, x, torch.zeros(2, 4, device=META))
    gen = torch.Generator().manual_seed(0)
    ad, l2 = ActionDistanceTerm(traj, batch_size=4), L2EmbeddingTerm(traj, 3, batch_size=4)
    dyn, bisim = ForwardDynamicsTerm(traj, 3, batch_size=4), BisimulationTerm(traj, batch_size=4)
    surf = SemiSupervisedTerm(w, 6, pool_pairs=5, mu=1)
    crop = SemiSupervisedTerm(w, 6, pool_pairs=5, mu=1, crop=True)
    tloss = TripletTerm(w, 6, pool_segments=5, batch_size=8)
    for term in (ad, l2, dyn, bisim, surf, crop, tloss):
        loss = term.loss(model, gen, labelled)
        assert loss.device == META and tuple(loss.shape) == (2,), term.name
    for t in (ad.x, ad.traj, ad.i, ad.j, ad.target, l2.x, dyn.data.x, bisim.data.x):
        assert t.device == META
    assert surf.pool.get().device == crop.pool.get().device == tloss.pool.get(gen).device == META


def test_a_run_builds_both_learners_on_the_configured_device(tmp_path, monkeypatch):
    monkeypatch.setattr(pebble, "torch_device", lambda name: META)
    run = pebble.open_run(pebble.resolve(tiny("adloss", tmp_path / "run")), None, None)
    assert run.learner.agent.device == run.learner.model.device == META
    assert {p.device for p in run.learner.model.net.parameters()} == {META}
    assert {p.device for p in run.learner.agent.actor.parameters()} == {META}
    run.learner.env.close()
    run.learner.eval_env.close()


@pytest.mark.parametrize("algo", ["bisim", "surf", "tloss"])
def test_cpu_and_auto_give_identical_metrics_with_every_kind_of_term(algo, tmp_path):
    """adloss is covered by test_pipelined; these add a head (bisim) and unlabelled pools (surf, tloss)."""
    common = dict(steps=1250, feedback_budget=10)
    a = pebble.train(tiny(algo, tmp_path / "cpu", device="cpu", **common))
    b = pebble.train(tiny(algo, tmp_path / "auto", device="auto", **common))
    assert rows(a / "feedback.csv"), "the run never learned a reward"
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()
    assert (a / "feedback.csv").read_text() == (b / "feedback.csv").read_text()
