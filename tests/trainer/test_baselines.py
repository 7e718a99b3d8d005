"""The paper's baselines and ablations (docs/baselines.md): hand-computed values for every new loss, each auxiliary
head learning on a fixed batch, heads in checkpoints, every algorithm with every teacher preset, and a tiny real run
of each new algorithm on Meta-World."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import trainer.aux_terms as aux_terms
from tests.trainer.test_pebble import rows
from tests.trainer.test_pebble import tiny as pebble_tiny
from trainer.aux_terms import (
    BisimulationTerm,
    ForwardDynamicsTerm,
    L2EmbeddingTerm,
    PersistentPairPool,
    SemiSupervisedTerm,
    TermState,
    TripletTerm,
    reward_schedule,
    reward_update,
    shared_gradient_norms,
    temporal_crop_masks,
    terms_for,
)
from trainer.buffer import EpisodeWindow
from trainer.config import ALGOS, TrainConfig, resolve
from trainer.losses import (
    action_distance_loss,
    bisimulation_loss,
    forward_dynamics_loss,
    masked_cross_entropy,
    preference_centroids,
    state_distance_targets,
    surf_pseudo_labels,
    triplet_loss,
    triplet_pseudo_labels,
)
from trainer.options import config_from_args
from trainer.pebble import train
from trainer.queries import select_queries, take
from trainer.reward_model import LabelledBatch, PreferenceData, RewardModel
from trainer.teachers import PRESETS, make_teacher


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread in this module (restored after): tiny networks gain nothing from two, and with two a busy
    machine slows a tiny run about six-fold (threads spinning against each other)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ---------------------------------------------------------------------------------------------------------------
# Hand-computed losses
# ---------------------------------------------------------------------------------------------------------------

S3 = 1.0 / (1.0 + math.exp(-3.0))  # sigmoid(3) = 0.952574


def test_surf_pseudo_labels_argmax_and_threshold_by_hand():
    # P[second] = sigmoid(ret1 - ret0):
    #   pair 0: sigmoid(-3) = 0.0474 -> argmax first (y 0), confidence 0.9526 >= 0.95 -> kept
    #   pair 1: sigmoid(3)  = 0.9526 -> y 1, kept
    #   pair 2: sigmoid(0)  = 0.5    -> a tie goes to the first (y 0), confidence 0.5 -> masked
    #   pair 3: sigmoid(.5) = 0.6225 -> y 1, masked
    ret0 = torch.tensor([3.0, 0.0, 1.0, 0.0])
    ret1 = torch.tensor([0.0, 3.0, 1.0, 0.5])
    y, mask = surf_pseudo_labels(ret0, ret1, tau=0.95)
    assert y.tolist() == [0.0, 1.0, 0.0, 1.0]
    assert mask.tolist() == [1.0, 1.0, 0.0, 0.0]
    # tau just above sigmoid(3) masks everything; tau 0.6 keeps pair 3 (0.6225) too
    assert surf_pseudo_labels(ret0, ret1, tau=S3 + 1e-4)[1].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert surf_pseudo_labels(ret0, ret1, tau=0.6)[1].tolist() == [1.0, 1.0, 0.0, 1.0]
    # each member labels by its own prediction: [E=2, B=1] with opposite opinions
    y2, m2 = surf_pseudo_labels(torch.tensor([[4.0], [0.0]]), torch.tensor([[0.0], [4.0]]), tau=0.95)
    assert y2.tolist() == [[0.0], [1.0]] and m2.tolist() == [[1.0], [1.0]]


def test_surf_masked_pairs_count_as_zero_in_the_mean():
    # kept pairs 0 and 1 each cost -log sigmoid(3) = log(1 + e^-3) = 0.048587; pairs 2, 3 are masked (zero),
    # and the mean is over all 4 pairs: 2 x 0.048587 / 4 = 0.024293 (not / 2)
    ret0 = torch.tensor([3.0, 0.0, 1.0, 0.0])
    ret1 = torch.tensor([0.0, 3.0, 1.0, 0.5])
    y, mask = surf_pseudo_labels(ret0, ret1, tau=0.95)
    per_pair = math.log(1 + math.exp(-3))
    assert masked_cross_entropy(ret0, ret1, y, mask).item() == pytest.approx(2 * per_pair / 4, abs=1e-6)
    # the gradient flows through the returns (not the labels). Pair 0 (y 0): d/d ret1 of log(1 + e^(ret1 - ret0))
    # / 4 = sigmoid(-3) / 4; pair 1 (y 1): d/d ret1 of log(1 + e^(ret0 - ret1)) / 4 = -sigmoid(-3) / 4; masked: 0
    r1 = ret1.clone().requires_grad_(True)
    masked_cross_entropy(ret0, r1, y, mask).backward()
    assert r1.grad is not None
    assert r1.grad.tolist() == pytest.approx([(1 - S3) / 4, -(1 - S3) / 4, 0.0, 0.0], abs=1e-6)


def test_forward_dynamics_loss_equation_10_by_hand():
    # squared errors (1-0)^2, (2-0)^2, (0-1)^2, (0-1)^2 = 1, 4, 1, 1 -> mean 7/4
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0]]])  # [E=1, B=2, D=2]
    target = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    out = forward_dynamics_loss(pred, target)
    assert out.shape == (1,) and out.item() == pytest.approx(1.75)


def test_l2_embedding_targets_by_hand():
    # ||(1,2,2) - (0,0,0)||^2 = 9; embeddings (0,0) and (3,0) are 9 apart squared -> Eq. 7 term (9 - 9)^2 = 0;
    # second pair: ||(1,1,1) - (1,1,0)||^2 = 1, embeddings 2 apart squared 4 -> (4 - 1)^2 = 9; mean 9/2
    s_i = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    s_j = torch.tensor([[1.0, 2.0, 2.0], [1.0, 1.0, 1.0]])
    d = state_distance_targets(s_i, s_j)
    assert d.tolist() == [9.0, 1.0]
    ei = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    ej = torch.tensor([[3.0, 0.0], [2.0, 0.0]])
    assert action_distance_loss(ei, ej, d).item() == pytest.approx(4.5)


def test_l2_embedding_term_uses_states_not_actions():
    # obs of trajectory 0 at step t is (t, 0), actions are 100 (ignored): target of pair (i, j) is (j - i)^2
    traj = np.zeros((1, 6, 3), np.float32)
    traj[0, :, 0] = np.arange(6)
    traj[0, :, 2] = 100.0
    term = L2EmbeddingTerm(traj, obs_dim=2, batch_size=8)
    p = torch.arange(term.traj.shape[0]).unsqueeze(0)  # every pair i < j
    xi, xj = term.x[term.traj[p], term.i[p]], term.x[term.traj[p], term.j[p]]
    expected = (term.j[p] - term.i[p]).float() ** 2
    assert torch.equal(term.targets(p, xi, xj), expected)


def test_bisimulation_loss_equation_11_by_hand():
    # pair 0: ||(1,2) - (0,0)||_1 = 3; |0.5 - (-0.5)| = 1; gamma ||(3,4) - (0,0)||_2 = 0.2 x 5 = 1
    #         -> (3 - 1 - 1)^2 = 1
    # pair 1: identical states -> (0 - 0 - 0)^2 = 0;   mean over the 2 pairs = 0.5
    z_i = torch.tensor([[1.0, 2.0], [1.0, 1.0]], requires_grad=True)
    z_j = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    r_i = torch.tensor([0.5, 0.2], requires_grad=True)
    r_j = torch.tensor([-0.5, 0.2])
    n_i = torch.tensor([[3.0, 4.0], [0.0, 0.0]], requires_grad=True)
    n_j = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    out = bisimulation_loss(z_i, z_j, r_i, r_j, n_i, n_j, gamma=0.2)
    assert out.item() == pytest.approx(0.5)
    out.backward()
    # the target is held fixed: only the embedding distance gets a gradient; d/dz_i[0] of (|z|_1 - 2)^2 / 2 = 1
    assert r_i.grad is None and n_i.grad is None
    assert z_i.grad is not None and z_i.grad[0].tolist() == pytest.approx([1.0, 1.0])


def test_triplet_pseudo_labels_and_loss_equations_12_13_by_hand():
    # G.1: y = 1 puts sigma1 in g, y = 0 puts sigma0 in g, y = 0.5 joins neither set
    r0 = torch.tensor([[1.0, 1.0], [0.0, 2.0], [5.0, 5.0]])
    r1 = torch.tensor([[3.0, 3.0], [4.0, 0.0], [9.0, 9.0]])
    y = torch.tensor([1.0, 0.0, 0.5])
    mu_g, mu_b, valid = preference_centroids(r0, r1, y)
    # g = {(3,3), (0,2)} -> (1.5, 2.5);   b = {(1,1), (4,0)} -> (2.5, 0.5)
    assert mu_g.tolist() == [1.5, 2.5] and mu_b.tolist() == [2.5, 0.5] and valid.item() == 1.0
    # Eq. 12: a1 = (1,3): d_g^2 = 0.25 + 0.25 = 0.5, d_b^2 = 2.25 + 6.25 = 8.5 -> g
    #         a2 = (3,0): d_g^2 = 8.5, d_b^2 = 0.5 -> b
    #         a3 = (2,1.5): d_g^2 = 0.25 + 1 = 1.25 = d_b^2 -> a tie is "otherwise": b
    anchors = torch.tensor([[1.0, 3.0], [3.0, 0.0], [2.0, 1.5]])
    assert triplet_pseudo_labels(anchors, mu_g, mu_b).tolist() == [True, False, False]
    # Eq. 13, m = 1: a1 max(0, 0.5 - 8.5 + 1) = 0; a2 the same 0; a3 max(0, 1.25 - 1.25 + 1) = 1 -> mean 1/3
    assert triplet_loss(anchors, mu_g, mu_b, margin=1.0).item() == pytest.approx(1 / 3)
    # m = 10: 2, 2, 10 -> 14/3
    assert triplet_loss(anchors, mu_g, mu_b, margin=10.0).item() == pytest.approx(14 / 3)
    # a minibatch of only equal labels has no sets: not valid
    assert preference_centroids(r0, r1, torch.full((3,), 0.5))[2].item() == 0.0


def test_temporal_crop_masks():
    gen = torch.Generator().manual_seed(0)
    m0, m1 = temporal_crop_masks((500,), stored=20, length=10, crop=5, generator=gen)
    n0, n1 = m0.sum(-1), m1.sum(-1)
    assert torch.equal(n0, n1)  # one crop length per pair
    assert n0.min() == 5 and n0.max() == 15  # uniform in [length - 5, length + 5]
    assert not torch.equal(m0, m1)  # independent starts
    for m in (m0, m1):  # each crop is one contiguous run inside the stored segment
        rises = (torch.diff(m, dim=-1, prepend=torch.zeros(500, 1)) > 0).sum(-1)
        assert torch.all(rises == 1)


# ---------------------------------------------------------------------------------------------------------------
# Terms on a synthetic window: heads learn, checkpoints keep them
# ---------------------------------------------------------------------------------------------------------------


def make_window(episodes=6, T=20, obs_dim=3, act_dim=2, seed=0):
    """Episodes of a linear system s_{t+1} = 0.9 s_t + 0.1 a_t with a positive true reward."""
    rng = np.random.default_rng(seed)
    w = EpisodeWindow(capacity=8, episode_len=T, obs_dim=obs_dim, act_dim=act_dim, state_dim=1, context_dim=1)
    for e in range(episodes):
        w.begin_episode(np.array([float(e)]))
        s = rng.uniform(-1, 1, obs_dim)
        for _ in range(T):
            a = rng.uniform(-1, 1, act_dim)
            w.add_step(s, a, float(2.0 + s[0]), 0.0, np.zeros(1))
            s = 0.9 * s + 0.1 * np.resize(a, obs_dim)
        w.end_episode()
    return w


def recent(w, k=3):
    slots = w.recent_slots(k)
    return np.concatenate([w.obs[slots], w.act[slots]], -1)


def descend(model, loss_fn, steps=60):
    """Adam steps of ``model.opt`` (heads included) on a fixed batch; (first loss, last loss)."""
    first = float(loss_fn().sum().detach())
    for _ in range(steps):
        loss = loss_fn().sum()
        model.opt.zero_grad(set_to_none=True)
        loss.backward()
        model.opt.step()
    return first, float(loss_fn().sum().detach())


def test_rdynamics_head_loss_goes_down_on_a_fixed_batch():
    torch.manual_seed(0)
    w = make_window()
    model = RewardModel(3, 2, ensemble=2, hidden=32, lr=3e-3)
    term = ForwardDynamicsTerm(recent(w), obs_dim=3, batch_size=64)
    first, last = descend(model, lambda: term.loss(model, torch.Generator().manual_seed(1)))
    assert set(model.heads) == {"dynamics"} and model.heads["dynamics"].weight.shape == (2, 32, 3)
    assert len(model.opt.param_groups) == 2  # the head trains with the reward model's Adam
    assert last < 0.3 * first


def test_bisim_next_embedding_head_loss_goes_down_on_a_fixed_batch():
    torch.manual_seed(0)
    w = make_window()
    model = RewardModel(3, 2, ensemble=2, hidden=32, lr=3e-3)
    term = BisimulationTerm(recent(w), batch_size=64, gamma=0.99)
    bisim0, head0 = term.parts(model, torch.Generator().manual_seed(1))
    descend(model, lambda: term.loss(model, torch.Generator().manual_seed(1)))
    bisim1, head1 = term.parts(model, torch.Generator().manual_seed(1))
    assert model.heads["bisim"].weight.shape == (2, 32, 32)  # predicts the next embedding
    assert float(head1.sum().detach()) < 0.5 * float(head0.sum().detach())
    assert float(bisim1.sum().detach()) < float(bisim0.sum().detach())


def test_l2_surf_and_tloss_terms_go_down_on_a_fixed_batch():
    torch.manual_seed(0)
    w = make_window()
    rng = np.random.default_rng(0)
    s0, s1 = w.sample_segments(16, 8, rng), w.sample_segments(16, 8, rng)
    x0 = torch.from_numpy(np.concatenate([s0.obs, s0.act], -1)).expand(2, -1, -1, -1)
    x1 = torch.from_numpy(np.concatenate([s1.obs, s1.act], -1)).expand(2, -1, -1, -1)
    y = torch.from_numpy((s1.true_reward.sum(1) > s0.true_reward.sum(1)).astype(np.float32)).expand(2, -1)
    batch = LabelledBatch(x0, x1, y)
    for term in (
        L2EmbeddingTerm(recent(w), obs_dim=3, batch_size=64),
        TripletTerm(w, 8, 40, batch_size=16, margin=1.0),
        SemiSupervisedTerm(w, 8, 40, mu=4, tau=0.5),  # an untrained model is unsure: keep every pair
    ):
        model = RewardModel(3, 2, ensemble=2, hidden=32, lr=3e-3)
        first, last = descend(model, lambda t=term, m=model: t.loss(m, torch.Generator().manual_seed(1), batch))
        assert last < first, term.name


def test_heads_are_in_the_state_dict_and_resume_exactly(tmp_path):
    torch.manual_seed(0)
    w = make_window()
    dyn, bis = ForwardDynamicsTerm(recent(w), obs_dim=3, batch_size=16), BisimulationTerm(recent(w), batch_size=16)
    model = RewardModel(3, 2, ensemble=2, hidden=16)
    descend(model, lambda: dyn.loss(model, torch.Generator().manual_seed(1)) + bis.loss(model, torch.Generator()), 3)
    torch.save(model.state_dict(), tmp_path / "rm.pt")
    torch.manual_seed(99)  # a different initialisation, overwritten by the load
    other = RewardModel(3, 2, ensemble=2, hidden=16)
    other.load_state_dict(torch.load(tmp_path / "rm.pt", weights_only=False))
    assert list(other.heads) == ["dynamics", "bisim"] and len(other.opt.param_groups) == 3
    for m in (model, other):  # one more identical step on each: identical parameters (Adam moments restored)
        descend(m, lambda m=m: dyn.loss(m, torch.Generator().manual_seed(2)), 1)
    for name in ("dynamics", "bisim"):
        assert torch.equal(model.heads[name].weight, other.heads[name].weight)
    assert all(torch.equal(a, b) for a, b in zip(model.net.parameters(), other.net.parameters(), strict=True))
    # a state without heads (a checkpoint from before heads existed) still loads
    plain = RewardModel(3, 2, ensemble=2, hidden=16)
    sd = plain.state_dict()
    del sd["heads"]
    RewardModel(3, 2, ensemble=2, hidden=16).load_state_dict(sd)


# ---------------------------------------------------------------------------------------------------------------
# Config: the one place (aux_terms), flags, validation
# ---------------------------------------------------------------------------------------------------------------

TERMS = {
    "sac": [],
    "pebble": [],
    "adloss": ["ad"],
    "surf": ["surf"],
    "rdynamics": ["dynamics"],
    "l2embedding": ["l2"],
    "bisim": ["bisim"],
    "tloss": ["tloss"],
    "adloss-tloss": ["ad", "tloss"],
}


def small_cfg(algo, **kw):
    base = dict(
        algo=algo,
        segment_length=8,
        queries_per_session=6,
        reward_batch=8,
        ad_window=3,
        ad_batch=16,
        tloss_batch=8,
        unlabelled_ratio=2,
    )
    base.update(kw)
    return resolve(TrainConfig(**base))


def test_aux_terms_is_the_one_place_and_flags_reach_the_terms():
    assert set(TERMS) == set(ALGOS)
    w = make_window()
    for algo, names in TERMS.items():
        assert [t.name for t in terms_for(small_cfg(algo), w)] == names, algo
    # ablation flags of ADLoss: --lambda-ad, --ad-window, --ad-target, --ad-batch
    (ad,) = terms_for(small_cfg("adloss", lambda_ad=3.0, ad_window=2, ad_target="normalized", ad_batch=5), w)
    assert ad.weight == 3.0 and ad.x.shape[0] == 2 and ad.batch_size == 5
    assert float(ad.target.max()) == 1.0  # (T-1) / (T-1)
    (ad_raw,) = terms_for(small_cfg("adloss"), w)
    assert float(ad_raw.target.max()) == 19.0  # |j - i| up to T - 1
    # baselines' weights and settings
    assert terms_for(small_cfg("rdynamics", lambda_aux=7.0), w)[0].weight == 7.0
    assert terms_for(small_cfg("bisim", bisim_gamma=0.5), w)[0].gamma == 0.5
    surf = terms_for(small_cfg("surf", surf_mu=2, surf_tau=0.9, surf_lambda=0.5, surf_crop=True), w)[0]
    assert (surf.mu, surf.tau, surf.weight, surf.crop, surf.stored) == (2, 0.9, 0.5, True, 18)
    assert surf.pool_pairs == 2 * 6  # --unlabelled-ratio x --queries-per-session
    _, tl = terms_for(small_cfg("adloss-tloss", tloss_margin=2.0, tloss_lambda=0.3, tloss_batch=32), w)
    assert (tl.margin, tl.weight, tl.batch_size) == (2.0, 0.3, 32)
    # --segment-length sets the unlabelled segments' length
    assert terms_for(small_cfg("tloss", segment_length=5), w)[0].pool.length == 5


def test_cli_flags_and_refusals():
    cfg = config_from_args(
        TrainConfig, ["--algo", "surf", "--surf-crop", "--surf-tau", "0.9", "--tloss-batch", "8"], "prefstudy train"
    )
    assert cfg.surf_crop is True and cfg.surf_tau == 0.9 and cfg.tloss_batch == 8
    resolve(cfg)
    for kw, msg in [
        (dict(algo="tloss", tloss_batch=12), "--tloss-batch must be 8, 16 or 32"),
        (dict(algo="surf", surf_tau=1.5), "--surf-tau must be in"),
        (dict(algo="surf", surf_mu=0), "--surf-mu must be positive"),
        (dict(algo="pebble", surf_crop=True), "--surf-crop applies only to --algo surf"),
        (dict(algo="surf", surf_crop=True, segment_length=5), "--surf-crop needs --segment-length > 5"),
        (dict(algo="bisim", lambda_aux=-1.0), "--lambda-aux must be >= 0"),
        (dict(algo="bisim", bisim_gamma=2.0), "--bisim-gamma must be in"),
        (dict(algo="ppo"), "surf, rdynamics, l2embedding, bisim, tloss, adloss-tloss"),
    ]:
        with pytest.raises(ValueError, match=msg):
            resolve(TrainConfig(**kw))


# ---------------------------------------------------------------------------------------------------------------
# Every algorithm with every teacher preset (the reward-learning step, built from the real pieces)
# ---------------------------------------------------------------------------------------------------------------

VARIANTS = [(a, {}) for a in ALGOS if a != "sac"] + [("surf", {"surf_crop": True})]


@pytest.mark.parametrize("teacher", list(PRESETS))
@pytest.mark.parametrize(("algo", "extra"), VARIANTS, ids=[a + ("-crop" if e else "") for a, e in VARIANTS])
def test_every_algo_learns_from_every_teacher(algo, extra, teacher):
    cfg = small_cfg(algo, teacher=teacher, **extra)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    w = make_window()
    model = RewardModel(3, 2, ensemble=2, hidden=16, batch_size=cfg.reward_batch)
    data = PreferenceData(12, cfg.segment_length, 3, 2)
    tch = make_teacher(cfg.teacher, np.random.default_rng(1))
    gen = torch.Generator().manual_seed(2)
    for first in (True, False):  # two sessions, as the loop runs them
        pairs = select_queries("uniform" if first else cfg.sampling, w, 6, cfg.segment_length, rng, model)
        tch.set_margin(float(w.true_reward.sum(1).mean()), cfg.segment_length, w.T)
        answer = tch.label(pairs.seg0.true_reward, pairs.seg1.true_reward)
        keep = np.flatnonzero(answer.answered)
        data.add(take(pairs.seg0, keep), take(pairs.seg1, keep), answer.labels[keep])
        assert data.size > 0
        stats = model.fit(data, terms_for(cfg, w), gen, max_epochs=2)
        assert sorted(stats.aux) == sorted(TERMS[algo])
        assert math.isfinite(stats.ce) and all(math.isfinite(v) for v in stats.aux.values())


# ---------------------------------------------------------------------------------------------------------------
# Tiny real runs on Meta-World (each new algorithm with a different teacher preset)
# ---------------------------------------------------------------------------------------------------------------


def tiny(algo: str, out: Path, **kw) -> TrainConfig:
    """test_pebble's tiny run, with the smallest triplet batch."""
    return pebble_tiny(algo, out, **{"tloss_batch": 8, **kw})


@pytest.fixture
def spy(monkeypatch):
    """Record the terms ``train`` builds at each session and every loss they return."""
    seen: list[tuple[str, float]] = []
    original = aux_terms.terms_for

    def recording(cfg, window, state=None):
        terms = original(cfg, window, state)
        for t in terms:

            def loss(model, generator, labelled=None, _inner=t.loss, _name=t.name):
                out = _inner(model, generator, labelled)
                seen.append((_name, float(out.detach().mean())))
                return out

            t.loss = loss  # type: ignore[method-assign]
        return terms

    monkeypatch.setattr(aux_terms, "terms_for", recording)
    return seen


RUNS = [
    ("surf", "mistake"),
    ("rdynamics", "noisy"),
    ("l2embedding", "skip"),
    ("tloss", "myopic"),
    ("adloss-tloss", "equal"),
]


@pytest.mark.parametrize(("algo", "teacher"), RUNS)
def test_tiny_run_of_each_baseline(algo, teacher, tmp_path, spy):
    run = train(tiny(algo, tmp_path / algo, teacher=teacher))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == algo and cfg["teacher"] == teacher and cfg["surf_mu"] == 4 and cfg["tloss_batch"] == 8
    assert [int(r["step"]) for r in rows(run / "metrics.csv")] == [500, 1000, 1500]
    fb = rows(run / "feedback.csv")
    assert [(int(r["step"]), int(r["queries"])) for r in fb] == [(1000, 5), (1200, 5), (1400, 3)]
    assert all(0 <= float(r["reward_accuracy"]) <= 1 for r in fb)
    # the loop used this algorithm's terms, at every reward-model step, with finite losses
    assert {name for name, _ in spy} == set(TERMS[algo])
    assert all(math.isfinite(v) for _, v in spy)
    if algo == "rdynamics":
        ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
        assert list(ckpt["reward_model"]["heads"]) == ["dynamics"]


def test_tiny_bisim_run_resumes_with_its_head(tmp_path, spy):
    # sessions at 1000, 1200, ..., 1800 (budget 25); the checkpoint at 1500 holds the head and its Adam state,
    # and the run resumed from it learns on (1600, 1800) exactly as the uninterrupted one
    ref = train(tiny("bisim", tmp_path / "ref", steps=2000, feedback_budget=25))
    assert {name for name, _ in spy} == {"bisim"}
    ckpt = torch.load(ref / "checkpoint.pt", weights_only=False)
    assert list(ckpt["reward_model"]["heads"]) == ["bisim"]
    cut = tiny("bisim", tmp_path / "cut", steps=1600, feedback_budget=25)
    train(cut)
    assert torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)["state"]["step"] == 1500
    train(replace(cut, steps=2000, resume=True))
    assert len(rows(ref / "feedback.csv")) == 5
    assert (tmp_path / "cut" / "feedback.csv").read_text() == (ref / "feedback.csv").read_text()
    assert (tmp_path / "cut" / "metrics.csv").read_text() == (ref / "metrics.csv").read_text()


# ---------------------------------------------------------------------------------------------------------------
# Fair baselines: SURF's own schedule and kept pool, gradient norms of Eq. 8's parts, Meta-World observation modes
# ---------------------------------------------------------------------------------------------------------------


def labelled_data(w, n=12, length=8, seed=0):
    """Oracle labels of ``n`` uniform pairs of the synthetic window."""
    rng = np.random.default_rng(seed)
    s0, s1 = w.sample_segments(n, length, rng), w.sample_segments(n, length, rng)
    data = PreferenceData(n, length, 3, 2)
    data.add(s0, s1, (s1.true_reward.sum(1) > s0.true_reward.sum(1)).astype(np.float32))
    return data


def test_surf_runs_its_own_schedule_without_the_accuracy_stop():
    assert reward_schedule(small_cfg("pebble")) == (10, 0.97)
    assert reward_schedule(small_cfg("adloss", reward_epochs=4)) == (4, 0.97)
    assert reward_schedule(small_cfg("surf")) == (20, math.inf)  # reward_update 20 on Meta-World, every epoch
    assert reward_schedule(small_cfg("surf", surf_reward_update=3)) == (3, math.inf)
    w = make_window()
    data = labelled_data(w)
    for algo, expect in (("pebble", lambda e: e < 30), ("surf", lambda e: e == 30)):
        torch.manual_seed(0)
        model = RewardModel(3, 2, ensemble=2, hidden=32, lr=3e-3, batch_size=8)
        cfg = small_cfg(algo, reward_epochs=30, surf_reward_update=30)
        stats = reward_update(cfg, model, data, w, TermState(), torch.Generator().manual_seed(1))
        # 12 pairs whose reward is 2 + s[0]: PEBBLE's 97% stop ends it early, SURF runs all 30 epochs anyway
        assert stats.accuracy > 0.97 and expect(stats.epochs), (algo, stats.epochs)


def test_surf_pool_is_kept_across_sessions_and_drops_the_oldest():
    w = make_window()
    state = TermState()
    cfg = small_cfg("surf", unlabelled_ratio=2, surf_pool_size=20)  # 2 x 6 queries = 12 new pairs a session
    model = RewardModel(3, 2, ensemble=2, hidden=16, batch_size=8)
    gen = torch.Generator().manual_seed(0)
    (t1,) = terms_for(cfg, w, state)
    assert state.surf_pool is t1.pool and t1.pool.size == 0  # drawn at the session's first use
    t1.loss(model, gen)
    t1.loss(model, gen)  # a second step of the same session adds nothing
    first = state.surf_pool.get().clone()
    assert state.surf_pool.size == 12 and state.surf_pool.sessions == 1 and first.shape == (2, 12, 8, 5)
    (t2,) = terms_for(cfg, w, state)
    assert t2.pool is state.surf_pool
    t2.loss(model, gen)
    kept = state.surf_pool.get()
    # 24 pairs exceed the 20 kept: the 4 oldest go, the other 8 of session 1 stay in front of session 2's 12
    assert state.surf_pool.size == 20 and state.surf_pool.sessions == 2
    assert torch.equal(kept[:, :8], first[:, 4:])
    assert not torch.equal(kept[:, 8:20], torch.cat([first, first])[:, :12])  # a fresh draw
    # without a state (tests, tools) a term keeps only its own session's pairs
    (alone,) = terms_for(cfg, w)
    alone.loss(model, gen)
    assert alone.pool.size == 12 and alone.pool is not state.surf_pool
    with pytest.raises(ValueError, match="at least one pair"):
        PersistentPairPool(0, 8)


def test_surf_unlabelled_minibatch_is_mu_times_the_configured_labelled_batch(monkeypatch):
    w = make_window()
    model = RewardModel(3, 2, ensemble=2, hidden=16, batch_size=8)
    (term,) = terms_for(small_cfg("surf", surf_mu=3), w, TermState())
    shapes = []
    original = model.segment_rewards
    monkeypatch.setattr(model, "segment_rewards", lambda x: shapes.append(tuple(x.shape)) or original(x))
    data = labelled_data(w, n=3)  # 3 labelled pairs in the step's minibatch, fewer than the batch of 8
    x0, x1 = torch.from_numpy(data.x0).expand(2, -1, -1, -1), torch.from_numpy(data.x1).expand(2, -1, -1, -1)
    term.loss(model, torch.Generator().manual_seed(0), LabelledBatch(x0, x1, torch.from_numpy(data.y).expand(2, -1)))
    assert shapes == [(2, 24, 8, 5), (2, 24, 8, 5)]  # mu 3 x batch 8 pairs per member, as SURF's reference


class BiasTerm:
    """A hand-made term: ``weight`` x the sum of the first hidden layer's biases (d/d bias = weight everywhere)."""

    name = "bias"

    def __init__(self, weight):
        self.weight = weight

    def loss(self, model, generator, labelled=None):
        return model.net.hidden[0].bias.sum((1, 2))


class OutputTerm(BiasTerm):
    """Reaches only the output layer: no gradient on the shared layers."""

    name = "out"

    def loss(self, model, generator, labelled=None):
        return model.net.head.bias.sum((1, 2))


def test_shared_gradient_norms_by_hand():
    torch.manual_seed(0)
    w = make_window()
    data = labelled_data(w)
    model = RewardModel(3, 2, ensemble=2, hidden=16, batch_size=8)
    before = [p.detach().clone() for p in model.net.parameters()]
    gen = torch.Generator().manual_seed(5)
    state = gen.get_state().clone()
    norms = shared_gradient_norms(model, data, [BiasTerm(3.0), OutputTerm(2.0)], gen)
    # d(3 x sum of 2 x 16 biases)/d bias = 3 each: norm 3 sqrt(32); the output layer is not shared: 0
    assert norms["grad_bias"] == pytest.approx(3.0 * math.sqrt(32))
    assert norms["grad_out"] == 0.0
    assert norms["grad_ce"] > 0
    # measured on the copied generator: the training stream is not advanced, the parameters are not moved
    assert torch.equal(gen.get_state(), state)
    assert all(torch.equal(a, b) for a, b in zip(before, model.net.parameters(), strict=True))
    assert all(p.grad is None for p in model.net.parameters())
    # the cross-entropy part: the same minibatch by hand (each member's first 8 of its permutation)
    g = torch.Generator().set_state(state)
    idx = torch.stack([torch.randperm(12, generator=g)[:8] for _ in range(2)])
    x0, x1, y = (torch.from_numpy(a)[idx] for a in (data.x0, data.x1, data.y))
    r0, r1 = model.predicted_returns(x0), model.predicted_returns(x1)
    ce = -((1 - y) * torch.log_softmax(torch.stack([r0, r1], -1), -1)[..., 0]).sum()
    ce = ce - (y * torch.log_softmax(torch.stack([r0, r1], -1), -1)[..., 1]).sum()
    grads = torch.autograd.grad(ce / 8, [p for layer in model.net.hidden for p in layer.parameters()])
    assert norms["grad_ce"] == pytest.approx(math.sqrt(sum(float(gr.pow(2).sum()) for gr in grads)), rel=1e-5)


def test_reward_update_logs_gradient_norms_of_adloss_raw_and_normalised():
    w = make_window()
    data = labelled_data(w)
    got = {}
    for target in ("raw", "normalized"):
        torch.manual_seed(0)
        model = RewardModel(3, 2, ensemble=2, hidden=16, batch_size=8)
        cfg = small_cfg("adloss", ad_target=target, reward_epochs=1)
        stats = reward_update(cfg, model, data, w, TermState(), torch.Generator().manual_seed(1))
        assert set(stats.aux) == {"ad", "grad_ce", "grad_ad"}
        got[target] = stats.aux
    # raw targets |j - i| up to 19 against normalised ones in (0, 1]: the raw term's gradient is far larger
    assert got["raw"]["grad_ad"] > 10 * got["normalized"]["grad_ad"]


def test_metaworld_observation_modes():
    import metaworld

    from trainer.envs import make_env

    seen = make_env("metaworld/window-open", seed=1)
    hidden = make_env("metaworld/window-open", seed=1, obs_mode="goal-hidden")
    fixed = {tuple(np.round(pickle_rand_vec(t), 6)) for t in metaworld.MT1("window-open-v3", seed=1).train_tasks}
    for _ in range(3):
        o, _ = seen.reset()
        assert np.allclose(o[36:39], seen._env._target_pos, atol=1e-6)  # the goal is observed
        assert tuple(np.round(seen.episode_context(), 6)) in fixed  # one of MT1's 50 variations
        h, _ = hidden.reset()
        assert np.all(h[36:39] == 0) and np.any(hidden._env._target_pos != 0)  # the goal is hidden
        assert tuple(np.round(hidden.episode_context(), 6)) not in fixed  # drawn continuously, not from the 50
        h2, *_ = hidden.step(np.zeros(4, np.float32))
        assert np.all(h2[36:39] == 0)
    # a restore (for rendering) leaves the continuous draw on
    ctx = hidden.episode_context()
    hidden.restore(ctx, hidden.physics_state())
    hidden.reset()
    assert not np.allclose(hidden.episode_context(), ctx)
    with pytest.raises(ValueError, match="goal-observable, goal-hidden"):
        make_env("metaworld/window-open", obs_mode="hidden")
    with pytest.raises(ValueError, match="--metaworld-obs must be one of goal-observable, goal-hidden"):
        resolve(TrainConfig(metaworld_obs="partial"))


def pickle_rand_vec(task) -> np.ndarray:
    import pickle

    return np.asarray(pickle.loads(task.data)["rand_vec"], dtype=np.float64)


def test_tiny_goal_hidden_surf_run_records_its_mode_schedule_and_gradients(tmp_path, spy):
    run = train(tiny("surf", tmp_path / "gh", metaworld_obs="goal-hidden", surf_reward_update=3))
    assert json.loads((run / "config.json").read_text())["metaworld_obs"] == "goal-hidden"
    fb = rows(run / "feedback.csv")
    assert [int(r["epochs"]) for r in fb] == [3, 3, 3]  # SURF's fixed epochs, no accuracy stop
    for r in fb:
        aux = json.loads(r["aux_losses"])
        assert set(aux) == {"surf", "grad_ce", "grad_surf"} and aux["grad_ce"] > 0
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert np.all(ckpt["window"]["obs"][..., 36:39] == 0)


def test_report_says_which_observation_mode_its_runs_used(tmp_path):
    from trainer.lab.report import observation_modes

    for name, cfg in [
        ("a", {"env": "metaworld/window-open", "metaworld_obs": "goal-hidden"}),
        ("b", {"env": "metaworld/door-open", "metaworld_obs": "goal-hidden"}),
        ("c", {"env": "metaworld/door-open"}),  # a config.json from before the option: goal-observable
        ("d", {"env": "dmc/quadruped-lift-front-right-leg"}),  # no goal: not counted
    ]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(cfg))
        (tmp_path / name / "metrics.csv").write_text("step\n")
    assert observation_modes(tmp_path) == "goal-hidden (2 runs), goal-observable (1 runs)"
