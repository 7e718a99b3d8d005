"""Soft actor-critic with twin critics fused into one batched MLP (Haarnoja et al. 2018; B-Pref's settings).

Speed on a CPU comes from: both critics in one ``baddbmm`` per layer; no weight gradients for the critic during the
actor step (its parameters enter detached); one backward pass for the actor and the temperature (their losses share
no parameter); the policy's log-probability from the drawn noise (no (u - mu) / std round trip); no autocast
context at all in float32; the target update as one ``torch._foreach_lerp_``; batches gathered by index from
preallocated tensors (buffer.py); on a CPU, the hidden layers of the actor (and of the critics in float32) run
forward and backward as oneDNN matmuls with the ReLU fused (:func:`trainer.nets.relu_mlp`; torch's float32 matmuls go
through MKL, whose kernels on an AMD CPU ran at half oneDNN's speed); in bfloat16 there, the weights cast once per
optimiser step instead of in every forward (:class:`trainer.nets.WeightCopies`) and the critics' baddbmm forward and
backward on those copies (:func:`trainer.nets.ensemble_relu_mlp`); and on those oneDNN paths, all of the update on
one thread but its large products (:func:`trainer.perf.products_in_parallel`: with PASSIVE OpenMP waiting, waking a
second thread cost more than each element-wise op and optimiser step gained from it). docs/benchmarks.md has the
profiles these choices come from.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from trainer.buffer import Batch
from trainer.nets import (
    EnsembleMLP,
    WeightCopies,
    ensemble_relu_mlp,
    layer_copies,
    mlp,
    onednn_available,
    orthogonal_init_,
    relu_mlp,
)
from trainer.perf import products_in_parallel


@dataclass
class SACConfig:
    """SAC hyperparameters; defaults are the paper's Table 3 for Meta-World (as B-Pref runs them)."""

    hidden: int = 256
    """Hidden units per layer of actor and critic."""
    depth: int = 3
    """Hidden layers of actor and critic."""
    lr: float = 3e-4
    """Adam learning rate of actor and critic."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the temperature."""
    init_temperature: float = 0.1
    """Initial temperature alpha (learned; target entropy -|A|)."""
    discount: float = 0.99
    """Discount gamma."""
    batch_size: int = 512
    """Minibatch size of every SAC update."""
    tau: float = 0.005
    """Critic target EMA rate."""
    target_update_every: int = 2
    """Critic target update frequency, in updates."""
    log_std_min: float = -5.0
    """Lower bound of the policy's log standard deviation."""
    log_std_max: float = 2.0
    """Upper bound of the policy's log standard deviation."""
    precision: str = "float32"
    """Matmul precision of the update: float32, or bfloat16 (matmul inputs and weights cast to bfloat16 as autocast
    casts them; master weights, losses and optimiser stay float32)."""
    init: str = "orthogonal"
    """Initial weights of actor and critic: orthogonal (gain 1, zero biases, as B-Pref initialises them) or torch
    (torch's default uniform init of each layer, what every run before the option used)."""
    device: str = "cpu"
    """Where the networks, optimiser state and each update's batch live (cpu or cuda); batches come from the
    host-memory replay buffer and are moved here in :meth:`SAC.update`."""


INITS = ("orthogonal", "torch")


class UpdateStats(NamedTuple):
    critic_loss: float
    actor_loss: float
    alpha: float
    entropy: float


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, cfg.hidden, cfg.depth)
        self.linears = [m for m in self.net if isinstance(m, nn.Linear)]  # a plain list: not in the state dict
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def dist_params(
        self, obs: torch.Tensor, onednn: torch.dtype | None = None, copies: WeightCopies | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std; ``onednn``: run the net through :func:`relu_mlp` with matmuls in that dtype (``copies``:
        its weights already in that dtype)."""
        out = self.net(obs) if onednn is None else relu_mlp(obs, self.linears, onednn, copies=copies)
        mu, log_std = out.float().chunk(2, dim=-1)
        # tanh into (-1, 1), then affinely onto (log_std_min, log_std_max)
        half = 0.5 * (self.log_std_max - self.log_std_min)
        log_std = torch.tanh(log_std).mul(half).add_(self.log_std_min + half)
        return mu, log_std

    def sample(
        self, obs: torch.Tensor, onednn: torch.dtype | None = None, copies: WeightCopies | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action in (-1, 1) and its log-probability [B, 1]."""
        mu, log_std = self.dist_params(obs, onednn, copies)
        eps = torch.randn_like(mu)
        u = torch.addcmul(mu, log_std.exp(), eps)  # u = mu + std * eps
        # log N(u; mu, std) = -eps^2 / 2 - log std - log(2 pi) / 2 (as (u - mu) / std is eps), minus
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)) (the stable form); constants summed once per action.
        log_prob = 2.0 * (u + F.softplus(-2.0 * u)) - log_std - 0.5 * eps.square()
        return torch.tanh(u), log_prob.sum(-1, keepdim=True) - self._log_prob_const * mu.shape[-1]

    _log_prob_const = 0.5 * math.log(2 * math.pi) + 2.0 * math.log(2.0)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dist_params(obs)[0])


class SAC:
    """The agent: actor, fused twin critics with a target copy, learned temperature."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig | None = None) -> None:
        self.cfg = cfg or SACConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.target_entropy = -float(act_dim)
        self.device = torch.device(self.cfg.device)
        if self.cfg.init not in INITS:
            raise ValueError(f"SAC init must be one of {', '.join(INITS)}, got {self.cfg.init!r}")
        actor = Actor(obs_dim, act_dim, self.cfg)
        if self.cfg.init == "orthogonal":
            orthogonal_init_(actor)
        self.actor = actor.to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.cfg.lr, betas=(0.9, 0.999), fused=True)
        self.log_alpha = torch.tensor(math.log(self.cfg.init_temperature), device=self.device, requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=self.cfg.alpha_lr, betas=(0.9, 0.999), fused=True)
        # the update's matmul dtype where its MLPs run through oneDNN (a CPU with it), else None (nn modules, autocast)
        dtype = torch.bfloat16 if self.cfg.precision == "bfloat16" else torch.float32
        self._onednn = dtype if self.device.type == "cpu" and onednn_available(dtype) else None
        # bfloat16 through oneDNN: the actor's and critics' weights cast once per optimiser step (WeightCopies)
        self._copies = self._onednn == torch.bfloat16
        self._actor_w = layer_copies(self.actor.linears, dtype) if self._copies else None
        self.reset_critic()
        self.updates = 0

    def reset_critic(self) -> None:
        """Fresh critics, target and critic optimiser (PEBBLE does this after pre-training; the actor is kept)."""
        c = self.cfg
        critic = EnsembleMLP(2, self.obs_dim + self.act_dim, 1, c.hidden, c.depth)
        if c.init == "orthogonal":
            orthogonal_init_(critic)
        self.critic = critic.to(self.device)
        self.critic_target = EnsembleMLP(2, self.obs_dim + self.act_dim, 1, c.hidden, c.depth).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.lr, betas=(0.9, 0.999), fused=True)
        self._params: list[torch.Tensor] = list(self.critic.parameters())
        self._target_params: list[torch.Tensor] = list(self.critic_target.parameters())
        self._critic_w: WeightCopies | None = None
        self._target_w: WeightCopies | None = None
        if self._copies:
            self._critic_w = layer_copies([*critic.hidden, critic.head], torch.bfloat16)
            target = self.critic_target
            self._target_w = layer_copies([*target.hidden, target.head], torch.bfloat16)  # moved by the lerp

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    @torch.inference_mode()
    def act(self, obs, deterministic: bool = False):
        """One action for one observation (numpy in, numpy out)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        a = self.actor.mean_action(o) if deterministic else self.actor.sample(o)[0]
        return a[0].cpu().numpy()

    def _critic_autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bfloat16 autocast for the critics' baddbmm forward where they run as modules; nothing in float32."""
        if self.cfg.precision == "bfloat16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bfloat16 autocast for the update's forward passes off the oneDNN path; nothing at all in float32."""
        if self.cfg.precision == "bfloat16" and self._onednn is None:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _q(self, critic: EnsembleMLP, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """Both critics' Q values [2, B, 1]: in float32 on a CPU through oneDNN (:func:`relu_mlp`, one call per
        critic); in bfloat16 there the fused baddbmm forward and its backward on weight copies cast once per step
        (:func:`ensemble_relu_mlp`; torch's bfloat16 ``baddbmm`` is a oneDNN matmul already, one call for both
        critics, and measured no slower than relu_mlp there); otherwise the fused baddbmm forward, under autocast in
        bfloat16."""
        if self._onednn == torch.float32:
            assert critic.activation is torch.relu_, "relu_mlp runs ReLU MLPs only"
            return relu_mlp(x, [*critic.hidden, critic.head], torch.float32, detach_params)
        if self._copies:
            copies = self._target_w if critic is self.critic_target else self._critic_w
            assert copies is not None
            return ensemble_relu_mlp(x, critic, copies, detach_params)
        with self._critic_autocast():
            return critic(x, detach_params=detach_params)[0]

    def update(self, batch: Batch) -> UpdateStats:
        """One critic step, one actor step, one temperature step; target EMA every ``target_update_every``."""
        if self._onednn is not None:  # the products through relu_mlp / ensemble_relu_mlp: see products_in_parallel
            with products_in_parallel():
                return self._update(batch)
        return self._update(batch)

    def _update(self, batch: Batch) -> UpdateStats:
        cfg = self.cfg
        if batch.obs.device != self.device:
            batch = Batch(*(t.to(self.device, non_blocking=True) for t in batch))
        alpha = self.log_alpha.detach().exp()

        # ---- critic: y = r + gamma * not_done * (min_k Q'_k(s', a') - alpha log pi(a'|s'))
        with torch.no_grad(), self._autocast():
            next_a, next_logp = self.actor.sample(batch.next_obs, self._onednn, self._actor_w)
            q_next = self._q(self.critic_target, torch.cat([batch.next_obs, next_a.to(batch.obs.dtype)], -1))
            v_next = q_next.float().amin(0) - alpha * next_logp
            y = torch.addcmul(batch.reward, batch.not_done, v_next, value=cfg.discount)
        with self._autocast():
            q = self._q(self.critic, torch.cat([batch.obs, batch.act], -1))  # [2, B, 1]
        # the sum over both critics of their mean squared error
        critic_loss = F.mse_loss(q.float(), y.expand(q.shape), reduction="sum") / y.shape[0]
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        if self._critic_w is not None:
            self._critic_w.invalidate()  # fused Adam moved the weights without moving their version counters

        # ---- actor: E[alpha log pi(a|s) - min_k Q_k(s, a)], critic parameters detached (no weight grads);
        # ---- temperature: E[alpha (-log pi - target_entropy)] on the detached log-probabilities.
        # The two losses share no parameter, so one backward pass gives each its own gradient.
        with self._autocast():
            a, logp = self.actor.sample(batch.obs, self._onednn, self._actor_w)
            q_pi = self._q(self.critic, torch.cat([batch.obs, a.to(batch.obs.dtype)], -1), detach_params=True)
        actor_loss = (alpha * logp - q_pi.float().min(0).values).mean()
        logp_d = logp.detach()
        alpha_loss = self.log_alpha.exp() * (-logp_d - self.target_entropy).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()
        self.actor_opt.step()
        if self._actor_w is not None:
            self._actor_w.invalidate()
        self.alpha_opt.step()

        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._params, cfg.tau)
        return UpdateStats(float(critic_loss.detach()), float(actor_loss.detach()), float(alpha), float(-logp_d.mean()))

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.critic.load_state_dict(sd["critic"])
        self.critic_target.load_state_dict(sd["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(sd["log_alpha"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.alpha_opt.load_state_dict(sd["alpha_opt"])
        self.updates = int(sd["updates"])
