"""The squashed-Gaussian actor shared by SAC training and saved policies."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dimctrl.networks import EnsembleMLP, mlp

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class TanhGaussianActor(nn.Module):
    """Policy ``a = tanh(mu(s) + sigma(s) * eps)`` in the normalised action box ``[-1, 1]^m``.

    Parameters
    ----------
    obs_dim, action_dim : int
        Observation and action widths.
    hidden : tuple of int
        Hidden layer widths of the shared trunk.
    log_std_bounds : tuple of float
        ``log sigma`` is squashed smoothly into this interval.
    members : int
        0: one actor on ``(B, obs_dim)``. E > 0: E independent actors evaluated as one
        batched network (:class:`~dimctrl.networks.EnsembleMLP`) on ``(E, B, obs_dim)``, as
        for several seeds trained in one process.

    Notes
    -----
    The network outputs ``(mu, log sigma)``. The log density of the squashed sample uses
    the change of variables ``log pi(a) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2)``,
    with the stable identity ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
    Mapping from ``[-1, 1]`` to the environment's bounds is left to the caller.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: tuple[int, ...],
        log_std_bounds: tuple[float, float],
        members: int = 0,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.hidden = tuple(hidden)
        self.log_std_bounds = (float(log_std_bounds[0]), float(log_std_bounds[1]))
        self.members = members
        width = 2 * action_dim
        self.net: nn.Module = (
            mlp(obs_dim, width, hidden) if members == 0 else EnsembleMLP(members, obs_dim, width, hidden)
        )
        lo, hi = log_std_bounds
        # log sigma = log_std_mid + log_std_half * tanh(raw): the bounds' midpoint and half-range.
        self.log_std_mid = 0.5 * (hi + lo)
        self.log_std_half = 0.5 * (hi - lo)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Return the pre-squash mean and log standard deviation, each ``(B, action_dim)``
        (``(E, B, action_dim)`` for E members)."""
        mu, raw = self.net(obs).chunk(2, dim=-1)
        return mu, self.log_std_mid + self.log_std_half * torch.tanh(raw)

    def sample(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """A reparameterised action for standard normal ``noise`` and its log density.

        Parameters
        ----------
        obs : Tensor
            ``(B, obs_dim)``.
        noise : Tensor
            ``(B, action_dim)`` standard normal draws (the caller owns the generator).

        Returns
        -------
        action : Tensor
            ``(B, action_dim)`` in ``[-1, 1]``.
        log_prob : Tensor
            ``(B,)``, the log density of ``action`` under the squashed Gaussian.
        """
        mu, log_std = self(obs)
        u = torch.addcmul(mu, log_std.exp(), noise)
        log_prob = -0.5 * noise.square() - log_std - _HALF_LOG_2PI
        log_prob = log_prob - 2.0 * (_LOG_2 - u - nn.functional.softplus(-2.0 * u))
        return torch.tanh(u), log_prob.sum(-1)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The mode of the squashed Gaussian, ``tanh(mu(s))``, in ``[-1, 1]``."""
        mu, _ = self(obs)
        return torch.tanh(mu)
