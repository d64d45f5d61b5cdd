r"""A Kalman filter on the simulator state, with the identified predictor as its model.

Sensor noise reaches the pretrained policy, the identification and the residual unless
something removes it. The horizon residual already holds a model of the real robot (the
identified predictor :math:`\hat f`, linearised every step), so the filter is the extended
Kalman filter of that model:

.. math::

    \hat x_k^- &= \hat f(\hat x_{k-1}, a_{k-1}), \qquad
    P_k^- = A_{k-1} P_{k-1} A_{k-1}^T + Q_p, \\
    K_k &= P_k^- (P_k^- + R_k)^{-1}, \qquad
    \hat x_k = \hat x_k^- + K_k (x_k - \hat x_k^-), \qquad P_k = (I - K_k) P_k^-,

with :math:`x_k` the measured state, :math:`A` the predictor's open-loop state Jacobian at
the last step (the closed-loop one minus the policy's feedback), :math:`R_k = J_k \Sigma
J_k^T` the sensor noise :math:`\Sigma` (per observation coordinate, from the robot's
datasheet) mapped to state coordinates through the observation-to-state map's Jacobian, and
:math:`Q_p` the model's error per step. How large that is depends on the robot: the
identified predictor of InvertedDoublePendulum is nearly exact, while a hopping robot's
filtered state, stepped through a contact, can be far off. :math:`Q_p` is therefore
estimated from the innovations :math:`\nu = x_k - \hat x_k^-` (covariance matching: their
covariance is :math:`A P A^T + Q_p + R`), per coordinate from an exponentially weighted mean
of :math:`\nu^2` (memory ``1 / (1 - forgetting)`` steps), floored at
:math:`(q\,\sigma_x)^2` with :math:`q` typical one-step changes :math:`\sigma_x`
(``process_std``).
"""

from __future__ import annotations

from typing import Any

import numpy as np


class StateFilter:
    """Extended Kalman filter of the simulator state.

    Parameters
    ----------
    scale : ndarray
        ``(nx,)`` typical one-step change per state coordinate.
    process_std : float
        The predictor's error per step, in typical one-step changes.
    """

    def __init__(self, scale: np.ndarray, process_std: float, forgetting: float = 0.95) -> None:
        if process_std <= 0:
            raise ValueError(f"process_std must be positive, got {process_std}")
        if not 0 < forgetting < 1:
            raise ValueError(f"forgetting must be in (0, 1), got {forgetting}")
        self.floor = (process_std * np.asarray(scale, float)) ** 2
        self.forgetting = forgetting
        self.Q = np.diag(self.floor)
        self.P: np.ndarray | None = None
        self._excess = np.zeros_like(self.floor)

    def reset(self) -> None:
        """Forget the estimate (the next measurement starts it); the learned model error is kept."""
        self.P = None

    def state_dict(self) -> dict[str, list[float]]:
        """The model error learned from the innovations (what carries over between episodes)."""
        return {"excess": self._excess.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`.

        Raises
        ------
        ValueError
            For an estimate of another size or with non-finite entries.
        """
        excess = np.asarray(state["excess"], float)
        if excess.shape != self.floor.shape or not np.all(np.isfinite(excess)):
            raise ValueError(f"filter state 'excess' must be {self.floor.shape[0]} finite numbers, got {excess!r}")
        self._excess = excess.copy()
        self.Q = np.diag(np.maximum(self._excess, self.floor))

    def update(self, measured: np.ndarray, R: np.ndarray, prior: np.ndarray | None, A: np.ndarray | None) -> np.ndarray:
        """The filtered state from a measurement ``(nx,)`` with noise covariance ``R`` ``(nx, nx)``,
        the prediction ``prior`` of it and the state Jacobian ``A`` of the step that made it
        (None at an episode's start: the measurement itself)."""
        if prior is None or A is None or self.P is None or not np.all(np.isfinite(prior)):
            self.P = R.copy()
            return measured
        spread = A @ self.P @ A.T
        innovation = measured - prior
        # Covariance matching: what the innovations show beyond the propagated and sensor noise.
        excess = innovation**2 - np.diag(spread) - np.diag(R)
        lam = self.forgetting
        self._excess = lam * self._excess + (1 - lam) * excess
        self.Q = np.diag(np.maximum(self._excess, self.floor))
        P = spread + self.Q
        S = P + R
        try:
            K = np.linalg.solve(S.T, P.T).T
        except np.linalg.LinAlgError:
            self.P = R.copy()
            return measured
        self.P = (np.eye(len(measured)) - K) @ P
        self.P = 0.5 * (self.P + self.P.T)
        return np.asarray(prior + K @ innovation)
