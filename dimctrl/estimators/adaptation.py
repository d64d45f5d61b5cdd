r"""Network-level adaptation: a few gradient steps of the learned twin on the robot's own steps.

The structured alternative to the horizon residual's identification with the learned twin
(``ResidualConfig(twin="learned")``: per-actuator input gains and a correction linear in
:math:`[x; a; 1]`). Here the twin's network itself moves: the last ``buffer`` real transitions
:math:`(x_k, a_k, x_{k+1})` are kept, and every ``every`` steps ``gradient_steps`` Adam steps
minimise the twin's one-step error on them in its own standardised coordinates,

.. math::

    \frac{1}{|b|} \sum_{k \in b} \big\| (\hat x_{k+1}(w) - x_{k+1}) / \sigma_\Delta \big\|^2
    + \lambda \, \| w - w_0 \|^2 / |w|,

with the pretrained weights :math:`w_0` as the prior (``anchor`` :math:`\lambda`): with few
transitions, and between changes of what the robot does, the network stays near what the
simulator taught it. The predictor then steps with the adapted network; the reference keeps
the pretrained one (the nominal closed loop is what is tracked).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dimctrl.config import check_types


@dataclass(frozen=True)
class AdaptationConfig:
    """How the learned twin's network adapts online (off by default)."""

    enabled: bool = False
    every: int = 25
    """Real steps between adaptation rounds."""
    gradient_steps: int = 10
    """Adam steps per round."""
    lr: float = 3e-4
    batch_size: int = 64
    buffer: int = 1000
    """Most recent real transitions kept."""
    anchor: float = 1.0
    """Weight of the pull toward the pretrained weights (mean squared change)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.every < 1 or self.gradient_steps < 1 or self.batch_size < 1 or self.buffer < 1:
            raise ValueError("config fields every, gradient_steps, batch_size and buffer must be >= 1")
        if self.lr <= 0 or self.anchor < 0:
            raise ValueError("config fields need lr > 0 and anchor >= 0")


class NetworkAdaptation:
    """Recent real transitions and the learned twin's network fitted to them.

    Parameters
    ----------
    twin : StateTwin
        The pretrained twin (copied; the original is not changed).
    config : AdaptationConfig
        Schedule, step size, buffer and prior weight.
    seed : int
        Seed of the minibatch draws.
    """

    def __init__(self, twin: Any, config: AdaptationConfig, seed: int = 0) -> None:
        self.config = config
        self.twin = copy.deepcopy(twin).float().eval()
        self._prior = [p.detach().clone() for p in self.twin.net.parameters()]
        self._size = sum(p.numel() for p in self._prior)
        d_std = self.twin.d_std.numpy().astype(np.float64)
        self._scale = torch.as_tensor(np.where(d_std > 0, d_std, np.inf), dtype=torch.float32)
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        """Back to the pretrained network; no data."""
        with torch.no_grad():
            for p, p0 in zip(self.twin.net.parameters(), self._prior, strict=True):
                p.copy_(p0)
        self._optimizer = torch.optim.Adam(self.twin.net.parameters(), lr=self.config.lr)
        self._rng = np.random.default_rng(self._seed)
        n, m = int(self.twin.state_dim), int(self.twin.action_dim)
        self._x = np.zeros((self.config.buffer, n), np.float32)
        self._a = np.zeros((self.config.buffer, m), np.float32)
        self._next = np.zeros((self.config.buffer, n), np.float32)
        self.count = 0
        """Transitions seen (the buffer holds the last ``buffer`` of them)."""
        self.rounds = 0
        self.last_loss: float | None = None

    def observe(self, x: np.ndarray, a: np.ndarray, x_next: np.ndarray) -> bool:
        """Keep one real transition; every ``every`` of them, adapt. Returns True when the
        network changed (the caller refreshes its copy of the weights)."""
        if not (np.isfinite(x).all() and np.isfinite(a).all() and np.isfinite(x_next).all()):
            return False
        i = self.count % self.config.buffer
        self._x[i], self._a[i], self._next[i] = x, a, x_next
        self.count += 1
        if self.count % self.config.every or self.count < self.config.batch_size:
            return False
        self._adapt()
        return True

    def _adapt(self) -> None:
        cfg, held = self.config, min(self.count, self.config.buffer)
        x, a, x_next = (torch.as_tensor(v[:held]) for v in (self._x, self._a, self._next))
        self.twin.train()
        for _ in range(cfg.gradient_steps):
            rows = torch.as_tensor(self._rng.integers(0, held, size=min(cfg.batch_size, held)))
            error = ((self.twin(x[rows], a[rows]) - x_next[rows]) / self._scale) ** 2
            drift = sum(((p - p0) ** 2).sum() for p, p0 in zip(self.twin.net.parameters(), self._prior, strict=True))
            loss = error.mean() + cfg.anchor * drift / self._size
            self._optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._optimizer.step()
        self.twin.eval()
        self.rounds += 1
        self.last_loss = float(loss.detach())

    def state_dict(self) -> dict[str, Any]:
        """The adapted weights and the buffer (NumPy; the optimizer's moments are not kept)."""
        return {
            "weights": [p.detach().numpy().copy() for p in self.twin.net.parameters()],
            "x": self._x.copy(), "a": self._a.copy(), "x_next": self._next.copy(),
            "count": self.count, "rounds": self.rounds,
        }  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (of an adaptation of the same twin); the optimizer
        starts afresh."""
        weights = [np.asarray(w, np.float32) for w in state["weights"]]
        params = list(self.twin.net.parameters())
        if len(weights) != len(params) or any(w.shape != tuple(p.shape) for w, p in zip(weights, params, strict=False)):
            raise ValueError("adaptation state of another network shape")
        with torch.no_grad():
            for p, w in zip(params, weights, strict=True):
                p.copy_(torch.as_tensor(w))
        if np.shape(state["x"]) != self._x.shape:
            raise ValueError(
                f"adaptation state with a buffer of {np.shape(state['x'])}; this one holds {self._x.shape}"
            )
        self._x = np.asarray(state["x"], np.float32).copy()
        self._a = np.asarray(state["a"], np.float32).copy()
        self._next = np.asarray(state["x_next"], np.float32).copy()
        self.count, self.rounds = int(state["count"]), int(state["rounds"])
        self._optimizer = torch.optim.Adam(self.twin.net.parameters(), lr=self.config.lr)
