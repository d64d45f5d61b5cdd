"""Neural network building blocks shared by agents and models.

The twin critics of SAC (and, later, probabilistic model ensembles) are evaluated as
one batched network: every layer holds a weight tensor of shape ``(E, in, out)`` and is
applied with a single ``baddbmm``, so E members cost one kernel launch per layer rather
than E.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn


class EnsembleLinear(nn.Module):
    """A bank of ``ensemble_size`` independent affine layers applied in one call.

    Parameters
    ----------
    ensemble_size : int
        Number of members E.
    in_features, out_features : int
        Input and output widths of each member.

    Notes
    -----
    Input shape ``(E, B, in_features)``, output ``(E, B, out_features)``. Each member is
    initialised exactly like :class:`torch.nn.Linear` (uniform in ``±1/sqrt(in_features)``).
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, detach_params: bool = False) -> Tensor:
        """Apply every member to its slice of ``x``.

        Parameters
        ----------
        x : Tensor
            Shape ``(E, B, in_features)``.
        detach_params : bool
            Use detached weights, so gradients flow to ``x`` but not to this layer.
        """
        w, b = (self.weight.detach(), self.bias.detach()) if detach_params else (self.weight, self.bias)
        if self.out_features == 1:
            # A batched matrix-vector product is slow on CPU (a skinny gemm, forward and
            # backward); a dot product along the last axis is several times faster.
            return torch.linalg.vecdot(x, w.transpose(1, 2)).unsqueeze(-1) + b
        return torch.baddbmm(b, x, w)

    def extra_repr(self) -> str:
        return f"ensemble_size={self.ensemble_size}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleMLP(nn.Module):
    """E independent MLPs with ReLU hidden layers, evaluated as one batched network.

    Parameters
    ----------
    ensemble_size : int
        Number of members E.
    in_features, out_features : int
        Input and output widths.
    hidden : tuple of int
        Hidden layer widths.
    activation : type of nn.Module
        Hidden activation (``nn.ReLU`` by default).
    """

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        hidden: tuple[int, ...],
        activation: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        sizes = (in_features, *hidden, out_features)
        self.ensemble_size = ensemble_size
        self.layers = nn.ModuleList(EnsembleLinear(ensemble_size, i, o) for i, o in itertools.pairwise(sizes))
        self.activation = _activation(activation)

    def forward(self, x: Tensor, detach_params: bool = False) -> Tensor:
        """Map ``(E, B, in)`` (or ``(B, in)``, shared by all members) to ``(E, B, out)``."""
        if x.dim() == 2:
            # A contiguous copy is cheap here and oneDNN multiplies it faster than a stride-0 view.
            x = x.expand(self.ensemble_size, *x.shape).contiguous()
        for i, layer in enumerate(self.layers):
            x = layer(x, detach_params)
            if i < len(self.layers) - 1:
                x = self.activation(x)
        return x


def mlp(
    in_features: int, out_features: int, hidden: tuple[int, ...], activation: type[nn.Module] = nn.ReLU
) -> nn.Sequential:
    """A plain MLP: ``Linear -> activation`` for each hidden width, then a linear output."""
    sizes = (in_features, *hidden)
    layers: list[nn.Module] = []
    for i, o in itertools.pairwise(sizes):
        layers += [nn.Linear(i, o), _activation(activation)]
    layers.append(nn.Linear(sizes[-1], out_features))
    return nn.Sequential(*layers)


def _activation(cls: type[nn.Module]) -> nn.Module:
    # ReLU in place saves an allocation per layer; SiLU in place is slower (autograd
    # must keep a copy of its input), so other activations run out of place.
    return nn.ReLU(inplace=True) if cls is nn.ReLU else cls()
