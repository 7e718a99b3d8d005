"""SAC: the initialisations (orthogonal as B-Pref, torch's default) checked on hand-made layers, the oneDNN MLP
forward and backward by hand and against the layers' own autograd, and the fast fused update checked against a plain
SAC update written from the equations, member by member, on the same weights and noise."""

import copy
import math
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Normal

from trainer.buffer import Batch
from trainer.config import TrainConfig, resolve
from trainer.nets import EnsembleLinear, EnsembleMLP, mlp, onednn_available, orthogonal_init_, relu_mlp
from trainer.sac import SAC, SACConfig


def layer_matrices(module: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight as nn.Linear holds it [out, in], bias [out]) of every layer, ensemble members one by one."""
    out = []
    for m in module.modules():
        if isinstance(m, nn.Linear):
            out.append((m.weight.detach(), m.bias.detach()))
        elif isinstance(m, EnsembleLinear):
            out += [(m.weight[e].detach().t(), m.bias[e, 0].detach()) for e in range(m.weight.shape[0])]
    return out


def assert_orthogonal(w: torch.Tensor) -> None:
    out_dim, in_dim = w.shape
    gram = w @ w.t() if out_dim <= in_dim else w.t() @ w  # orthonormal rows (wide) or columns (tall)
    torch.testing.assert_close(gram, torch.eye(min(out_dim, in_dim)), atol=1e-5, rtol=0)


def test_orthogonal_init_on_hand_made_layers():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 3), nn.ReLU(), nn.Linear(3, 7), EnsembleLinear(2, 7, 4), EnsembleLinear(2, 4, 6))
    orthogonal_init_(net)
    mats = layer_matrices(net)
    assert [tuple(w.shape) for w, _ in mats] == [(3, 5), (7, 3), (4, 7), (4, 7), (6, 4), (6, 4)]
    for w, b in mats:
        assert_orthogonal(w)
        assert torch.count_nonzero(b) == 0
    ens = net[3].weight.detach()
    assert not torch.allclose(ens[0], ens[1])  # each member its own draw


def test_sac_initialisations():
    torch.manual_seed(0)
    cfg = SACConfig(hidden=16, depth=2)
    ortho = SAC(6, 2, cfg)
    assert cfg.init == "orthogonal"  # the default, as B-Pref initialises SAC
    for w, b in layer_matrices(ortho.actor) + layer_matrices(ortho.critic):
        assert_orthogonal(w)
        assert torch.count_nonzero(b) == 0
    for p, q in zip(ortho.critic.parameters(), ortho.critic_target.parameters(), strict=True):
        assert torch.equal(p, q)
    ortho.reset_critic()  # PEBBLE's critic reset keeps the init
    for w, _ in layer_matrices(ortho.critic):
        assert_orthogonal(w)

    plain = SAC(6, 2, SACConfig(hidden=16, depth=2, init="torch"))
    for w, b in layer_matrices(plain.actor) + layer_matrices(plain.critic):
        bound = 1.0 / math.sqrt(w.shape[1])  # torch's default: uniform in +-1/sqrt(fan_in), biases too
        assert w.abs().max() <= bound and b.abs().max() <= bound
        assert torch.count_nonzero(b) == b.numel()

    with pytest.raises(ValueError, match="SAC init must be one of orthogonal, torch, got 'xavier'"):
        SAC(6, 2, SACConfig(init="xavier"))
    with pytest.raises(ValueError, match="--sac-init must be one of orthogonal, torch, got 'xavier'"):
        resolve(TrainConfig(sac_init="xavier"))


# ---- the oneDNN MLP (trainer.nets.relu_mlp) that the update runs on a CPU

needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")


@needs_onednn
def test_onednn_mlp_by_hand():
    # x = [1, -1]; z = W0 x + b0 = [1 - 2 + 0.5, 3 - 1 - 1] = [-0.5, 1]; h = relu(z) = [0, 1];
    # y = W1 h + b1 = -3 + 0.25 = -2.75. Backward of y: dW1 = h, db1 = 1, dh = W1 = [2, -3],
    # dz = dh * (z > 0) = [0, -3], dW0 = dz x^T = [[0, 0], [-3, 3]], db0 = dz, dx = W0^T dz = [-9, -3].
    net = mlp(2, 1, hidden=2, depth=1)
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0, 2.0], [3.0, 1.0]]))
        net[0].bias.copy_(torch.tensor([0.5, -1.0]))
        net[2].weight.copy_(torch.tensor([[2.0, -3.0]]))
        net[2].bias.copy_(torch.tensor([0.25]))
    x = torch.tensor([[1.0, -1.0]], requires_grad=True)
    y = relu_mlp(x, [net[0], net[2]])
    assert y.tolist() == [[-2.75]]
    y.sum().backward()
    assert net[2].weight.grad.tolist() == [[0.0, 1.0]] and net[2].bias.grad.tolist() == [1.0]
    assert net[0].weight.grad.tolist() == [[0.0, 0.0], [-3.0, 3.0]] and net[0].bias.grad.tolist() == [0.0, -3.0]
    assert x.grad.tolist() == [[-9.0, -3.0]]
    # the same two-layer net as member 1 of an ensemble (member 0 its negative head): [E, N, out], each its own grads
    ens = EnsembleMLP(2, 2, 1, hidden=2, depth=1)
    with torch.no_grad():
        for layer, lin in ((ens.hidden[0], net[0]), (ens.head, net[2])):
            layer.weight.copy_(lin.weight.t().expand_as(layer.weight))
            layer.bias.copy_(lin.bias.expand_as(layer.bias))
        ens.head.weight[0].neg_()
        ens.head.bias[0].neg_()
    x.grad = None
    q = relu_mlp(x, [*ens.hidden, ens.head])
    assert q.tolist() == [[[2.75]], [[-2.75]]]
    q[1].sum().backward()  # member 1 only: member 0's gradients are zero
    assert ens.hidden[0].weight.grad.tolist() == [[[0.0, 0.0], [0.0, 0.0]], [[0.0, -3.0], [0.0, 3.0]]]
    assert ens.hidden[0].bias.grad.tolist() == [[[0.0, 0.0]], [[0.0, -3.0]]]
    assert ens.head.weight.grad.tolist() == [[[0.0], [0.0]], [[0.0], [1.0]]]
    assert x.grad.tolist() == [[-9.0, -3.0]]


@needs_onednn
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("case", ["ensemble, shared input", "ensemble, an input per member", "linear"])
def test_onednn_mlp_matches_the_layers_autograd(dtype, case):
    """Output and every gradient against autograd through the modules' own forward (autocast in bfloat16)."""
    torch.manual_seed(0)
    n, d = 40, 9
    if case.startswith("ensemble"):
        net = EnsembleMLP(2, d, 1, hidden=24, depth=3)
        layers = [*net.hidden, net.head]
        x = torch.randn(n, d) if "shared" in case else torch.randn(2, n, d)
    else:
        net = mlp(d, 6, hidden=24, depth=3)
        layers = [m for m in net if isinstance(m, nn.Linear)]
        x = torch.randn(n, d)
    x.requires_grad_(True)

    def loss(out: torch.Tensor) -> torch.Tensor:
        return out.float().square().sum()

    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        ref = net(x)[0] if case.startswith("ensemble") else net(x)
    loss(ref).backward()
    ref_grads = [x.grad.clone(), *(p.grad.clone() for p in net.parameters())]
    net.zero_grad(set_to_none=True)
    x.grad = None
    out = relu_mlp(x, layers, dtype)
    assert out.dtype == ref.dtype == dtype and out.shape == ref.shape
    loss(out).backward()
    tol = {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 2e-2, "rtol": 2e-2}
    torch.testing.assert_close(out, ref, **tol)
    for got, want in zip([x.grad, *(p.grad for p in net.parameters())], ref_grads, strict=True):
        torch.testing.assert_close(got, want, **tol)


@needs_onednn
def test_onednn_mlp_detached_parameters_get_no_gradient():
    torch.manual_seed(0)
    net = EnsembleMLP(2, 5, 1, hidden=8, depth=2)
    x = torch.randn(6, 5, requires_grad=True)
    relu_mlp(x, [*net.hidden, net.head], detach_params=True).sum().backward()
    assert x.grad is not None and all(p.grad is None for p in net.parameters())


def tiny_batch(n: int = 16, obs_dim: int = 5, act_dim: int = 2) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(
        torch.randn(n, obs_dim, generator=g), torch.rand(n, act_dim, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g), torch.randn(n, obs_dim, generator=g), torch.ones(n, 1),
    )  # fmt: skip


def test_update_runs_through_onednn_on_a_cpu_that_has_it(monkeypatch):
    """The update's MLPs go through :func:`relu_mlp` where oneDNN runs the precision: in float32 the actor twice (next
    actions, actions) and the critics three times (target, critic, critic with detached weights); in bfloat16 the
    actor the same, the critics through :func:`trainer.nets.ensemble_relu_mlp` (baddbmm on weight copies)."""
    import trainer.nets

    calls: list[str] = []
    real = trainer.nets._ReluMLP.apply
    real_batched = trainer.nets._BatchedReluMLP.apply

    def counted(x, dtype, layout, *params):
        calls.append(layout)
        return real(x, dtype, layout, *params)

    def counted_batched(x, copies, *params):
        calls.append("batched")
        return real_batched(x, copies, *params)

    monkeypatch.setattr(trainer.nets._ReluMLP, "apply", counted)
    monkeypatch.setattr(trainer.nets._BatchedReluMLP, "apply", counted_batched)
    for precision, dtype, want in (
        ("float32", torch.float32, ["linear", "ensemble", "ensemble", "linear", "ensemble"]),
        ("bfloat16", torch.bfloat16, ["linear", "batched", "batched", "linear", "batched"]),
    ):
        agent = SAC(5, 2, SACConfig(hidden=8, depth=2, precision=precision))
        calls.clear()
        agent.update(tiny_batch())
        assert agent._onednn is (dtype if onednn_available(dtype) else None)
        assert calls == (want if onednn_available(dtype) else [])


def test_bfloat16_falls_back_to_autocast_where_onednn_has_no_bfloat16_products():
    """On a CPU without AVX-512 (oneDNN capped to AVX2 here, as on such a CPU) oneDNN cannot run bfloat16 products;
    the update then runs as before the oneDNN path, through autocast, instead of failing."""
    code = (
        "import torch; from trainer.sac import SAC, SACConfig; from tests.trainer.test_sac import tiny_batch\n"
        "a = SAC(5, 2, SACConfig(hidden=8, depth=2, precision='bfloat16')); a.update(tiny_batch())\n"
        "print(a._onednn)"
    )
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "PYTHONPATH": os.getcwd()}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "None", out.stderr[-2000:]


@needs_onednn
def test_a_second_derivative_through_the_onednn_mlp_is_an_error():
    net = mlp(5, 2, hidden=8, depth=2)
    x = torch.randn(4, 5, requires_grad=True)
    layers = [m for m in net if isinstance(m, nn.Linear)]
    (g,) = torch.autograd.grad(relu_mlp(x, layers).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="does not require grad"):  # the first derivative is a constant
        g.sum().backward()
    w = torch.ones(4, 2, requires_grad=True)  # an upstream gradient that itself has a graph
    (g,) = torch.autograd.grad((relu_mlp(x, layers) * w).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="differentiate twice"):
        g.sum().backward()


# ---- the update against SAC written from the equations


def member_q(critic, k: int, x: torch.Tensor) -> torch.Tensor:
    """Critic member k as a plain MLP: relu(x W + b) per hidden layer, then the linear head. [B, 1]."""
    h = x
    for layer in critic.hidden:
        h = torch.relu(h @ layer.weight[k] + layer.bias[k])
    return h @ critic.head.weight[k] + critic.head.bias[k]


def policy(agent: SAC, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(u), u ~ N(mu, std) by reparameterisation; log pi(a|s) = log N(u) - sum log(1 - tanh(u)^2)."""
    mu, raw = agent.actor.net(obs).chunk(2, dim=-1)
    c = agent.cfg
    log_std = c.log_std_min + 0.5 * (c.log_std_max - c.log_std_min) * (torch.tanh(raw) + 1)
    std = log_std.exp()
    u = mu + std * eps
    logp = Normal(mu, std).log_prob(u).sum(-1, keepdim=True) - torch.log1p(-(torch.tanh(u) ** 2)).sum(-1, keepdim=True)
    return torch.tanh(u), logp


def reference_update(agent: SAC, b: Batch, eps_next: torch.Tensor, eps_pi: torch.Tensor) -> tuple[float, float]:
    c = agent.cfg
    alpha = agent.log_alpha.exp().detach()
    with torch.no_grad():
        a2, logp2 = policy(agent, b.next_obs, eps_next)
        x2 = torch.cat([b.next_obs, a2], -1)
        q_next = torch.min(member_q(agent.critic_target, 0, x2), member_q(agent.critic_target, 1, x2))
        y = b.reward + c.discount * b.not_done * (q_next - alpha * logp2)
    x = torch.cat([b.obs, b.act], -1)
    critic_loss = F.mse_loss(member_q(agent.critic, 0, x), y) + F.mse_loss(member_q(agent.critic, 1, x), y)
    agent.critic_opt.zero_grad()
    critic_loss.backward()
    agent.critic_opt.step()

    a, logp = policy(agent, b.obs, eps_pi)
    xa = torch.cat([b.obs, a], -1)
    q_pi = torch.min(member_q(agent.critic, 0, xa), member_q(agent.critic, 1, xa))
    actor_loss = (alpha * logp - q_pi).mean()
    agent.actor_opt.zero_grad()
    actor_loss.backward()  # also fills the critic's grads, which the next critic step clears
    agent.actor_opt.step()
    alpha_loss = (agent.log_alpha.exp() * (-logp.detach() - agent.target_entropy)).mean()
    agent.alpha_opt.zero_grad()
    alpha_loss.backward()
    agent.alpha_opt.step()

    agent.updates += 1
    if agent.updates % c.target_update_every == 0:
        with torch.no_grad():
            for t, p in zip(agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
                t += c.tau * (p - t)
    return float(critic_loss.detach()), float(actor_loss.detach())


def test_update_matches_sac_written_from_the_equations():
    torch.manual_seed(0)
    obs_dim, act_dim, n = 7, 3, 64
    fast = SAC(obs_dim, act_dim, SACConfig(hidden=32, depth=2, init="torch"))
    ref = copy.deepcopy(fast)
    g = torch.Generator().manual_seed(1)
    for step in range(4):
        b = Batch(
            torch.randn(n, obs_dim, generator=g),
            torch.rand(n, act_dim, generator=g) * 2 - 1,
            torch.randn(n, 1, generator=g),
            torch.randn(n, obs_dim, generator=g),
            (torch.rand(n, 1, generator=g) > 0.2).float(),
        )
        torch.manual_seed(100 + step)  # the update draws its noise from the global RNG: next actions, then actions
        eps_next, eps_pi = torch.randn(n, act_dim), torch.randn(n, act_dim)
        torch.manual_seed(100 + step)
        stats = fast.update(b)
        critic_loss, actor_loss = reference_update(ref, b, eps_next, eps_pi)
        assert stats.critic_loss == pytest.approx(critic_loss, rel=1e-5)
        assert stats.actor_loss == pytest.approx(actor_loss, rel=1e-5, abs=1e-6)
    for name in ("actor", "critic", "critic_target"):
        for p, q in zip(getattr(fast, name).parameters(), getattr(ref, name).parameters(), strict=True):
            torch.testing.assert_close(p, q, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.log_alpha, ref.log_alpha)
    assert fast.updates == ref.updates == 4
