"""The deep incremental model (seed paper, section 4) in its forms.

All forms predict ``s_{t+1}`` from ``(s_t, a_{t-1}, a_t)``; with ``da = a_t - a_{t-1}``:

==========  ==============================================  =======================================
form        prediction                                      note
==========  ==============================================  =======================================
``paper``   ``s + L(x) da``                                 the paper's eq. (learned model); ``x``
                                                            is configurable (default ``s, a_{t-1}``;
                                                            adding ``a_t`` lets it represent drift,
                                                            at the price of nonlinearity in ``da``)
``affine``  ``s + g(s, a_{t-1}) + L(s, a_{t-1}) da``        exactly linear in ``da``; the default
``delta``   ``s + f(s, a_t)``                               plain delta MLP, for comparison
==========  ==============================================  =======================================

The paper's literal form predicts ``s' = s`` when ``da = 0``, so it cannot represent a
robot that keeps moving under a constant action (drift); the affine form adds the drift
``g`` and keeps ``B = L`` exact for controllers. ``diagonal=True`` makes a square ``L``
diagonal (the paper's remark for fully actuated systems). A prior ``L0`` (the paper's
remark on initial values) makes the network learn ``L - L0``, starting at ``L = L0``.

Normalisation lives inside the model: inputs are standardised, the network's ``L`` maps
standardised ``da`` to standardised ``ds``, and the loss is the squared error of the state
change in units of its standard deviation (1.0 = "predict no change"). A coordinate the
data holds constant (``d_std = 0``, see :meth:`TransitionData.scales
<dimctrl.models.data.TransitionData.scales>`) is predicted constant and left out of the loss.

With ``loss="nll"`` the network also outputs a log-variance ``v`` per coordinate of the
standardised change ``z`` (from the same inputs, soft-bounded between learned limits as in
MBPO's ensemble) and is fitted by the Gaussian negative log-likelihood
``mean((z_hat - z)^2 exp(-v) + v)``. The prediction is still the mean, of the same form, so
``L`` and the Jacobians keep their meaning. The variance only reweights the fit: rows whose
change is hard to predict (an episode's fall) weigh less, so the steps a balancing policy
makes are predicted more closely. The held-out error for early stopping stays the squared error.

With ``members=E > 1`` the model is an ensemble of E such networks, evaluated as one batched
network and fitted each on its own minibatches (as MBPO's ensemble). :meth:`predict` and
:meth:`parts` give the members' mean; being an average of predictions affine in ``da``, the
mean is affine in ``da`` with ``L`` the mean of the members' gains, so it is a deep
incremental model of the same form. Averaging cancels much of each network's own error: on
InvertedDoublePendulum the mean of five members fitted by their likelihood predicts the
latest transitions about three times more closely (median error) than one such network
(docs/models.md).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dimctrl.config import ModelConfig
from dimctrl.models.data import TransitionData
from dimctrl.models.jacobian import linearize as jacobians
from dimctrl.networks import EnsembleMLP, mlp


def standardised_change(change: Tensor, d_std: Tensor) -> Tensor:
    """``change / d_std`` per coordinate, 0 where ``d_std`` is 0 (a coordinate held constant)."""
    moving = d_std > 0
    return change * torch.where(moving, 1.0 / torch.where(moving, d_std, 1.0), 0.0)


class IncrementalModel(nn.Module):
    """A deep incremental dynamics model ``s' = s + ... + L da``.

    Parameters
    ----------
    obs_dim, action_dim : int
        State (observation) and action widths ``n`` and ``m``.
    config : ModelConfig
        Form and architecture.
    prior : array_like, optional
        ``L0``, an ``(n, m)`` prior for ``L`` (forms paper and affine).

    Notes
    -----
    Call :meth:`set_normalizer` with training data before fitting.
    """

    L0: Tensor
    s_mean: Tensor
    s_std: Tensor
    a_mean: Tensor
    a_std: Tensor
    d_std: Tensor

    def __init__(self, obs_dim: int, action_dim: int, config: ModelConfig, prior: np.ndarray | None = None) -> None:
        super().__init__()
        n, m = obs_dim, action_dim
        self.obs_dim, self.action_dim, self.config = n, m, config
        if config.diagonal and n != m:
            raise ValueError(f"a diagonal L needs as many state coordinates as actions, got n={n}, m={m}")
        if config.form == "delta" and prior is not None:
            raise ValueError("the delta form has no L to put a prior on")
        widths = {"s": n, "a_prev": m, "a": m}
        inputs = ("s", "a") if config.form == "delta" else config.inputs
        self.inputs = inputs
        self._l_size = n if config.diagonal else n * m
        self._mean_size = {"paper": self._l_size, "affine": self._l_size + n, "delta": n}[config.form]
        out = self._mean_size + (n if config.loss == "nll" else 0)
        width = sum(widths[i] for i in inputs)
        self.net: nn.Module
        if config.members > 1:
            self.net = EnsembleMLP(config.members, width, out, config.hidden, activation=nn.SiLU)
        else:
            self.net = mlp(width, out, config.hidden, activation=nn.SiLU)
        if config.loss == "nll":
            self.max_logvar = nn.Parameter(torch.full((n,), 0.5))
            self.min_logvar = nn.Parameter(torch.full((n,), -10.0))
        l0 = np.zeros((n, m), np.float32) if prior is None else np.asarray(prior, np.float32)
        if l0.shape != (n, m):
            raise ValueError(f"prior L0 must have shape ({n}, {m}), got {l0.shape}")
        if prior is not None:
            last = self.net.layers[-1] if isinstance(self.net, EnsembleMLP) else self.net[-1]
            for param in (last.weight, last.bias):  # start exactly at L = L0 (and g = 0)
                nn.init.zeros_(param)  # type: ignore[arg-type]
        self.register_buffer("L0", torch.as_tensor(l0))
        for name, size in (("s_mean", n), ("s_std", n), ("a_mean", m), ("a_std", m), ("d_std", n)):
            self.register_buffer(name, torch.zeros(size) if name.endswith("mean") else torch.ones(size))

    # -- normalisation -----------------------------------------------------------------------

    def set_normalizer(self, data: TransitionData) -> None:
        """Set input and output scales from data (:meth:`TransitionData.scales`)."""
        for name, value in data.scales(with_prev_action=True).items():
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    # -- the model -----------------------------------------------------------------------------

    def _features(self, s: Tensor, a_prev: Tensor, a: Tensor | None) -> Tensor:
        parts = []
        for name in self.inputs:
            if name == "s":
                parts.append((s - self.s_mean) / self.s_std)
            else:
                x = a_prev if name == "a_prev" else a
                if x is None:
                    raise ValueError(f"this model's networks take a_t as input; pass a (form {self.config.label})")
                parts.append((x - self.a_mean) / self.a_std)
        return torch.cat(parts, -1)

    def _gain(self, raw: Tensor) -> Tensor:
        n, m = self.obs_dim, self.action_dim
        scale = self.d_std[:, None] / self.a_std[None, :]  # maps standardised da to physical ds
        if self.config.diagonal:
            return self.L0 + torch.diag_embed(raw) * scale
        return self.L0 + raw.reshape(*raw.shape[:-1], n, m) * scale

    def parts(self, s: Tensor, a_prev: Tensor, a: Tensor | None = None) -> tuple[Tensor | None, Tensor | None]:
        """The drift ``g`` ``(B, n)`` and gain ``L`` ``(B, n, m)`` in physical units.

        For the delta form both are None (it has no such structure; use :meth:`linearize`).
        """
        if self.config.form == "delta":
            return None, None
        drift, gain = self._parts(self.net(self._features(s, a_prev, a)))
        if self.ensemble:  # the members' mean
            return (None if drift is None else drift.mean(0)), gain.mean(0)
        return drift, gain

    @property
    def ensemble(self) -> bool:
        """Whether the model averages several member networks (``members > 1``)."""
        return self.config.members > 1

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch dimension along which the fitter gives each member its own rows."""
        return (self.config.members,) if self.ensemble else ()

    def _parts(self, out: Tensor) -> tuple[Tensor | None, Tensor]:
        gain = self._gain(out[..., : self._l_size])
        drift = out[..., self._l_size : self._mean_size] * self.d_std if self.config.form == "affine" else None
        return drift, gain

    def _mean(self, out: Tensor, s: Tensor, a_prev: Tensor, a: Tensor) -> Tensor:
        if self.config.form == "delta":
            return s + out[..., : self._mean_size] * self.d_std
        drift, gain = self._parts(out)
        nxt = s + (gain @ (a - a_prev).unsqueeze(-1)).squeeze(-1)
        return nxt + drift if drift is not None else nxt

    def predict(self, s: Tensor, a_prev: Tensor, a: Tensor) -> Tensor:
        """Next states ``(B, n)`` for states ``(B, n)``, previous and current actions ``(B, m)``
        (the members' mean for an ensemble)."""
        nxt = self._mean(self.net(self._features(s, a_prev, a)), s, a_prev, a)
        return nxt.mean(0) if self.ensemble else nxt

    def _per_member(self, x: Tensor) -> Tensor:
        """Mean over rows and coordinates: a scalar, or ``(E,)`` for an ensemble."""
        return x.mean((-2, -1)) if self.ensemble else x.mean()

    def loss(self, s: Tensor, a_prev: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """The training loss: the mean squared error of the predicted state change, per
        coordinate in units of its std, or (``loss="nll"``) its Gaussian negative
        log-likelihood under the learned variance. An ensemble takes inputs ``(E, B, .)``,
        one batch per member, and sums its members' losses."""
        out = self.net(self._features(s, a_prev, a))
        z = standardised_change(self._mean(out, s, a_prev, a) - s_next, self.d_std)
        if self.config.loss == "mse":
            return self._per_member(z.square()).sum()
        logvar = self._logvar(out)
        moving = (self.d_std > 0).to(z.dtype)  # held-constant coordinates add nothing
        nll = self._per_member((z.square() * torch.exp(-logvar) + logvar) * moving).sum()
        return nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    def _logvar(self, out: Tensor) -> Tensor:
        logvar = out[..., self._mean_size :]
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        return self.min_logvar + F.softplus(logvar - self.min_logvar)

    def variance(self, s: Tensor, a_prev: Tensor, a: Tensor) -> Tensor:
        """The learned variance ``(B, n)`` of the next state (physical units; 0 on held-constant
        coordinates), for a model fitted with ``loss="nll"``.

        Raises
        ------
        ValueError
            If the model was fitted by the squared error: it has no variance.
        """
        if self.config.loss != "nll":
            raise ValueError(f"a model with loss {self.config.loss!r} predicts no variance; fit one with loss='nll'")
        out = self.net(self._features(s, a_prev, a))
        var = self._logvar(out).exp() * self.d_std.square()
        if not self.ensemble:
            return var
        means = self._mean(out, s, a_prev, a)  # total variance: within members plus between them
        return var.mean(0) + means.var(0, unbiased=False)

    def errors(self, s: Tensor, a_prev: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """Mean squared error of the standardised state change for early stopping: a scalar,
        or one per member ``(E,)`` for an ensemble."""
        nxt = self._mean(self.net(self._features(s, a_prev, a)), s, a_prev, a)
        return self._per_member(standardised_change(nxt - s_next, self.d_std).square())

    # -- for controllers -----------------------------------------------------------------------

    def linearize(self, s: np.ndarray, a_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians of the prediction at ``a_t = a_{t-1}``: ``A = ds'/ds``, ``B = ds'/da_t``.

        For the affine form ``B = L(s, a_{t-1})`` and ``A = I + dg/ds``; for the paper
        form with inputs ``(s, a_{t-1})``, ``A = I`` and ``B = L``; for the delta form
        they are the Jacobians of ``s + f(s, a)``.

        Returns
        -------
        A : ndarray
            ``(n, n)``.
        B : ndarray
            ``(n, m)``.
        """
        return jacobians(self, s, a_prev, self.L0.device)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
