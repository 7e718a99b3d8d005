"""Ensembles of MLPs fused into batched matmuls (a leading ensemble axis and ``baddbmm``), and the oneDNN forward and
backward of ReLU MLPs that SAC's update runs on a CPU (:func:`relu_mlp`).

The ensembles serve SAC's twin critics (E=2) and the reward model's ensemble (E=3): one kernel call per layer for all
members instead of one per member.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied as one ``baddbmm``: x [E, N, in] -> [E, N, out]."""

    def __init__(self, ensemble: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The same initialisation nn.Linear uses, member by member.
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach_params else (self.weight, self.bias)
        return torch.baddbmm(b, x, w)


class EnsembleMLP(nn.Module):
    """``E`` MLPs of the same shape: in -> hidden x depth (activation) -> out, fused over the ensemble axis.

    ``forward`` returns the output and the last hidden activation (the embedding the auxiliary losses shape).
    """

    def __init__(
        self,
        ensemble: int,
        in_dim: int,
        out_dim: int,
        hidden: int = 256,
        depth: int = 3,
        activation: Callable[[torch.Tensor], torch.Tensor] = torch.relu_,
    ) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * depth
        self.hidden = nn.ModuleList(EnsembleLinear(ensemble, a, b) for a, b in itertools.pairwise(dims))
        self.head = EnsembleLinear(ensemble, hidden, out_dim)
        self.activation = activation
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """x: [E, N, in] (or [N, in], broadcast to every member) -> (out [E, N, out], embedding [E, N, hidden])."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble, -1, -1)
        h = x
        for layer in self.hidden:
            h = self.activation(layer(h, detach_params))
        return self.head(h, detach_params), h


def orthogonal_init_(module: nn.Module) -> None:
    """Orthogonal weights (gain 1) and zero biases in every :class:`nn.Linear` and :class:`EnsembleLinear` of
    ``module``, member by member, as B-Pref initialises SAC's actor and critic. A layer's weight as ``nn.Linear``
    holds it ([out, in]) gets orthonormal rows when out <= in (W W^T = I) and orthonormal columns otherwise
    (W^T W = I). Draws from torch's global RNG (so a seed fixes it)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, EnsembleLinear):
            with torch.no_grad():
                for w in m.weight:  # [in, out]: the transpose of nn.Linear's [out, in]
                    q = torch.empty(w.shape[1], w.shape[0], dtype=w.dtype)
                    nn.init.orthogonal_(q)
                    w.copy_(q.t())
                m.bias.zero_()


def mlp(in_dim: int, out_dim: int, hidden: int = 256, depth: int = 3) -> nn.Sequential:
    """A plain ReLU MLP (the SAC actor)."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


# ---- the ReLU MLPs of SAC's update through oneDNN (CPU)
#
# On a CPU torch runs a float32 matmul (mm, addmm, bmm, baddbmm) through MKL's sgemm, and a bfloat16 one through
# oneDNN. MKL picks its kernels by CPU vendor: on an AMD EPYC (Zen 5, AVX-512) its sgemm ran the 512 x 256 x 256
# matmuls of a SAC update at about 140 GFLOP/s, while oneDNN, which picks by instruction set, ran the same product at
# about 280 (docs/benchmarks.md, "2026-12-24 (AMD EPYC Zen 5, 2 cores)"). :func:`relu_mlp` runs the hidden layers of
# an MLP, forward and backward, as oneDNN matmuls (``torch.ops.mkldnn._linear_pointwise``: x W^T + b with the ReLU
# fused) in one autograd node; the output layer (1 or 2|A| units, where oneDNN's fixed cost outweighs its speed)
# stays an ``addmm``. The math is the layers' own: the same products, sums and masks, in the same precision
# (bfloat16 inputs and weights with float32 master weights, as autocast runs them), so results differ from the
# baddbmm / nn.Linear forward only by the order of floating-point additions inside a matmul.


@functools.cache
def onednn_available(dtype: torch.dtype = torch.float32) -> bool:
    """Whether this torch has oneDNN (mkldnn) and its ``_linear_pointwise`` op (every x86 and arm64 CPU build), and
    this CPU runs it in ``dtype``: oneDNN's bfloat16 products need AVX-512 (or AVX-NE-CONVERT, or arm64's bf16),
    where autocast's bfloat16 matmuls fall back to torch's own kernels on any CPU."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        if dtype == torch.bfloat16 and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            return False
        one = torch.ones(1, 1, dtype=dtype, device="cpu")  # whatever torch's default device is
        torch.ops.mkldnn._linear_pointwise(one, one, None, "none", [], "")
    except (RuntimeError, AttributeError):
        return False
    return True


def _lp(x: torch.Tensor, w_out_in: torch.Tensor, b: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """oneDNN's ``x @ w_out_in^T + b`` (then ReLU), x [N, in], w_out_in [out, in] (any strides)."""
    return torch.ops.mkldnn._linear_pointwise(x, w_out_in, b, "relu" if relu else "none", [], "")


class _ReluMLP(torch.autograd.Function):
    """Forward and backward of ``E`` ReLU MLPs (hidden layers through oneDNN, the output layer an addmm).

    Inputs: x ([N, in], shared by every member, or [E, N, in]), the compute dtype, the layout, then weight and bias of
    every layer in order. Layout "ensemble": weights [E, in, out], biases [E, 1, out] (:class:`EnsembleLinear`),
    output [E, N, out]. Layout "linear": weights [out, in], biases [out] (``nn.Linear``, E = 1), output [N, out].
    In bfloat16, x, weights and biases are cast (as autocast casts them) and gradients go back in the parameters'
    dtype through the same casts' backward.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, dtype: torch.dtype, layout: str, *params: torch.Tensor) -> torch.Tensor:
        ens = layout == "ensemble"
        n_layers = len(params) // 2
        ws = [p.to(dtype) for p in params[0::2]]
        bs = [p.to(dtype) for p in params[1::2]]
        members = ws[0].shape[0] if ens else 1
        xin = x.to(dtype)
        inputs: list[torch.Tensor] = []  # each member's input to each layer, member-major
        outs = []
        for e in range(members):
            h = xin if xin.dim() == 2 else xin[e]
            for k in range(n_layers - 1):
                inputs.append(h)
                w = ws[k][e].t() if ens else ws[k]
                h = _lp(h, w, bs[k][e, 0] if ens else bs[k], relu=True)
            inputs.append(h)
            w_out = ws[-1][e] if ens else ws[-1].t()  # [in, out]
            outs.append(torch.addmm(bs[-1][e] if ens else bs[-1], h, w_out))
        ctx.save_for_backward(*inputs, *ws)
        ctx.meta = (ens, n_layers, members, xin.dim() == 2, x.dtype, [p.dtype for p in params])
        return torch.stack(outs) if ens else outs[0]

    @staticmethod
    @torch.autograd.function.once_differentiable  # a second derivative through it is an error, never a silent 0
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        ens, n_layers, members, shared_x, x_dtype, p_dtypes = ctx.meta
        saved = ctx.saved_tensors
        inputs, ws = saved[: members * n_layers], saved[members * n_layers :]
        need_x = ctx.needs_input_grad[0]
        need_p = any(ctx.needs_input_grad[3:])
        gw: list[list[torch.Tensor]] = [[] for _ in range(n_layers)]
        gb: list[list[torch.Tensor]] = [[] for _ in range(n_layers)]
        gx: list[torch.Tensor] = []
        for e in range(members):
            g = (grad[e] if ens else grad).to(ws[0].dtype)
            for k in reversed(range(n_layers)):
                h = inputs[e * n_layers + k]
                w = ws[k][e] if ens else ws[k]  # [in, out] (ensemble) or [out, in] (linear)
                if need_p:
                    if k == n_layers - 1:
                        gw[k].append(h.t() @ g if ens else g.t() @ h)
                    else:
                        gw[k].append(_lp(h.t(), g.t(), None, False) if ens else _lp(g.t(), h.t(), None, False))
                    gb[k].append(g.sum(0, keepdim=ens))
                if k == 0 and not need_x:
                    break
                if k == n_layers - 1:
                    gh = g @ (w.t() if ens else w)
                else:
                    gh = _lp(g, w if ens else w.t(), None, False)
                g = torch.ops.aten.threshold_backward(gh, h, 0) if k > 0 else gh
            if need_x:
                gx.append(g)
        grad_x = None
        if need_x:
            # cast back before the sum over members, as the broadcast of an already cast x would sum its grads
            grad_x = torch.stack(gx).to(x_dtype)
            if shared_x:
                grad_x = grad_x.sum(0)
        grads: list[torch.Tensor | None] = []
        for k in range(n_layers):
            for g_list, dt in ((gw[k], p_dtypes[2 * k]), (gb[k], p_dtypes[2 * k + 1])):
                grads.append(((torch.stack(g_list) if ens else g_list[0]).to(dt)) if need_p else None)
        return (grad_x, None, None, *grads)


def relu_mlp(
    x: torch.Tensor, layers: Sequence[nn.Module], dtype: torch.dtype = torch.float32, detach_params: bool = False
) -> torch.Tensor:
    """The output of a ReLU MLP given by its linear layers (all :class:`EnsembleLinear` or all ``nn.Linear``), with
    the hidden layers' matmuls in oneDNN (see above); matmuls in ``dtype`` (float32 or bfloat16), output in ``dtype``.
    ``detach_params``: no gradients for the weights (SAC's actor step through the critic). CPU tensors only; callers
    check :func:`onednn_available`."""
    ens = isinstance(layers[0], EnsembleLinear)
    params: list[torch.Tensor] = []
    for m in layers:
        w, b = m.weight, m.bias
        assert isinstance(w, torch.Tensor) and isinstance(b, torch.Tensor)
        params += [w.detach(), b.detach()] if detach_params else [w, b]
    if not ens and x.dim() != 2:
        raise ValueError(f"relu_mlp of nn.Linear layers takes x [N, in], got {tuple(x.shape)}")
    out: torch.Tensor = _ReluMLP.apply(x, dtype, "ensemble" if ens else "linear", *params)
    return out
