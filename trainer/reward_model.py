"""Ensemble reward model r_psi(s, a) in [-1, 1] and its training on preference labels plus auxiliary terms.

Each member: obs+action -> 3 x (Linear 256, LeakyReLU) -> Linear 1 -> tanh (B-Pref; paper D.2). The members run as
one fused :class:`~trainer.nets.EnsembleMLP`. The last hidden activation (the penultimate layer) is the embedding
R_e(s, a) that ADLoss and the other auxiliary losses shape.

Auxiliary terms (:class:`AuxTerm`) sample their own data and return one loss per member; ``fit`` adds
``weight x loss`` to the cross-entropy (Eq. 8). A term that needs parameters of its own (Rdynamics' next-state head,
BISIM's next-embedding head) asks :meth:`RewardModel.head` for a per-member linear layer on the embedding: heads live
in the reward model, not in the term (terms are rebuilt every feedback session, heads persist), are trained by the
reward model's one Adam (each head a parameter group with the same learning rate), and are part of
:meth:`RewardModel.state_dict`, hence of every checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from trainer.buffer import Segments
from trainer.losses import (
    bradley_terry_cross_entropy,
    preference_accuracy,
    reward_objective,
)
from trainer.nets import EnsembleLinear, EnsembleMLP


class PreferenceData:
    """The labelled pairs D_h (preallocated to the feedback budget)."""

    def __init__(self, capacity: int, length: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        self.x0 = np.zeros((capacity, length, obs_dim + act_dim), np.float32)
        self.x1 = np.zeros((capacity, length, obs_dim + act_dim), np.float32)
        self.y = np.zeros(capacity, np.float32)
        self.size = 0

    def add(self, seg0: Segments, seg1: Segments, y: np.ndarray) -> None:
        n = len(y)
        if self.size + n > self.capacity:
            raise RuntimeError(f"more labels than the feedback budget ({self.capacity})")
        s = slice(self.size, self.size + n)
        self.x0[s] = np.concatenate([seg0.obs, seg0.act], -1)
        self.x1[s] = np.concatenate([seg1.obs, seg1.act], -1)
        self.y[s] = y
        self.size += n

    def state_dict(self) -> dict[str, Any]:
        n = self.size
        return {"x0": self.x0[:n].copy(), "x1": self.x1[:n].copy(), "y": self.y[:n].copy()}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        n = len(sd["y"])
        self.x0[:n], self.x1[:n], self.y[:n] = sd["x0"], sd["x1"], sd["y"]
        self.size = n


class LabelledBatch(NamedTuple):
    """The labelled minibatch of the current reward-model step, one per member (what SURF sizes its unlabelled
    minibatch by and what TLoss builds its good/bad sets from)."""

    x0: torch.Tensor  # [E, b, H, obs+act]
    x1: torch.Tensor  # [E, b, H, obs+act]
    y: torch.Tensor  # [E, b]


class AuxTerm(Protocol):
    """An auxiliary reward-learning term (ADLoss, ...): one value per member ([E]) for one reward-model step.

    ``labelled`` is the step's labelled minibatch (None when called outside training, e.g. in tests). A term that
    needs trainable parameters besides the reward network gets them from :meth:`RewardModel.head`.
    """

    name: str
    weight: float

    def loss(
        self, model: RewardModel, generator: torch.Generator, labelled: LabelledBatch | None = None
    ) -> torch.Tensor: ...


@dataclass
class RewardStats:
    epochs: int
    accuracy: float
    ce: float
    aux: dict[str, float] = field(default_factory=dict)


class RewardModel:
    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        ensemble: int = 3,
        hidden: int = 256,
        depth: int = 3,
        lr: float = 3e-4,
        batch_size: int = 128,
        device: str | torch.device = "cpu",
    ) -> None:
        self.obs_dim, self.act_dim, self.ensemble, self.hidden = obs_dim, act_dim, ensemble, hidden
        # where the ensemble, its heads and its Adam state live and training batches go (labelled pairs stay in host
        # memory between fits); built on the CPU, then moved, so a seed gives the same weights on every device
        self.device = torch.device(device)
        self.net = EnsembleMLP(
            ensemble, obs_dim + act_dim, 1, hidden, depth, activation=lambda h: F.leaky_relu(h, 0.01)
        ).to(self.device)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.batch_size = batch_size
        self.heads: dict[str, EnsembleLinear] = {}

    def head(self, name: str, out_dim: int) -> EnsembleLinear:
        """The per-member linear head ``name`` on the embedding ([E, N, hidden] -> [E, N, out_dim]), created on first
        use (initialised from torch's global RNG, like every layer). Its parameters join :attr:`opt` as a new
        parameter group (same learning rate) and :meth:`state_dict`; it persists across feedback sessions."""
        h = self.heads.get(name)
        if h is None:
            h = EnsembleLinear(self.ensemble, self.hidden, out_dim).to(self.device)
            self.heads[name] = h
            self.opt.add_param_group({"params": list(h.parameters())})
        elif h.weight.shape[-1] != out_dim:
            raise ValueError(f"head {name!r} has {h.weight.shape[-1]} outputs, asked for {out_dim}")
        return h

    # ---- forward passes
    def member_forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: [E, N, in] -> (rewards [E, N] in [-1, 1], embeddings [E, N, hidden]), on :attr:`device` (x is moved
        there)."""
        out, emb = self.net(x.to(self.device))
        return torch.tanh(out.squeeze(-1)), emb

    def segment_rewards(self, x: torch.Tensor) -> torch.Tensor:
        """x: [E, B, H, in] (or [B, H, in] for every member) -> per-step predicted rewards [E, B, H]."""
        if x.dim() == 3:
            x = x.unsqueeze(0).expand(self.ensemble, -1, -1, -1)
        e, b, h, d = x.shape
        r, _ = self.member_forward(x.reshape(e, b * h, d))
        return r.reshape(e, b, h)

    def predicted_returns(self, x: torch.Tensor) -> torch.Tensor:
        """x: [E, B, H, in] (or [B, H, in] for every member) -> summed predicted rewards [E, B]."""
        return self.segment_rewards(x).sum(-1)

    @torch.no_grad()
    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Ensemble-mean reward of each (s, a): what the replay buffer is relabelled with. [N], on the CPU."""
        r, _ = self.member_forward(torch.cat([obs.to(self.device), act.to(self.device)], -1))
        return r.mean(0).cpu()

    @torch.no_grad()
    def preference_probs(self, seg0: Segments, seg1: Segments) -> torch.Tensor:
        """P[sigma1 > sigma0] per member, [E, N] on the CPU (for disagreement / entropy query selection)."""
        x0 = torch.from_numpy(np.concatenate([seg0.obs, seg0.act], -1))
        x1 = torch.from_numpy(np.concatenate([seg1.obs, seg1.act], -1))
        return torch.sigmoid(self.predicted_returns(x1) - self.predicted_returns(x0)).cpu()

    # ---- training
    def fit(
        self,
        data: PreferenceData,
        aux_terms: list[AuxTerm],
        generator: torch.Generator,
        max_epochs: int = 10,
        stop_accuracy: float = 0.97,
    ) -> RewardStats:
        """Epochs over D_h (each member its own permutation, minibatch 128), Eq. 8 per step; stop early once the
        mean ensemble accuracy of an epoch exceeds ``stop_accuracy``."""
        n, e, bs = data.size, self.ensemble, self.batch_size
        if n == 0:
            raise RuntimeError("no labelled pairs to train on")
        x0, x1, y = (torch.from_numpy(a[:n]).to(self.device) for a in (data.x0, data.x1, data.y))
        acc, ce_mean, aux_mean, epoch = 0.0, 0.0, {t.name: 0.0 for t in aux_terms}, 0
        for epoch in range(1, max_epochs + 1):  # noqa: B007 (the count is returned)
            # drawn on the CPU generator whatever the device, so a seed gives the same minibatches everywhere
            perms = torch.stack([torch.randperm(n, generator=generator) for _ in range(e)]).to(self.device)  # [E, n]
            correct = torch.zeros(e, device=self.device)
            strict = torch.zeros(e, device=self.device)
            ce_sum, aux_sum, steps = 0.0, dict.fromkeys(aux_mean, 0.0), 0
            for lo in range(0, n, bs):
                idx = perms[:, lo : lo + bs]  # [E, b]
                yb = y[idx]
                xb0, xb1 = x0[idx], x1[idx]
                r0, r1 = self.predicted_returns(xb0), self.predicted_returns(xb1)
                ce = bradley_terry_cross_entropy(r0, r1, yb)  # [E]
                labelled = LabelledBatch(xb0, xb1, yb)
                weighted = []
                for term in aux_terms:
                    a = term.loss(self, generator, labelled)
                    weighted.append((term.weight, a.sum()))
                    aux_sum[term.name] += float(a.mean().detach())
                loss = reward_objective(ce.sum(), weighted)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                with torch.no_grad():
                    nonequal = (yb != 0.5).float().sum(-1)
                    correct += preference_accuracy(r0, r1, yb) * nonequal
                    strict += nonequal
                ce_sum += float(ce.mean().detach())
                steps += 1
            acc = float((correct / strict.clamp_min(1.0)).mean())
            ce_mean = ce_sum / steps
            aux_mean = {k: v / steps for k, v in aux_sum.items()}
            if acc > stop_accuracy:
                break
        return RewardStats(epochs=epoch, accuracy=acc, ce=ce_mean, aux=aux_mean)

    def state_dict(self) -> dict[str, Any]:
        """Network, heads (in creation order, the order of their parameter groups) and the Adam state."""
        heads = {name: h.state_dict() for name, h in self.heads.items()}
        return {"net": self.net.state_dict(), "opt": self.opt.state_dict(), "heads": heads}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`: heads are re-created in their saved order before the Adam state is loaded
        (so parameter groups line up); a state without heads (an older checkpoint) loads as before."""
        self.net.load_state_dict(sd["net"])
        for name, hsd in sd.get("heads", {}).items():
            self.head(name, int(hsd["weight"].shape[-1])).load_state_dict(hsd)
        self.opt.load_state_dict(sd["opt"])
