r"""An online correction of the twin, linear in features of (s, a), by recursive least squares.

The predictor of the real robot is the twin (with its identified physical parameters) plus

.. math::

    c(s, a) = \Theta\,\phi(s, a), \qquad \phi(s, a) = [s;\ a;\ 1],

fitted to the robot's own one-step prediction errors :math:`r_k = s_{k+1} - \hat f(s_k, a_k)`
by exponentially weighted recursive least squares (forgetting :math:`\lambda`), starting
from the prior :math:`\Theta = 0` (the twin as it is) with covariance :math:`P_0 = p_0 I`.
The covariance's trace is capped at its initial value, so a robot that sits still (no
excitation) cannot wind it up under forgetting. Each correction is clipped to ``bound``
times the typical one-step change. The correction is *used* only once it has earned it:
after at least as many steps as it has parameters per coordinate, and while its one-step
predictions over the recent window (each made before learning from that step) are better
than the uncorrected ones by ``trust_ratio``; until then :meth:`__call__` returns zero. (An
early estimate from a handful of steps of an unstable robot is wild: measured on
InvertedDoublePendulum with the weakened motor, using the correction from the first steps
dropped the poles within 9 steps from 2 of 3 starts.) A reset rule puts the prior back when
the corrected prediction has been worse than the uncorrected one over a whole window.

The state (:meth:`state_dict`) is two arrays and a counter; it can be kept across episodes
(a real robot runs many) and saved.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from dimctrl.config import check_types


@dataclass(frozen=True)
class CorrectionConfig:
    """Settings of the online twin correction."""

    enabled: bool = False
    """Identify and use the correction. Off by default: on top of the identified physical
    parameters it cost InvertedDoublePendulum under 20x damping 2 of 10 episodes (MPC, seeds
    0-9: 7 held with it, 9 without); it is what remains for mismatches outside the simulator's
    parameters."""
    forgetting: float = 0.995
    """Exponential forgetting per step (memory of about 1 / (1 - forgetting) steps)."""
    prior_variance: float = 100.0
    """Initial covariance p0 of each parameter (larger: trust the first data more)."""
    bound: float = 20.0
    """Largest correction per coordinate, in typical one-step changes."""
    reset_window: int = 50
    """Steps over which corrected and uncorrected predictions are compared."""
    reset_ratio: float = 1.5
    """Reset when the corrected error exceeds this multiple of the uncorrected one."""
    trust_ratio: float = 0.5
    """Use the correction while its windowed error is below this multiple of the uncorrected one."""
    trust_window: int = 50
    """Steps over which trust is judged (the latest ones; at most reset_window)."""
    floor: float = 0.05
    """Errors below this size (RMS over the coordinates, in typical one-step changes) carry no
    verdict: a robot that balances quietly neither earns nor loses the correction's trust
    (without it, long quiet stretches of InvertedDoublePendulum reset a correction that the
    next disturbance needed)."""

    def __post_init__(self) -> None:
        check_types(self)
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError("config field 'forgetting' must be in (0, 1]")
        if self.prior_variance <= 0 or self.bound <= 0:
            raise ValueError("config fields 'prior_variance' and 'bound' must be positive")
        if self.reset_window < 2 or self.reset_ratio <= 1.0:
            raise ValueError("config fields need reset_window >= 2 and reset_ratio > 1")
        if not 0.0 < self.trust_ratio <= 1.0:
            raise ValueError("config field 'trust_ratio' must be in (0, 1]")


class TwinCorrection:
    r"""Recursive least-squares estimate of :math:`\Theta` in :math:`c(s, a) = \Theta [s; a; 1]`.

    Parameters
    ----------
    n, m : int
        State and action widths.
    scale : ndarray
        ``(n,)`` typical one-step change per coordinate (bounds the correction).
    config : CorrectionConfig
        Forgetting, prior, bound and reset rule.
    """

    def __init__(self, n: int, m: int, scale: np.ndarray, config: CorrectionConfig) -> None:
        self.n, self.m, self.config = n, m, config
        self._limit = config.bound * np.asarray(scale, float)
        self._weight = 1.0 / np.asarray(scale, float)
        self.resets = 0
        self.reset()

    def reset(self, basis: np.ndarray | None = None) -> None:
        """Back to the prior: no correction.

        ``basis`` records what the prediction it corrects is made with (the horizon residual's
        identified physical scales): a correction fitted on top of one basis counts a change of
        it twice, so its owner resets it when the basis moves (kept as given; None: none)."""
        self.basis = None if basis is None else np.array(basis, float)
        p = self.n + self.m + 1
        self.theta = np.zeros((self.n, p))
        self.P = np.eye(p) * self.config.prior_variance
        self._trace_cap = float(np.trace(self.P))
        self._window: deque[tuple[float, float]] = deque(maxlen=self.config.reset_window)
        self.updates = 0
        self.trusted = False

    @property
    def state_jacobian(self) -> np.ndarray:
        """``(n, n)`` the derivative of the correction in use with respect to the state."""
        return self.theta[:, : self.n] if self.trusted else np.zeros((self.n, self.n))

    @property
    def action_jacobian(self) -> np.ndarray:
        """``(n, m)`` the derivative of the correction in use with respect to the action."""
        return self.theta[:, self.n : self.n + self.m] if self.trusted else np.zeros((self.n, self.m))

    def __call__(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The correction in use for states ``(B, n)`` or ``(n,)`` and actions of the same batch shape."""
        if not self.trusted:
            return np.zeros(np.shape(s))
        phi = np.concatenate([s, a, np.ones((*np.shape(s)[:-1], 1))], -1)
        out: np.ndarray = np.clip(phi @ self.theta.T, -self._limit, self._limit)
        return out

    def update(self, s: np.ndarray, a: np.ndarray, residual: np.ndarray) -> bool:
        """Learn from one step: ``residual`` = measured next state minus the uncorrected prediction.

        Returns True if the reset rule fired.
        """
        if not self.config.enabled or not (np.isfinite(residual).all() and np.isfinite(s).all()):
            return False
        phi = np.concatenate([s, a, [1.0]])
        miss = residual - np.clip(self.theta @ phi, -self._limit, self._limit)
        wm, wr = self._weight * miss, self._weight * residual
        self._window.append((float(wm @ wm), float(wr @ wr)))
        self.updates += 1
        lam = self.config.forgetting
        Pphi = self.P @ phi
        gain = Pphi / (lam + phi @ Pphi)
        self.theta += np.outer(miss, gain)
        self.P = (self.P - np.outer(gain, Pphi)) / lam
        self.P = 0.5 * (self.P + self.P.T)
        trace = float(np.trace(self.P))
        if trace > self._trace_cap:  # no excitation: forgetting would wind the covariance up
            self.P *= self._trace_cap / trace
        cfg = self.config
        corrected = sum(e for e, _ in self._window)
        uncorrected = sum(r for _, r in self._window)
        floor = len(self._window) * self.n * cfg.floor**2
        if len(self._window) == cfg.reset_window and corrected > cfg.reset_ratio * uncorrected + floor:
            self.reset(self.basis)
            self.resets += 1
            return True
        recent = list(self._window)[-cfg.trust_window :]
        corrected, uncorrected = sum(e for e, _ in recent), sum(r for _, r in recent)
        if max(corrected, uncorrected) > len(recent) * self.n * cfg.floor**2:  # a verdict only above noise
            self.trusted = self.updates >= self.theta.shape[1] and corrected < cfg.trust_ratio * uncorrected
        return False

    def state_dict(self) -> dict[str, Any]:
        """The identification state, to keep or save (NumPy arrays and a counter)."""
        return {"theta": self.theta.copy(), "P": self.P.copy(), "resets": self.resets, "updates": self.updates,
                "trusted": self.trusted, "basis": None if self.basis is None else self.basis.copy(),
                "window": [list(pair) for pair in self._window]}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; shapes must match."""
        theta, P = np.asarray(state["theta"], float), np.asarray(state["P"], float)
        if theta.shape != self.theta.shape or P.shape != self.P.shape:
            raise ValueError(f"correction state of shapes {theta.shape}, {P.shape}; expected {self.theta.shape}")
        self.theta, self.P, self.resets = theta.copy(), P.copy(), int(state.get("resets", 0))
        self.updates, self.trusted = int(state.get("updates", 0)), bool(state.get("trusted", False))
        basis = state.get("basis")
        self.basis = None if basis is None else np.array(basis, float)
        self._window.clear()
        self._window.extend((float(e), float(r)) for e, r in state.get("window", []))
