"""The auxiliary terms an algorithm adds to the preference cross-entropy (Eq. 8), built from the pure losses in
``losses.py``: ADLoss's action distances (Eq. 7), and the baselines' terms (docs/baselines.md). Each term samples its
own data and returns one loss per ensemble member; :func:`terms_for` is the one place that decides which terms an
algorithm adds."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trainer.buffer import EpisodeWindow
from trainer.config import SURF_CROP, TrainConfig
from trainer.losses import (
    action_distance_dataset,
    action_distance_loss,
    bisimulation_loss,
    bradley_terry_cross_entropy,
    forward_dynamics_loss,
    masked_cross_entropy,
    preference_centroids,
    state_distance_targets,
    surf_pseudo_labels,
    triplet_loss,
)
from trainer.reward_model import AuxTerm, LabelledBatch, PreferenceData, RewardModel, RewardStats


class ActionDistanceTerm:
    """ADLoss's auxiliary term: Eq. 7 over Algorithm 2's dataset from the ``k`` most recent trajectories.

    ``target='raw'`` regresses onto d_y = |j - i| steps as the paper writes it; ``'normalized'`` divides d_y by the
    episode length - 1 so targets lie in (0, 1], on the scale of the cross-entropy.
    """

    name = "ad"

    def __init__(
        self, trajectories: np.ndarray, weight: float = 20.0, batch_size: int = 256, target: str = "raw"
    ) -> None:
        if target not in ("raw", "normalized"):
            raise ValueError(f"ad target must be 'raw' or 'normalized', got {target!r}")
        k, length, _ = trajectories.shape
        self.x = torch.from_numpy(np.ascontiguousarray(trajectories, dtype=np.float32))
        pairs = action_distance_dataset(k, length)
        self.traj = torch.from_numpy(pairs.traj)
        self.i, self.j = torch.from_numpy(pairs.i), torch.from_numpy(pairs.j)
        scale = 1.0 if target == "raw" else 1.0 / (length - 1)
        self.target = torch.from_numpy(pairs.target) * scale
        self.weight, self.batch_size = weight, batch_size

    def targets(self, p: torch.Tensor, xi: torch.Tensor, xj: torch.Tensor) -> torch.Tensor:
        """d_y of the sampled pairs ``p`` [E, B] (whose inputs are ``xi``, ``xj``): here |j - i| (scaled)."""
        return self.target[p]

    def to(self, device: torch.device) -> None:
        """Move the term's data to ``device`` (the reward model's; a no-op where it already is)."""
        if self.x.device != device:
            self.x, self.traj, self.i, self.j, self.target = (
                t.to(device) for t in (self.x, self.traj, self.i, self.j, self.target)
            )

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor:
        self.to(model.device)  # indices are drawn on the CPU generator whatever the device (same draws everywhere)
        p = torch.randint(0, self.traj.shape[0], (model.ensemble, self.batch_size), generator=generator)
        p = p.to(model.device)
        tr = self.traj[p]
        xi, xj = self.x[tr, self.i[p]], self.x[tr, self.j[p]]  # [E, B, in]
        _, ei = model.member_forward(xi)
        _, ej = model.member_forward(xj)
        return action_distance_loss(ei, ej, self.targets(p, xi, xj))


class L2EmbeddingTerm(ActionDistanceTerm):
    """L2EmbeddingLoss (F.2): Eq. 7 over the same pairs as ADLoss (Algorithm 2 on the ``k`` most recent
    trajectories) with targets d_y = ||s_j - s_i||^2, the squared distance of the raw observations (not actions)."""

    name = "l2"

    def __init__(self, trajectories: np.ndarray, obs_dim: int, weight: float = 20.0, batch_size: int = 256) -> None:
        super().__init__(trajectories, weight=weight, batch_size=batch_size, target="raw")
        self.obs_dim = obs_dim

    def targets(self, p: torch.Tensor, xi: torch.Tensor, xj: torch.Tensor) -> torch.Tensor:
        d = self.obs_dim
        return state_distance_targets(xi[..., :d], xj[..., :d])


class _Transitions:
    """Uniform (trajectory, t) draws, t < T - 1, from ``k`` trajectories [k, T, obs+act], with the step after."""

    def __init__(self, trajectories: np.ndarray) -> None:
        k, length, _ = trajectories.shape
        if length < 2:
            raise ValueError("trajectories need at least two steps for next-state targets")
        self.x = torch.from_numpy(np.ascontiguousarray(trajectories, dtype=np.float32))
        self.k, self.length = k, length

    def draw(
        self, shape: tuple[int, int], generator: torch.Generator, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_t, x_{t+1}), each [*shape, obs+act] on ``device`` (where the data moves at its first draw): a step and
        the next step of the same episode. Indices come from the CPU generator whatever the device."""
        if self.x.device != device:
            self.x = self.x.to(device)
        tr = torch.randint(0, self.k, shape, generator=generator).to(device)
        t = torch.randint(0, self.length - 1, shape, generator=generator).to(device)
        return self.x[tr, t], self.x[tr, t + 1]


class ForwardDynamicsTerm:
    """Rdynamics (F.1, Fig. 7): a linear head on the embedding predicts the next state s_{t+1} from R_e(s_t, a_t),
    trained with Eq. 10 (MSE) on steps of the ``k`` most recent trajectories; the next state is the observation at
    t + 1 in the same episode. The gradient reaches the embedding through the head."""

    name = "dynamics"

    def __init__(self, trajectories: np.ndarray, obs_dim: int, weight: float = 20.0, batch_size: int = 256) -> None:
        self.data = _Transitions(trajectories)
        self.obs_dim, self.weight, self.batch_size = obs_dim, weight, batch_size

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor:
        x, x_next = self.data.draw((model.ensemble, self.batch_size), generator, model.device)
        _, z = model.member_forward(x)
        pred = model.head(self.name, self.obs_dim)(z)
        return forward_dynamics_loss(pred, x_next[..., : self.obs_dim])


class BisimulationTerm:
    """BISIM (F.3): Eq. 11 on random pairs of steps of the ``k`` most recent trajectories, with the rewards r_i, r_j
    predicted by the reward model itself (each member its own) and z'_i, z'_j predicted by a linear next-embedding
    head. The head is trained with Eq. 10's MSE towards the embedding of the true next step R_e(s_{t+1}, a_{t+1})
    (held fixed); the term returns Eq. 11 + that MSE, per member."""

    name = "bisim"

    def __init__(
        self, trajectories: np.ndarray, weight: float = 20.0, batch_size: int = 256, gamma: float = 0.99
    ) -> None:
        self.data = _Transitions(trajectories)
        self.weight, self.batch_size, self.gamma = weight, batch_size, gamma

    def parts(self, model: RewardModel, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(Eq. 11 [E], next-embedding MSE [E]) on one draw of pairs."""
        shape = (model.ensemble, self.batch_size)
        xi, xi_next = self.data.draw(shape, generator, model.device)
        xj, xj_next = self.data.draw(shape, generator, model.device)
        r_i, z_i = model.member_forward(xi)
        r_j, z_j = model.member_forward(xj)
        with torch.no_grad():
            _, zi_true = model.member_forward(xi_next)
            _, zj_true = model.member_forward(xj_next)
        head = model.head(self.name, model.hidden)
        zi_pred, zj_pred = head(z_i), head(z_j)
        bisim = bisimulation_loss(z_i, z_j, r_i, r_j, zi_pred, zj_pred, self.gamma)
        transition = 0.5 * (forward_dynamics_loss(zi_pred, zi_true) + forward_dynamics_loss(zj_pred, zj_true))
        return bisim, transition

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor:
        bisim, transition = self.parts(model, generator)
        return bisim + transition


class UnlabelledPool:
    """Unlabelled segments drawn uniformly from the episode window once per feedback session (SURF: 10 x the
    session's queries), lazily at the first use, from a seed taken from the reward generator (so a seed fixes the
    pool and a resumed run draws the same one). :meth:`get` returns [sets, n, length, obs+act]: ``sets = 2`` for
    SURF's pairs, 1 for TLoss's anchors."""

    def __init__(self, window: EpisodeWindow, n: int, length: int, sets: int = 2) -> None:
        if not 0 < length <= window.T:
            raise ValueError(f"unlabelled segments of {length} steps do not fit episodes of {window.T} steps")
        if n <= 0:
            raise ValueError(f"the unlabelled pool needs at least one segment, got {n}")
        self.window, self.n, self.length, self.sets = window, n, length, sets
        self._x: torch.Tensor | None = None

    def get(self, generator: torch.Generator, device: torch.device | None = None) -> torch.Tensor:
        """The pool (drawn at the first call), moved to ``device`` when given (and kept there)."""
        if self._x is None:
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
            rng = np.random.default_rng(seed)
            segs = [self.window.sample_segments(self.n, self.length, rng) for _ in range(self.sets)]
            x = np.stack([np.concatenate([s.obs, s.act], -1) for s in segs])
            self._x = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        if device is not None and self._x.device != device:
            self._x = self._x.to(device)
        return self._x


class PersistentPairPool:
    """SURF's unlabelled pairs, kept across feedback sessions (as SURF's reference keeps its unlabelled buffer): each
    session adds its draw of ``n`` new pairs from the episode window as it is then (uniform, seeded from the reward
    generator at the session's first use), and once more than ``capacity`` are held the oldest are dropped.
    :meth:`get` returns [2, P, length, obs+act], P = the pairs held."""

    def __init__(self, capacity: int, length: int) -> None:
        if capacity <= 0:
            raise ValueError(f"the unlabelled pool needs room for at least one pair, got capacity {capacity}")
        self.capacity, self.length = capacity, length
        self._x: torch.Tensor | None = None
        self.sessions = 0

    @property
    def size(self) -> int:
        return 0 if self._x is None else int(self._x.shape[1])

    def add(self, window: EpisodeWindow, n: int, generator: torch.Generator) -> None:
        new = UnlabelledPool(window, n, self.length).get(generator)  # [2, n, S, in]
        x = new if self._x is None else torch.cat([self._x, new.to(self._x.device)], 1)
        self._x = x[:, -self.capacity :].contiguous()
        self.sessions += 1

    def get(self, device: torch.device | None = None) -> torch.Tensor:
        """The pairs held, moved to ``device`` when given (and kept there)."""
        if self._x is None:
            raise RuntimeError("the unlabelled pool is empty: add a session's pairs first")
        if device is not None and self._x.device != device:
            self._x = self._x.to(device)
        return self._x

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps: the pairs held (on the CPU), the capacity, the segment length, the sessions."""
        x = None if self._x is None else self._x.detach().cpu().clone()
        return {"capacity": self.capacity, "length": self.length, "sessions": self.sessions, "x": x}

    @classmethod
    def from_state_dict(cls, sd: dict[str, Any]) -> PersistentPairPool:
        pool = cls(int(sd["capacity"]), int(sd["length"]))
        pool._x, pool.sessions = sd["x"], int(sd["sessions"])
        return pool


@dataclass
class TermState:
    """What auxiliary terms keep across feedback sessions (terms themselves are rebuilt every session): SURF's
    unlabelled pool. Held by the loop and saved in its checkpoints (:meth:`state_dict`), so a resumed SURF run goes
    on with the pool it had; a checkpoint from before the pool was saved restores none (that run's pool starts
    afresh at its next session, as every resumed run's did then)."""

    surf_pool: PersistentPairPool | None = None

    def state_dict(self) -> dict[str, Any]:
        return {"surf_pool": None if self.surf_pool is None else self.surf_pool.state_dict()}

    def load_state_dict(self, sd: dict[str, Any] | None) -> None:
        """Restore :meth:`state_dict`'s output; ``None`` (an older checkpoint without it) leaves nothing kept."""
        pool = (sd or {}).get("surf_pool")
        self.surf_pool = None if pool is None else PersistentPairPool.from_state_dict(pool)

    def fit_config(self, cfg: TrainConfig) -> None:
        """Check a restored pool against the resumed run's settings: its segments' stored length must be what
        ``--segment-length`` and ``--surf-crop`` give now (else ValueError naming them; nothing is changed), and it
        takes the run's ``--surf-pool-size`` (a smaller one drops the oldest pairs, as the pool does when full)."""
        pool = self.surf_pool
        if pool is None or cfg.algo != "surf":
            return
        stored = cfg.segment_length + (2 * SURF_CROP if cfg.surf_crop else 0)
        if pool.length != stored:
            raise ValueError(
                f"the checkpoint's SURF pool holds {pool.length}-step segments, but --segment-length "
                f"{cfg.segment_length} with --surf-crop {cfg.surf_crop} stores {stored}-step ones: resume with the "
                "settings the run was started with"
            )
        pool.capacity = cfg.surf_pool_size
        if pool._x is not None and pool.size > pool.capacity:
            pool._x = pool._x[:, -pool.capacity :].contiguous()


def temporal_crop_masks(
    shape: tuple[int, ...], stored: int, length: int, crop: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """SURF's temporal crop of a pair as two 0/1 masks [*shape, stored]: one crop length L per pair, uniform in
    [length - crop, length + crop] (at least 1), and an independent start uniform in [0, stored - L] per segment."""
    n_len = torch.randint(max(1, length - crop), length + crop + 1, shape, generator=generator)
    t = torch.arange(stored)
    masks = []
    for _ in range(2):
        start = (torch.rand(shape, generator=generator) * (stored - n_len + 1)).floor().long()
        masks.append(((t >= start.unsqueeze(-1)) & (t < (start + n_len).unsqueeze(-1))).float())
    return masks[0], masks[1]


class SemiSupervisedTerm:
    """SURF's semi-supervised term (Table 4: mu = 4, tau = 0.95, lambda = 1): each step, each member draws mu x b
    unlabelled pairs (b = the configured labelled minibatch size, ``RewardModel.batch_size``, also when fewer labels
    exist, as SURF's reference sizes it) from the :class:`PersistentPairPool` (this session's ``pool_pairs`` new
    pairs added to those kept from earlier sessions), pseudo-labels them by its own prediction (argmax, kept when
    P >= tau) and adds the masked cross-entropy (masked pairs count as zero). Without a ``pool`` the term keeps one
    of its own (only this session's pairs).

    ``crop``: SURF's temporal augmentation on the unlabelled pairs: pool segments are stored ``length + 2 x 5``
    long, pseudo-labels come from the centre ``length`` steps, and the loss is taken on crops of a length in
    [length - 5, length + 5] (one length per pair, an independent start per segment). The labelled pairs are not
    cropped (they are stored at the queried length). The paper ran SURF without it (the default).
    """

    name = "surf"
    CROP = SURF_CROP

    def __init__(
        self,
        window: EpisodeWindow,
        length: int,
        pool_pairs: int,
        weight: float = 1.0,
        mu: int = 4,
        tau: float = 0.95,
        crop: bool = False,
        pool: PersistentPairPool | None = None,
    ) -> None:
        self.length, self.mu, self.tau, self.crop, self.weight = length, mu, tau, crop, weight
        self.stored = length + 2 * self.CROP if crop else length
        if not 0 < self.stored <= window.T:
            raise ValueError(f"unlabelled segments of {self.stored} steps do not fit episodes of {window.T} steps")
        if pool_pairs <= 0:
            raise ValueError(f"the unlabelled pool needs at least one segment, got {pool_pairs}")
        if pool is not None and pool.length != self.stored:
            raise ValueError(
                f"the kept unlabelled pool holds {pool.length}-step segments, this term needs {self.stored}"
            )
        self.window, self.pool_pairs = window, pool_pairs
        self.pool = pool if pool is not None else PersistentPairPool(pool_pairs, self.stored)
        self._added = False

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor:
        if not self._added:  # this session's pairs join the pool at its first use
            self.pool.add(self.window, self.pool_pairs, generator)
            self._added = True
        x = self.pool.get(model.device)  # [2, P, S, in]
        b = model.batch_size
        idx = torch.randint(0, x.shape[1], (model.ensemble, self.mu * b), generator=generator).to(model.device)
        r0, r1 = model.segment_rewards(x[0][idx]), model.segment_rewards(x[1][idx])  # [E, n, S]
        if not self.crop:
            ret0, ret1 = r0.sum(-1), r1.sum(-1)
            y, mask = surf_pseudo_labels(ret0, ret1, self.tau)
            return masked_cross_entropy(ret0, ret1, y, mask)
        c, h = self.CROP, self.length
        y, mask = surf_pseudo_labels(r0[..., c : c + h].sum(-1), r1[..., c : c + h].sum(-1), self.tau)
        m0, m1 = (m.to(model.device) for m in temporal_crop_masks(tuple(y.shape), self.stored, h, c, generator))
        return masked_cross_entropy((r0 * m0).sum(-1), (r1 * m1).sum(-1), y, mask)


class TripletTerm:
    """TLoss (Appendix G): the first ``batch_size`` (8, 16 or 32) labelled pairs of the step's minibatch form the
    good/bad sets (Assumption G.1); as many unlabelled anchor segments from the session's :class:`UnlabelledPool`
    are pseudo-labelled by Eq. 12 and pulled towards their set's centroid by the triplet loss Eq. 13 (margin m).
    R(tau) is the vector of the member's per-step predicted rewards."""

    name = "tloss"

    def __init__(
        self,
        window: EpisodeWindow,
        length: int,
        pool_segments: int,
        weight: float = 1.0,
        batch_size: int = 16,
        margin: float = 1.0,
    ) -> None:
        if batch_size not in (8, 16, 32):
            raise ValueError(f"TLoss batch size must be 8, 16 or 32 (Appendix G), got {batch_size}")
        self.pool = UnlabelledPool(window, pool_segments, length, sets=1)
        self.weight, self.batch_size, self.margin = weight, batch_size, margin

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor:
        if labelled is None:
            raise ValueError("TLoss needs the labelled minibatch")
        k = min(self.batch_size, labelled.y.shape[-1])
        r0 = model.segment_rewards(labelled.x0[:, :k])  # [E, k, H]
        r1 = model.segment_rewards(labelled.x1[:, :k])
        mu_g, mu_b, valid = preference_centroids(r0, r1, labelled.y[:, :k])
        x = self.pool.get(generator, model.device)[0]  # [P, H, in]
        idx = torch.randint(0, x.shape[0], (model.ensemble, k), generator=generator).to(model.device)
        anchors = model.segment_rewards(x[idx])  # [E, k, H]
        return triplet_loss(anchors, mu_g, mu_b, self.margin) * valid


def terms_for(cfg: TrainConfig, window: EpisodeWindow, state: TermState | None = None) -> list[AuxTerm]:
    """The one place that decides which auxiliary terms an algorithm adds to the cross-entropy (Eq. 8); called at
    every feedback session with the episode window as it is then (docs/baselines.md). ``state`` carries what terms
    keep across sessions (SURF's unlabelled pool); without it nothing is kept."""
    slots = window.recent_slots(cfg.ad_window)
    obs_dim = window.obs.shape[-1]

    def recent() -> np.ndarray:  # the k most recent trajectories, obs+act [k, T, in]
        return np.concatenate([window.obs[slots], window.act[slots]], -1)

    def unlabelled() -> int:
        return cfg.unlabelled_ratio * int(cfg.queries_per_session or 1)

    terms: list[AuxTerm] = []
    if cfg.algo in ("adloss", "adloss-tloss"):
        terms.append(ActionDistanceTerm(recent(), weight=cfg.lambda_ad, batch_size=cfg.ad_batch, target=cfg.ad_target))
    if cfg.algo == "l2embedding":
        terms.append(L2EmbeddingTerm(recent(), obs_dim, weight=cfg.lambda_aux, batch_size=cfg.ad_batch))
    if cfg.algo == "rdynamics":
        terms.append(ForwardDynamicsTerm(recent(), obs_dim, weight=cfg.lambda_aux, batch_size=cfg.ad_batch))
    if cfg.algo == "bisim":
        terms.append(BisimulationTerm(recent(), weight=cfg.lambda_aux, batch_size=cfg.ad_batch, gamma=cfg.bisim_gamma))
    if cfg.algo == "surf":
        pool = None
        if state is not None:
            stored = cfg.segment_length + (2 * SURF_CROP if cfg.surf_crop else 0)
            if state.surf_pool is None:
                state.surf_pool = PersistentPairPool(cfg.surf_pool_size, stored)
            pool = state.surf_pool
        terms.append(
            SemiSupervisedTerm(
                window,
                cfg.segment_length,
                unlabelled(),
                weight=cfg.surf_lambda,
                mu=cfg.surf_mu,
                tau=cfg.surf_tau,
                crop=cfg.surf_crop,
                pool=pool,
            )
        )
    if cfg.algo in ("tloss", "adloss-tloss"):
        terms.append(
            TripletTerm(
                window,
                cfg.segment_length,
                unlabelled(),
                weight=cfg.tloss_lambda,
                batch_size=cfg.tloss_batch,
                margin=cfg.tloss_margin,
            )
        )
    return terms


def reward_schedule(cfg: TrainConfig) -> tuple[int, float]:
    """(epochs, stop accuracy) of a feedback session's reward update: SURF runs its own schedule, all of
    ``--surf-reward-update`` epochs with no accuracy stop (SURF's reference, reward_update 20 on Meta-World); every
    other algorithm PEBBLE's: up to ``--reward-epochs``, stopping once an epoch's mean accuracy exceeds 97%."""
    if cfg.algo == "surf":
        return cfg.surf_reward_update, math.inf
    return cfg.reward_epochs, 0.97


def shared_layer_parameters(model: RewardModel) -> list[torch.Tensor]:
    """The layers every term's gradient can reach: the hidden layers up to the embedding (not the reward output
    layer, which only the cross-entropy reaches, nor the heads, which only their term reaches)."""
    return [p for layer in model.net.hidden for p in layer.parameters()]


def shared_gradient_norms(
    model: RewardModel, data: PreferenceData, terms: list[AuxTerm], generator: torch.Generator
) -> dict[str, float]:
    """L2 norms of the gradients on the shared layers of each part of Eq. 8 as it enters the objective, on one
    minibatch drawn like a training step: ``grad_ce`` (the cross-entropy summed over members) and ``grad_<name>``
    (weight x term) for each auxiliary term. ``generator`` is copied, not advanced, so measuring changes no later
    draw; the model's parameters and optimiser are untouched."""
    n = data.size
    if n == 0:
        raise RuntimeError("no labelled pairs to measure gradients on")
    g = torch.Generator().set_state(generator.get_state())
    idx = torch.stack([torch.randperm(n, generator=g)[: model.batch_size] for _ in range(model.ensemble)])
    x0, x1, y = torch.from_numpy(data.x0)[idx], torch.from_numpy(data.x1)[idx], torch.from_numpy(data.y)[idx]
    x0, x1, y = x0.to(model.device), x1.to(model.device), y.to(model.device)
    params = shared_layer_parameters(model)

    def norm(loss: torch.Tensor) -> float:
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        return math.sqrt(sum(float(gr.pow(2).sum()) for gr in grads if gr is not None))

    ce = bradley_terry_cross_entropy(model.predicted_returns(x0), model.predicted_returns(x1), y).sum()
    out = {"grad_ce": norm(ce)}
    labelled = LabelledBatch(x0, x1, y)
    for term in terms:
        out[f"grad_{term.name}"] = norm(term.weight * term.loss(model, g, labelled).sum())
    return out


def reward_update(
    cfg: TrainConfig,
    model: RewardModel,
    data: PreferenceData,
    window: EpisodeWindow,
    state: TermState,
    generator: torch.Generator,
) -> RewardStats:
    """A feedback session's reward update, as the online loop and the reward bench both run it: the algorithm's
    terms (:func:`terms_for`) and schedule (:func:`reward_schedule`), :meth:`RewardModel.fit` on Eq. 8, then the
    shared-layer gradient norms of each part (``grad_ce``, ``grad_<term>``, in ``RewardStats.aux``)."""
    terms = terms_for(cfg, window, state)
    epochs, stop_accuracy = reward_schedule(cfg)
    stats = model.fit(data, terms, generator, epochs, stop_accuracy=stop_accuracy)
    stats.aux.update(shared_gradient_norms(model, data, terms, generator))
    return stats
