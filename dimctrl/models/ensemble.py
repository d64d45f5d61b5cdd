"""MBPO's dynamics model: a probabilistic ensemble (Janner et al. 2019; Chua et al. 2018).

Seven members, five elites, four hidden layers of 200 with swish (SiLU), Gaussian outputs
for the standardised state change with learned soft bounds on the log-variance. All members
are evaluated as one batched network (:class:`~dimctrl.networks.EnsembleMLP`), each trained
on its own shuffled batches. Elites are the members with the lowest held-out error.

It exposes the same ``predict / loss / errors / linearize`` interface as
:class:`~dimctrl.models.incremental.IncrementalModel`, so it can be fitted, benchmarked and
used for rollouts the same way; ``predict`` returns the elites' mean prediction (or a
sample, for rollouts).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from dimctrl.config import EnsembleConfig
from dimctrl.models.data import TransitionData
from dimctrl.models.incremental import standardised_change
from dimctrl.models.jacobian import linearize as jacobians
from dimctrl.networks import EnsembleMLP


class ProbabilisticEnsemble(nn.Module):
    """A Gaussian ensemble over ``s' - s`` given ``(s, a)``.

    Parameters
    ----------
    obs_dim, action_dim : int
        State and action widths.
    config : EnsembleConfig
        Members, elites and widths.
    """

    elite_idx: Tensor
    s_mean: Tensor
    s_std: Tensor
    a_mean: Tensor
    a_std: Tensor
    d_std: Tensor

    def __init__(self, obs_dim: int, action_dim: int, config: EnsembleConfig) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        e, n = config.members, obs_dim
        self.net = EnsembleMLP(e, obs_dim + action_dim, 2 * n, config.hidden, activation=nn.SiLU)
        self.max_logvar = nn.Parameter(torch.full((1, 1, n), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, 1, n), -10.0))
        self.register_buffer("elite_idx", torch.arange(config.elites))
        for name, size in (("s_mean", n), ("s_std", n), ("a_mean", action_dim), ("a_std", action_dim), ("d_std", n)):
            self.register_buffer(name, torch.zeros(size) if name.endswith("mean") else torch.ones(size))

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch dimension the fitter gives each member its own data along."""
        return (self.config.members,)

    def set_normalizer(self, data: TransitionData) -> None:
        """Set input and output scales from data (the ensemble sees a_t only)."""
        for name, value in data.scales(with_prev_action=False).items():
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    def _gaussian(self, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """Standardised mean and log-variance ``(E, B, n)``; inputs ``(B, .)`` or ``(E, B, .)``."""
        x = torch.cat([(s - self.s_mean) / self.s_std, (a - self.a_mean) / self.a_std], -1)
        mean, logvar = self.net(x).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict(self, s: Tensor, a_prev: Tensor, a: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Next states ``(B, n)``: the elites' mean; with a generator, a sample from a random elite."""
        mean, logvar = self._gaussian(s, a)
        if generator is None:
            delta = mean[self.elite_idx].mean(0)
        else:
            pick = self.elite_idx[torch.randint(0, len(self.elite_idx), (s.shape[0],), generator=generator)]
            rows = torch.arange(s.shape[0], device=s.device)
            mu, std = mean[pick, rows], (0.5 * logvar[pick, rows]).exp()
            delta = mu + std * torch.randn(mu.shape, generator=generator, device=mu.device)
        return s + delta * self.d_std

    def rsample(self, s: Tensor, a: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Next states ``(E, B, n)``, one reparameterised sample per member (gradients reach
        the weights): ``s + (mean + std * eps) * d_std``."""
        mean, logvar = self._gaussian(s, a)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device)
        return s + (mean + (0.5 * logvar).exp() * eps) * self.d_std

    def loss(self, s: Tensor, a_prev: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """Gaussian negative log-likelihood, inputs ``(E, B, .)`` (one batch per member)."""
        mean, logvar = self._gaussian(s, a)
        target = standardised_change(s_next - s, self.d_std)
        moving = (self.d_std > 0).to(mean.dtype)  # held-constant coordinates add nothing
        nll = (((mean - target).square() * torch.exp(-logvar) + logvar) * moving).mean((1, 2)).sum()
        return nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    def errors(self, s: Tensor, a_prev: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """Per-member mean squared error of the standardised state change ``(E,)``."""
        mean, _ = self._gaussian(s, a)
        moving = (self.d_std > 0).to(mean.dtype)
        return ((mean - standardised_change(s_next - s, self.d_std)).square() * moving).mean((1, 2))

    def select_elites(self, errors: Tensor) -> None:
        """Keep the ``elites`` members with the lowest held-out error."""
        self.elite_idx.copy_(torch.argsort(errors)[: self.config.elites])

    def linearize(self, s: np.ndarray, a_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians of the elites' mean prediction at ``a = a_prev``."""
        return jacobians(self, s, a_prev, self.d_std.device)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
