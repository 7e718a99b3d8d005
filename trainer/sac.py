"""Soft actor-critic with twin critics fused into one batched MLP (Haarnoja et al. 2018; B-Pref's settings).

Speed on a CPU comes from: both critics in one ``baddbmm`` per layer; no weight gradients for the critic during the
actor step (its parameters enter detached); the target update as one ``torch._foreach_lerp_``; batches gathered
by index from preallocated tensors (buffer.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from trainer.buffer import Batch
from trainer.nets import EnsembleMLP, mlp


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
    """Matmul precision of the update: float32, or bfloat16 (autocast; weights, losses and optimiser stay float32)."""
    device: str = "cpu"
    """Where the networks, optimiser state and each update's batch live (cpu or cuda); batches come from the
    host-memory replay buffer and are moved here in :meth:`SAC.update`."""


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
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(obs).float().chunk(2, dim=-1)
        log_std = torch.tanh(log_std)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1.0)
        return mu, log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action in (-1, 1) and its log-probability [B, 1]."""
        mu, log_std = self.dist_params(obs)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        # log N(u; mu, std) - log|d tanh(u)/du|, the latter as 2 (log 2 - u - softplus(-2u)) for stability.
        log_prob = -0.5 * ((u - mu) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u), log_prob.sum(-1, keepdim=True)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dist_params(obs)[0])


class SAC:
    """The agent: actor, fused twin critics with a target copy, learned temperature."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig | None = None) -> None:
        self.cfg = cfg or SACConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.target_entropy = -float(act_dim)
        self.device = torch.device(self.cfg.device)
        self.actor = Actor(obs_dim, act_dim, self.cfg).to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.cfg.lr, betas=(0.9, 0.999), fused=True)
        self.log_alpha = torch.tensor(math.log(self.cfg.init_temperature), device=self.device, requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=self.cfg.alpha_lr, betas=(0.9, 0.999), fused=True)
        self.reset_critic()
        self.updates = 0

    def reset_critic(self) -> None:
        """Fresh critics, target and critic optimiser (PEBBLE does this after pre-training; the actor is kept)."""
        c = self.cfg
        self.critic = EnsembleMLP(2, self.obs_dim + self.act_dim, 1, c.hidden, c.depth).to(self.device)
        self.critic_target = EnsembleMLP(2, self.obs_dim + self.act_dim, 1, c.hidden, c.depth).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.lr, betas=(0.9, 0.999), fused=True)
        self._params: list[torch.Tensor] = list(self.critic.parameters())
        self._target_params: list[torch.Tensor] = list(self.critic_target.parameters())

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False):
        """One action for one observation (numpy in, numpy out)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        a = self.actor.mean_action(o) if deterministic else self.actor.sample(o)[0]
        return a[0].cpu().numpy()

    def update(self, batch: Batch) -> UpdateStats:
        """One critic step, one actor step, one temperature step; target EMA every ``target_update_every``."""
        cfg = self.cfg
        if batch.obs.device != self.device:
            batch = Batch(*(t.to(self.device, non_blocking=True) for t in batch))
        alpha = self.alpha.detach()
        low = cfg.precision == "bfloat16"
        dev = self.device.type

        # ---- critic: y = r + gamma * not_done * (min_k Q'_k(s', a') - alpha log pi(a'|s'))
        with torch.no_grad(), torch.autocast(dev, dtype=torch.bfloat16, enabled=low):
            next_a, next_logp = self.actor.sample(batch.next_obs)
            q_next, _ = self.critic_target(torch.cat([batch.next_obs, next_a.to(batch.obs.dtype)], -1))
            v_next = q_next.float().min(0).values - alpha * next_logp.float()
            y = batch.reward + cfg.discount * batch.not_done * v_next
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=low):
            q, _ = self.critic(torch.cat([batch.obs, batch.act], -1))  # [2, B, 1]
        critic_loss = (q.float() - y).pow(2).mean(dim=(1, 2)).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # ---- actor: E[alpha log pi(a|s) - min_k Q_k(s, a)], critic parameters detached (no weight grads)
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=low):
            a, logp = self.actor.sample(batch.obs)
            q_pi, _ = self.critic(torch.cat([batch.obs, a.to(batch.obs.dtype)], -1), detach_params=True)
        logp = logp.float()
        actor_loss = (alpha * logp - q_pi.float().min(0).values).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        # ---- temperature: E[alpha (-log pi - target_entropy)]
        logp_d = logp.detach()
        alpha_loss = (self.alpha * (-logp_d - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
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
