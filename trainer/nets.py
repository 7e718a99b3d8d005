"""Ensembles of MLPs fused into batched matmuls (a leading ensemble axis and ``baddbmm``).

Used for SAC's twin critics (E=2) and the reward model's ensemble (E=3): one kernel call per layer for all members
instead of one per member.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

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
