"""Ensembles of MLPs fused into batched matmuls (a leading ensemble axis and ``baddbmm``), the oneDNN forward and
backward of ReLU MLPs that SAC's update runs on a CPU (:func:`relu_mlp`), and for its bfloat16 update weight copies
cast once per optimiser step (:class:`WeightCopies`) with the critics' batched forward and backward on them
(:func:`ensemble_relu_mlp`).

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

from trainer.perf import in_parallel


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


PARALLEL_MIN_SIZE = 128
"""Inside :func:`trainer.perf.products_in_parallel` a product (m x k times k x n, per ensemble member) gets all the
threads only where m, k and n are all at least this. The smaller ones of SAC's update (the input layer's few dozen
features, the heads of 1 or 2|A| units) each took less time on one thread than a second thread's wake-up costs (their
bfloat16 timings on a 2-core AMD EPYC with PASSIVE waiting: 24-103 us on one thread against 76-281 us on two; the
256-wide products took up to 30% less time on two, one of them 5% more)."""


def _product(m: int, k: int, n: int, fn: Callable[..., torch.Tensor], *args: Any) -> torch.Tensor:
    """``fn(*args)``, a product of sizes m x k x n: on all threads where each size is at least PARALLEL_MIN_SIZE."""
    return in_parallel(fn, *args) if min(m, k, n) >= PARALLEL_MIN_SIZE else fn(*args)


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for matrices ([m, k] @ [k, n]) or batches of them, through :func:`_product`."""
    return _product(a.shape[-2], a.shape[-1], b.shape[-1], torch.mm if a.dim() == 2 else torch.bmm, a, b)


def _lp(x: torch.Tensor, w_out_in: torch.Tensor, b: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """oneDNN's ``x @ w_out_in^T + b`` (then ReLU), x [N, in], w_out_in [out, in] (any strides)."""
    op = torch.ops.mkldnn._linear_pointwise
    return _product(x.shape[0], x.shape[1], w_out_in.shape[0], op, x, w_out_in, b, "relu" if relu else "none", [], "")


class _ReluMLP(torch.autograd.Function):
    """Forward and backward of ``E`` ReLU MLPs (hidden layers through oneDNN, the output layer an addmm).

    Inputs: x ([N, in], shared by every member, or [E, N, in]), the compute dtype, the layout, the parameters already
    in the compute dtype (:class:`WeightCopies`, or None: cast here), then weight and bias of every layer in order.
    Layout "ensemble": weights [E, in, out], biases [E, 1, out] (:class:`EnsembleLinear`), output [E, N, out]. Layout
    "linear": weights [out, in], biases [out] (``nn.Linear``, E = 1), output [N, out]. In bfloat16, x, weights and
    biases are cast (as autocast casts them) and gradients go back in the parameters' dtype through the same casts'
    backward.
    """

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        dtype: torch.dtype,
        layout: str,
        copies: Sequence[torch.Tensor] | None,
        *params: torch.Tensor,
    ) -> torch.Tensor:
        ens = layout == "ensemble"
        n_layers = len(params) // 2
        cast = list(copies) if copies is not None else [p.to(dtype) for p in params]
        ws, bs = cast[0::2], cast[1::2]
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
            outs.append(_product(*h.shape, w_out.shape[1], torch.addmm, bs[-1][e] if ens else bs[-1], h, w_out))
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
        need_p = any(ctx.needs_input_grad[4:])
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
                        gw[k].append(_mm(h.t(), g) if ens else _mm(g.t(), h))
                    else:
                        gw[k].append(_lp(h.t(), g.t(), None, False) if ens else _lp(g.t(), h.t(), None, False))
                    gb[k].append(g.sum(0, keepdim=ens))
                if k == 0 and not need_x:
                    break
                if k == n_layers - 1:
                    gh = _mm(g, w.t() if ens else w)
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
        return (grad_x, None, None, None, *grads)


def _layer_params(layers: Sequence[nn.Module], detach: bool) -> list[torch.Tensor]:
    params: list[torch.Tensor] = []
    for m in layers:
        w, b = m.weight, m.bias
        assert isinstance(w, torch.Tensor) and isinstance(b, torch.Tensor)
        params += [w.detach(), b.detach()] if detach else [w, b]
    return params


def relu_mlp(
    x: torch.Tensor,
    layers: Sequence[nn.Module],
    dtype: torch.dtype = torch.float32,
    detach_params: bool = False,
    copies: WeightCopies | None = None,
) -> torch.Tensor:
    """The output of a ReLU MLP given by its linear layers (all :class:`EnsembleLinear` or all ``nn.Linear``), with
    the hidden layers' matmuls in oneDNN (see above); matmuls in ``dtype`` (float32 or bfloat16), output in ``dtype``.
    ``detach_params``: no gradients for the weights (SAC's actor step through the critic). ``copies``: the layers'
    parameters already in ``dtype`` (:func:`layer_copies`), instead of a cast of each in this call. CPU tensors only;
    callers check :func:`onednn_available`."""
    ens = isinstance(layers[0], EnsembleLinear)
    params = _layer_params(layers, detach_params)
    if not ens and x.dim() != 2:
        raise ValueError(f"relu_mlp of nn.Linear layers takes x [N, in], got {tuple(x.shape)}")
    low = None if copies is None else copies.get()
    out: torch.Tensor = _ReluMLP.apply(x, dtype, "ensemble" if ens else "linear", low, *params)
    return out


# ---- low-precision weight copies and the bfloat16 ensemble of SAC's critics
#
# Under autocast every forward casts every weight it uses to bfloat16 (SAC's update: the actor twice and the critics
# three times, about 10 casts of 65,000 to 131,000 numbers each, each an OpenMP parallel region on a CPU). The weights
# change only at an optimiser step, so :class:`WeightCopies` keeps one bfloat16 copy of each and copies it afresh
# once after each step; the forward passes between two steps read the same copy. The values are those of the cast
# (a copy_ into a bfloat16 tensor rounds as ``to`` does), so results are unchanged.


class WeightCopies:
    """``dtype`` copies of ``params``, as :meth:`get` gives them: copied afresh from the parameters (one
    ``torch._foreach_copy_``) when they may be stale, that is after :meth:`invalidate` (whoever steps an optimiser of
    these parameters calls it after the step: fused Adam moves no version counter) or when a parameter's version
    counter moved (an in-place edit: ``copy_``, ``load_state_dict``, ``torch._foreach_lerp_``). Holds the parameters
    themselves, so a deep copy of the module and its copies together stays paired. A write through ``p.data`` moves
    another tensor's counter and goes unseen: call :meth:`invalidate` after one (nothing in the project does it)."""

    def __init__(self, params: Sequence[torch.Tensor], dtype: torch.dtype) -> None:
        self.params = list(params)
        self.copies = [torch.empty(p.shape, dtype=dtype, device=p.device) for p in self.params]
        self._versions: list[int] | None = None  # the parameters' version counters at the last copy; None: stale
        self.refreshes = 0
        """How many times the copies were made (tests)."""

    def invalidate(self) -> None:
        self._versions = None

    def get(self) -> list[torch.Tensor]:
        versions = [p._version for p in self.params]
        if versions != self._versions:
            with torch.no_grad():
                torch._foreach_copy_(self.copies, self.params)
            self._versions = versions
            self.refreshes += 1
        return self.copies


def layer_copies(layers: Sequence[nn.Module], dtype: torch.dtype) -> WeightCopies:
    """:class:`WeightCopies` of the weight and bias of every layer, in the order :func:`relu_mlp` and
    :func:`ensemble_relu_mlp` take them."""
    return WeightCopies(_layer_params(layers, detach=False), dtype)


def _baddbmm(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``torch.baddbmm(b, x, w)``, the broadcast of b filled in the caller's thread and only the product
    :func:`_product` (baddbmm's own fill of its result would be a parallel region of its own)."""
    out = b.expand(x.shape[0], x.shape[1], w.shape[2]).contiguous()
    return _product(x.shape[1], x.shape[2], w.shape[2], out.baddbmm_, x, w)


class _BatchedReluMLP(torch.autograd.Function):
    """Forward and backward of an :class:`EnsembleMLP` with ReLU, all members in one ``baddbmm`` per layer, in the
    dtype of the given weight copies: the computation of the module's forward under autocast (x cast and broadcast to
    every member, ``baddbmm`` of bias, input and weight, ``relu_``), and of autograd's backward through it (the
    products of ``baddbmm``'s derivative, the bias gradient summed over the batch, ReLU's mask, the casts back to the
    parameters' dtype), with the weights cast once per optimiser step instead of in every forward.

    Inputs: x ([N, in], shared by every member, or [E, N, in]), the weight copies (weight and bias of each layer,
    [E, in, out] and [E, 1, out]), then the parameters in the same order (they receive the gradients)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, copies: Sequence[torch.Tensor], *params: torch.Tensor) -> torch.Tensor:
        ws, bs = list(copies[0::2]), list(copies[1::2])
        members = ws[0].shape[0]
        h = x.to(ws[0].dtype)
        if h.dim() == 2:
            h = h.unsqueeze(0).expand(members, -1, -1).contiguous()  # as autocast's cast of the broadcast x
        inputs: list[torch.Tensor] = []
        for k in range(len(ws) - 1):
            inputs.append(h)
            h = _baddbmm(bs[k], h, ws[k]).relu_()
        inputs.append(h)
        out = _baddbmm(bs[-1], h, ws[-1])
        ctx.save_for_backward(*inputs, *ws)
        ctx.meta = (len(ws), x.dim() == 2, x.dtype, [p.dtype for p in params])
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        n_layers, shared_x, x_dtype, p_dtypes = ctx.meta
        saved = ctx.saved_tensors
        inputs, ws = saved[:n_layers], saved[n_layers:]
        need_x = ctx.needs_input_grad[0]
        need_p = any(ctx.needs_input_grad[2:])
        grads: list[torch.Tensor | None] = [None] * (2 * n_layers)
        g = grad.to(ws[0].dtype)
        for k in reversed(range(n_layers)):
            h = inputs[k]
            if need_p:
                grads[2 * k] = _mm(h.transpose(1, 2), g).to(p_dtypes[2 * k])
                grads[2 * k + 1] = g.sum(1, keepdim=True).to(p_dtypes[2 * k + 1])
            if k == 0 and not need_x:
                break
            gh = _mm(g, ws[k].transpose(1, 2))
            g = torch.ops.aten.threshold_backward(gh, h, 0) if k > 0 else gh
        grad_x = None
        if need_x:
            grad_x = g.to(x_dtype)  # cast back before the sum over members, as autocast's cast of the broadcast x
            if shared_x:
                grad_x = grad_x.sum(0)
        return (grad_x, None, *grads)


def ensemble_relu_mlp(
    x: torch.Tensor, net: EnsembleMLP, copies: WeightCopies, detach_params: bool = False
) -> torch.Tensor:
    """``net``'s output [E, N, out] (a ReLU :class:`EnsembleMLP`) computed by :class:`_BatchedReluMLP` in the dtype of
    ``copies`` (:func:`layer_copies` of ``[*net.hidden, net.head]``). ``detach_params``: no weight gradients."""
    assert net.activation is torch.relu_, "ensemble_relu_mlp runs ReLU MLPs only"
    params = _layer_params([*net.hidden, net.head], detach_params)
    out: torch.Tensor = _BatchedReluMLP.apply(x, copies.get(), *params)
    return out
