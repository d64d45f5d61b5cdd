r"""An online correction of the twin, linear in features of (s, a), by recursive least squares.

The predictor of the real robot is the twin (gear-scaled by the identified gain) plus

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


@dataclass(frozen=True)
class CorrectionConfig:
    """Settings of the online twin correction."""

    enabled: bool = True
    """Identify the correction (False: the gain-scaled twin alone predicts the robot)."""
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

    def reset(self) -> None:
        """Back to the prior: no correction."""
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
            self.reset()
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
                "trusted": self.trusted}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; shapes must match."""
        theta, P = np.asarray(state["theta"], float), np.asarray(state["P"], float)
        if theta.shape != self.theta.shape or P.shape != self.P.shape:
            raise ValueError(f"correction state of shapes {theta.shape}, {P.shape}; expected {self.theta.shape}")
        self.theta, self.P, self.resets = theta.copy(), P.copy(), int(state.get("resets", 0))
        self.updates, self.trusted = int(state.get("updates", 0)), bool(state.get("trusted", False))
        self._window.clear()


@dataclass(frozen=True)
class GearConfig:
    """Settings of the online actuator-gain (gear) identification."""

    enabled: bool = True
    """Identify the gains (False: the nominal gears)."""
    forgetting: float = 0.98
    """Exponential forgetting of the normal equations per step."""
    prior_weight: float = 1.0
    """Pull towards the nominal gain 1, in units of one step's weighted information (absolute,
    so that steps without excitation leave the estimate where it is)."""
    bounds: tuple[float, float] = (0.2, 5.0)
    """Bounds of each gain."""
    initial: float = 1.0
    """Estimate before the first data."""
    window: int = 25
    """Steps over which the identified and the nominal gears' predictions are compared."""
    trust_ratio: float = 0.7
    """The identified gains are used while their windowed error is below this multiple of the
    nominal gears' (a drift mismatch such as damping pulls the estimate off 1 without the
    gears explaining the error: measured on InvertedDoublePendulum with 20x damping, using the
    estimate (about 0.92) lost 3 of 4 episodes that the nominal gears plus the twin correction
    recover)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError("config field 'forgetting' must be in (0, 1]")
        if not 0.0 < self.bounds[0] < 1.0 < self.bounds[1] or not self.bounds[0] <= self.initial <= self.bounds[1]:
            raise ValueError("config fields need 0 < bounds[0] < 1 < bounds[1] and initial within bounds")
        if self.prior_weight < 0:
            raise ValueError("config field 'prior_weight' must be >= 0")
        if self.window < 1 or not 0.0 < self.trust_ratio <= 1.0:
            raise ValueError("config fields need window >= 1 and trust_ratio in (0, 1]")


class GearIdentifier:
    r"""Recursive Gauss-Newton estimate of each actuator's gain :math:`\gamma` relative to nominal.

    The predictor is the simulator with its gears scaled by :math:`\gamma`; one step's
    weighted error :math:`W (x_{k+1} - f_\gamma(x_k, a_k))` is linearised in :math:`\gamma`
    by a forward difference per actuator, :math:`J = \partial f_\gamma / \partial \gamma`,
    and the exponentially weighted normal equations
    :math:`\sum \lambda^i J^T W^2 J\,\gamma = \sum \lambda^i J^T W^2 (r + J \gamma_k)` give the
    estimate, pulled towards 1 by ``prior_weight`` and clipped to ``bounds``. Unlike a
    regression on the learned input matrix, this uses the simulator's own response to a
    changed gear over the whole control step (which is not linear in the gear when the
    motor moves the robot within the step).
    """

    def __init__(self, m: int, config: GearConfig) -> None:
        self.m, self.config = m, config
        self.reset()

    def reset(self) -> None:
        """Back to the initial guess; no data."""
        self.gain = np.full(self.m, self.config.initial)
        self._info = np.zeros((self.m, self.m))
        self._moment = np.zeros(self.m)
        self._window: deque[tuple[float, float]] = deque(maxlen=self.config.window)
        self.updates = 0
        self.trusted = False

    @property
    def used_gain(self) -> np.ndarray:
        """The gains the predictor uses: the estimate while trusted, else the nominal 1."""
        return self.gain.copy() if self.trusted else np.ones(self.m)

    def update(
        self, weighted_residual: np.ndarray, weighted_jacobian: np.ndarray, nominal_residual: np.ndarray
    ) -> None:
        """One step: ``W r`` ``(n,)`` at the current estimate, ``W J`` ``(n, m)``, and ``W r`` with
        the nominal gears (for the trust test, judged on this step before learning from it)."""
        arrays = (weighted_residual, weighted_jacobian, nominal_residual)
        if not all(np.isfinite(a).all() for a in arrays):
            return
        self._window.append((float(weighted_residual @ weighted_residual), float(nominal_residual @ nominal_residual)))
        identified = sum(e for e, _ in self._window)
        nominal = sum(e for _, e in self._window)
        self.trusted = self.updates > 0 and identified < self.config.trust_ratio * nominal
        cfg, J = self.config, weighted_jacobian
        lam = cfg.forgetting
        target = weighted_residual + J @ self.gain  # r + J gamma_k: the data's gamma, linearised
        self._info = lam * self._info + J.T @ J
        self._moment = lam * self._moment + J.T @ target
        self.updates += 1
        reg = cfg.prior_weight * np.eye(self.m) * max(float(np.trace(J.T @ J)) / self.m, 1e-12)
        estimate = np.linalg.solve(self._info + reg, self._moment + reg @ np.ones(self.m))
        self.gain = np.clip(estimate, cfg.bounds[0], cfg.bounds[1])

    def state_dict(self) -> dict[str, Any]:
        return {"gain": self.gain.copy(), "info": self._info.copy(), "moment": self._moment.copy(),
                "updates": self.updates, "trusted": self.trusted}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.gain = np.asarray(state["gain"], float).copy()
        self._info = np.asarray(state["info"], float).copy()
        self._moment = np.asarray(state["moment"], float).copy()
        self.updates = int(state["updates"])
        self.trusted = bool(state.get("trusted", False))
        self._window.clear()
