r"""Online identification of the real robot's input gain from one-step-lookback data.

The learned model says :math:`s_{k+1} \approx \hat f(s_k, a_{k-1}, a_k)` with input matrix
:math:`L = \partial \hat f / \partial a_k`. On the real robot the response to the action
differs; with the last step's residual :math:`r_k = s_{k+1} - \hat f(s_k, a_{k-1}, a_k)`:

* ``mode="gain"`` (default): one gain per actuator, :math:`L_{real} = L\,\mathrm{diag}(\gamma)`.
  For a control-affine robot :math:`r_k = L\,\mathrm{diag}(\gamma - 1)\,a_k + c`, linear in
  :math:`\theta = \gamma - 1` with regressor columns :math:`b_j = L_{:,j}\,a_{k,j}`;
* ``mode="rls"``: a full correction :math:`L_{real} = L + \Delta L`, :math:`r_k = \Delta L\,a_k + c`
  (recursive least squares, rows independent, one shared covariance).

Both estimate an offset :math:`c` (the drift mismatch, e.g. from damping or friction) so it
does not bias the gain; it doubles as the disturbance estimate of the error model. The
estimates are exponentially weighted (forgetting factor), regularised towards the prior
(:math:`\gamma = 1`, :math:`\Delta L = 0`: the model's own ``L``, the paper's remark),
clipped to bounds, and reset to the prior when the identified model predicts worse than
the prior model over a window (for example when the robot's response has the wrong sign).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dimctrl.config import check_types
from dimctrl.small_linalg import solve


@dataclass(frozen=True)
class IdentificationConfig:
    """Settings of the online gain identification."""

    mode: str = "gain"
    """gain (per actuator), rls (full correction of L) or off."""
    forgetting: float = 0.98
    """Exponential forgetting factor per step (1 = never forget)."""
    prior_weight: float = 1e-3
    """Regularisation towards the prior, in units of regressor energy."""
    gain_bounds: tuple[float, float] = (0.2, 5.0)
    """Bounds of each actuator gain (mode gain) or of ||L + dL|| / ||L|| (mode rls)."""
    reset_window: int = 25
    """Steps over which identified and prior predictions are compared."""
    reset_ratio: float = 1.5
    """Reset when the identified model's error exceeds this multiple of the prior's."""
    estimate_offset: bool = True
    """Estimate a constant drift offset alongside the gain."""
    initial_gain: float = 1.5
    """Gain assumed before the first data arrive (mode gain). Above 1 is the cautious side: an
    over-estimated gain under-actuates, an under-estimated one over-actuates, and the latter is
    what destabilises an incremental loop. The regression's prior stays at 1 (the model's L).
    1.5 measured on InvertedDoublePendulum, 10 episodes each: motor 2x 6615 -> 9360 (LQR),
    nominal, 0.3x, 5x poles and randomised unchanged; 2.0 lost an episode with heavy poles."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.mode not in ("gain", "rls", "off"):
            raise ValueError(f"config field 'mode' must be gain, rls or off, got {self.mode!r}")
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError("config field 'forgetting' must be in (0, 1]")
        if not 0.0 < self.gain_bounds[0] < 1.0 < self.gain_bounds[1]:
            raise ValueError("config field 'gain_bounds' must satisfy 0 < low < 1 < high")
        if not self.gain_bounds[0] <= self.initial_gain <= self.gain_bounds[1]:
            raise ValueError("config field 'initial_gain' must lie within gain_bounds")
        if self.prior_weight <= 0 or self.reset_window < 2 or self.reset_ratio <= 1:
            raise ValueError("prior_weight > 0, reset_window >= 2 and reset_ratio > 1 are required")


class GainIdentifier:
    """Recursive estimate of how the real robot's input gain differs from the model's.

    Parameters
    ----------
    n, m : int
        State and action widths.
    config : IdentificationConfig
        Mode, forgetting, bounds, reset rule.
    """

    def __init__(self, n: int, m: int, config: IdentificationConfig) -> None:
        self.n, self.m, self.config = n, m, config
        self.resets = 0
        self.reset()

    def reset(self) -> None:
        """Back to the prior: the model's own L, no offset."""
        cfg, n, m = self.config, self.n, self.m
        if cfg.mode == "gain":  # parameters theta = (gain - 1, offset), regressors Phi = [L diag(a), I]
            p = m + (n if cfg.estimate_offset else 0)
            self._row = np.zeros((n, p + 1))  # [Phi, residual]; the identity block never changes
            if cfg.estimate_offset:
                self._row[:, m:p] = np.eye(n)
            self._stats = np.zeros((p + 1, p + 1))  # sum of lam^i [Phi, r]' [Phi, r]: normal equations
            self._theta = np.zeros(p)
            self._theta[:m] = cfg.initial_gain - 1.0
            self._eye = np.eye(p)
        else:  # per state row: m entries of dL, then one offset
            width = m + (1 if cfg.estimate_offset else 0)
            self._moment = np.zeros((width, n))
            self._info = np.zeros((width, width))
        self.gain = np.full(m, cfg.initial_gain if cfg.mode == "gain" else 1.0)
        self.delta = np.zeros((n, m))
        self.offset = np.zeros(n)
        self._energy = 0.0
        self._errors: deque[tuple[float, float]] = deque()
        self._sums = [0.0, 0.0]  # running sums of the window's identified and prior errors
        self._pushes = 0
        self._at_bound = 0

    def corrected(self, L: np.ndarray) -> np.ndarray:
        """The identified real input matrix for the model's ``L`` at the current point."""
        if self.config.mode == "gain":
            return L * self.gain[None, :]
        if self.config.mode == "rls":
            return L + self.delta
        return L

    def update(self, residual: np.ndarray, L: np.ndarray, action: np.ndarray) -> bool:
        """Take one step of data; returns True if the reset rule fired.

        Parameters
        ----------
        residual : ndarray
            ``(n,)`` measured next state minus the model's prediction for the applied action.
        L : ndarray
            ``(n, m)`` the model's input matrix at that step.
        action : ndarray
            ``(m,)`` the action applied (absolute, environment units).
        """
        cfg = self.config
        if cfg.mode == "off" or not (
            np.isfinite(residual).all() and np.isfinite(action).all() and np.isfinite(L).all()
        ):
            return False
        lam = cfg.forgetting
        if cfg.mode == "gain":
            # Exponentially weighted least squares in theta = (gain - 1, offset): one product
            # [Phi, r]' [Phi, r] updates the normal equations and gives r' r for the reset rule.
            m, p, row = self.m, len(self._theta), self._row
            row[:, :m] = L * action[None, :]  # column j is L[:, j] a_j
            row[:, p] = residual
            # Compare the identified and the prior model on this step before learning from it
            # (once there is an estimate: the initial guess is not data's verdict).
            if self._energy > 0:
                miss = residual - row[:, :p] @ self._theta
                self._window_add(float(miss @ miss), float(residual @ residual))
            self._stats *= lam
            self._stats += row.T @ row
            self._energy = lam * self._energy + float(np.trace(row[:, :m].T @ row[:, :m]))
            reg = cfg.prior_weight * max(self._energy, 1e-12)
            theta = solve(self._stats[:p, :p] + reg * self._eye, self._stats[:p, p])
            self.gain = np.minimum(np.maximum(1.0 + theta[:m], cfg.gain_bounds[0]), cfg.gain_bounds[1])
            self.offset = theta[m:] if cfg.estimate_offset else self.offset
            self._theta = np.concatenate([self.gain - 1.0, theta[m:]])
        else:
            miss = residual - self.delta @ action - self.offset
            self._window_add(float(miss @ miss), float(residual @ residual))
            x = np.concatenate([action, [1.0]]) if cfg.estimate_offset else action
            self._info = lam * self._info + np.outer(x, x)
            self._moment = lam * self._moment + np.outer(x, residual)
            self._energy = lam * self._energy + float(x @ x)
            ridge = cfg.prior_weight * max(self._energy, 1e-12) * np.eye(len(x))
            theta = np.linalg.solve(self._info + ridge, self._moment)  # (k, n)
            delta: np.ndarray = theta[: self.m].T
            scale = float(np.linalg.norm(L + delta)) / max(float(np.linalg.norm(L)), 1e-12)
            low, high = cfg.gain_bounds
            if not low <= scale <= high:  # keep the corrected gain within bounds of the model's
                delta = (L + delta) * (float(np.clip(scale, low, high)) / scale) - L
            self.delta = delta
            self.offset = theta[self.m] if cfg.estimate_offset else np.zeros(self.n)
        return self._maybe_reset()

    def _window_add(self, err_id: float, err_prior: float) -> None:
        if len(self._errors) == self.config.reset_window:
            old_id, old_prior = self._errors.popleft()
            self._sums[0] -= old_id
            self._sums[1] -= old_prior
        self._errors.append((err_id, err_prior))
        self._sums[0] += err_id
        self._sums[1] += err_prior
        self._pushes += 1
        if self._pushes % (50 * self.config.reset_window) == 0:  # re-add exactly: running sums drift
            self._sums = [sum(e for e, _ in self._errors), sum(p for _, p in self._errors)]

    @property
    def at_bound(self) -> bool:
        """Whether some gain sits at one of its bounds (mode gain)."""
        low, high = self.config.gain_bounds
        return bool(self.gain.min() <= low + 1e-12 or self.gain.max() >= high - 1e-12)

    def _maybe_reset(self) -> bool:
        """Reset if the identified model predicts worse than the prior over the window, or if
        a gain has sat at its bound for the whole window (no gain in range explains the data)."""
        window = self.config.reset_window
        self._at_bound = self._at_bound + 1 if self.at_bound else 0
        worse = False
        if len(self._errors) == window:
            identified, prior = self._sums
            worse = identified > self.config.reset_ratio * prior + 1e-12
        if worse or self._at_bound >= window:
            self.reset()
            self.resets += 1
            return True
        return False
