r"""A model-free adaptive (MFAC-style) incremental controller: the classical anchor.

Compact-form dynamic linearisation (Hou and Jin's model-free adaptive control) applied to
the error system: with the one-step reference :math:`s_{d,k}` (the twin's response to the
intended action) and the residual :math:`\rho_k = a_k - a_{d,k}`, the error is described
only by a pseudo-Jacobian, :math:`\Delta e_{k+1} \approx \Phi_k \Delta \rho_k`, estimated
online from the measured increments by normalised least mean squares (projection
algorithm),

.. math::

    \Phi_k = \Phi_{k-1} + \eta \frac{(\Delta e_k - \Phi_{k-1} \Delta \rho_{k-1}) \Delta \rho_{k-1}^T}
                                   {\mu + \|\Delta \rho_{k-1}\|^2},

reset to its initial value (the twin's input matrix) when it degenerates. (Regressing the
state increments :math:`\Delta s` on :math:`\Delta a` directly, the textbook form, is biased
by the robot's own drift and diverged on the linear test bed.) The residual increment is
the MFAC law

.. math::

    \Delta a_{e,k} = -\rho \frac{\Phi_k^T W e_k}{\lambda + \|\Phi_k\|^2},

on the error :math:`e_k = s_k - s_{d,k}` against the same reference as the residual
controller (the twin's response to the intended action), with the same increment form,
bounds and anti-windup: :math:`a_k = \mathrm{sat}(a_{k-1} + \Delta a_{d,k} + \Delta a_{e,k})`.
No learned input matrix, no identification of it against a model, no Riccati gain: that is
what the comparison isolates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dimctrl.baselines.twin import Twin, error_scale
from dimctrl.config import check_types
from dimctrl.errors import ControllerError, refuse_copy
from dimctrl.observations import check_single_observation


@dataclass(frozen=True)
class MFACConfig:
    """Settings of the MFAC baseline (errors normalised by the twin's scale, actions by half-range)."""

    step: float = 0.5
    """eta, the NLMS step of the pseudo-Jacobian (0 < eta <= 2 for convergence)."""
    mu: float = 1e-3
    """Regularisation of the NLMS denominator."""
    rho: float = 0.5
    """Gain of the control law."""
    lam: float = 1.0
    """Regularisation of the control law (larger: smaller, smoother increments)."""
    du_max: float = 0.1
    """Bound of each residual increment, as a fraction of the actuator range."""
    reset_below: float = 1e-4
    """Reset the pseudo-Jacobian to its initial value when its norm falls below this."""

    def __post_init__(self) -> None:
        check_types(self)
        if not 0 < self.step <= 2 or self.mu <= 0 or self.rho <= 0 or self.lam <= 0 or not 0 < self.du_max <= 1:
            raise ValueError("MFAC needs 0 < step <= 2, mu, rho, lam > 0 and 0 < du_max <= 1")


@dataclass(frozen=True)
class MFACDiagnostics:
    """The last ``compute()`` call (the fields every controller's diagnostics share first)."""

    tracking_error: float
    """RMS of the normalised error against the twin's predicted nominal response."""
    clipped: bool
    """Whether the increment bound or the actuator range cut the residual."""
    pseudo_jacobian_norm: float
    resets: int
    gain: None = None
    """MFAC identifies no input gain."""


class MFACController:
    """Pretrained policy plus the MFAC residual.

    Parameters
    ----------
    policy : callable
        ``obs -> action`` (the pretrained policy).
    twin : Twin
        Gives the reference (its response to the intended action) and the initial
        pseudo-Jacobian (its ``B`` at the first state).
    action_low, action_high : array_like
        The actuator range.
    config : MFACConfig
    """

    def __init__(self, policy: Any, twin: Twin, action_low: Any, action_high: Any, config: MFACConfig | None = None):
        self.policy, self.twin, self.config = policy, twin, config or MFACConfig()
        self.n, self.m = int(twin.obs_dim), int(twin.action_dim)
        self.low, self.high = np.asarray(action_low, float), np.asarray(action_high, float)
        if self.low.shape != (self.m,) or not np.all(self.low < self.high):
            raise ControllerError(f"action bounds must be ({self.m},) with low < high")
        self._half = 0.5 * (self.high - self.low)
        self._scale, self._inv_scale = error_scale(twin)
        self.diagnostics: MFACDiagnostics | None = None
        self._ready = False

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise refuse_copy("MFACController")

    def reset(self, obs: Any, state: Any = None, prev_action: Any | None = None) -> None:
        """Start an episode (``state``: not used, MFAC works on observations; ``prev_action``:
        the action before it, default zeros)."""
        s = self._check(obs)
        prev = np.zeros(self.m) if prev_action is None else np.asarray(prev_action, float)
        self._a_prev = np.clip(prev, self.low, self.high)
        self._rho = np.zeros(self.m)  # normalised residual of the last applied action
        self._drho: np.ndarray | None = None
        self._e_prev: np.ndarray | None = None
        self._s_ref: np.ndarray | None = None
        B = self.twin.local(s, self._a_prev, with_A=False).B
        self._phi0 = B * self._half[None, :] / self._scale[:, None]  # normalised units
        self._phi = self._phi0.copy()
        self._resets = 0
        self._ready = True

    def compute(self, obs: Any, state: Any = None) -> np.ndarray:
        """The action for ``obs`` (``state`` is not used): finite, inside the actuator range."""
        if not self._ready:
            raise ControllerError("call reset(obs) before compute(obs)")
        cfg = self.config
        s = self._check(obs)
        seen = (s, self._a_prev) if getattr(self.policy, "incremental", False) else (s,)  # an incremental policy
        a_d = np.clip(np.asarray(self.policy(*seen), float).reshape(-1), self.low, self.high)
        e = np.zeros(self.n) if self._s_ref is None else (s - self._s_ref) * self._inv_scale
        if self._e_prev is not None and self._drho is not None:  # NLMS on the last increments
            de, dr = e - self._e_prev, self._drho
            self._phi = self._phi + cfg.step * np.outer(de - self._phi @ dr, dr) / (cfg.mu + float(dr @ dr))
            if np.linalg.norm(self._phi) < cfg.reset_below or not np.all(np.isfinite(self._phi)):
                self._phi, self._resets = self._phi0.copy(), self._resets + 1
        bound = 2.0 * cfg.du_max
        du_e = np.clip(-cfg.rho * (self._phi.T @ e) / (cfg.lam + float(np.sum(self._phi**2))), -bound, bound)
        action = np.clip(a_d + (self._rho + du_e) * self._half, self.low, self.high)
        if not np.all(np.isfinite(action)):
            action = a_d.copy()
        rho = (action - a_d) / self._half  # from the applied action: anti-windup
        self._drho, self._rho, self._e_prev = rho - self._rho, rho, e
        self._s_ref = self.twin.predict(s, self._a_prev, a_d)
        self._a_prev = action
        saturated = bool(np.any(np.abs(du_e) >= bound * (1 - 1e-6)) or np.any(action != a_d + rho * self._half))
        self.diagnostics = MFACDiagnostics(
            float(np.sqrt(np.mean(e**2))), saturated, float(np.linalg.norm(self._phi)), self._resets
        )
        return action

    act = compute

    def _check(self, obs: Any) -> np.ndarray:
        return check_single_observation(obs, self.n, "MFACController")
