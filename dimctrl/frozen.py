r"""NumPy copies of small torch MLPs, for the control loop.

At batch size one a torch forward pass costs mostly per-operator overhead (several
microseconds per op), while the arithmetic of a 200-wide MLP is a few microseconds of
matrix-vector products. The controller therefore evaluates the pretrained actor and the
dynamics model through these frozen float64 copies, together with the input Jacobian by
the chain rule :math:`J = W_L D_{L-1} W_{L-1} \cdots D_1 W_1` with
:math:`D_i = \mathrm{diag}(\sigma'(z_i))`. Tests check both against torch.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.special import expit
from torch import nn

_Activation = tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]


_sigmoid = expit


def _silu_grad(z: np.ndarray) -> np.ndarray:
    s = _sigmoid(z)
    return s * (1.0 + z * (1.0 - s))


_ACTIVATIONS: dict[type[nn.Module], _Activation] = {
    nn.ReLU: (lambda z: np.maximum(z, 0.0), lambda z: (z > 0).astype(float)),
    nn.SiLU: (lambda z: z * expit(z), _silu_grad),
    nn.Tanh: (np.tanh, lambda z: 1.0 - np.tanh(z) ** 2),
}


_ROWS, _WIDE = 3, 64
"""Batches of 2 to ``_ROWS`` inputs go through layers at least ``_WIDE`` wide one row at a
time: measured with NumPy's OpenBLAS on this project's machines, a (2, 256) by (256, 256)
float32 product took 23 µs as one matrix product and 11 µs as two vector products (the
matrix product packs its operands first); at 4 rows the two ways were even."""


def _by_rows(h: np.ndarray, Wt: np.ndarray) -> np.ndarray:
    """``h @ Wt`` row by row (matrix-vector products) for a batch of a few rows."""
    out = np.empty((h.shape[0], Wt.shape[1]), np.result_type(h, Wt))
    for i in range(h.shape[0]):
        np.matmul(h[i], Wt, out=out[i])
    return out


class FrozenMLP:
    """A ``Linear -> activation -> ... -> Linear`` network as float64 NumPy arrays.

    Parameters
    ----------
    net : nn.Sequential
        Alternating ``nn.Linear`` and activation modules (ReLU, SiLU or Tanh), ending
        with ``nn.Linear``. The weights are copied: later changes to ``net`` are not seen.
    dtype : numpy dtype
        Arithmetic precision. float32 (the default, the precision the networks are trained
        in) halves the memory the weights occupy, which matters in a control loop where the
        simulator or robot driver evicts them from cache between calls; outputs are float64.
    """

    def __init__(self, net: nn.Sequential, dtype: type = np.float32) -> None:
        self.dtype = dtype
        self.weights: list[np.ndarray] = []
        self.biases: list[np.ndarray] = []
        self.activations: list[_Activation] = []
        for i, layer in enumerate(net):
            if isinstance(layer, nn.Linear):
                self.weights.append(layer.weight.detach().cpu().double().numpy().astype(dtype))
                self.biases.append(layer.bias.detach().cpu().double().numpy().astype(dtype))
            elif type(layer) in _ACTIVATIONS and i % 2 == 1:
                self.activations.append(_ACTIVATIONS[type(layer)])
            else:
                raise TypeError(f"FrozenMLP supports Linear and ReLU/SiLU/Tanh layers, got {layer!r} at {i}")
        if len(self.activations) != len(self.weights) - 1:
            raise TypeError("FrozenMLP needs alternating Linear and activation layers ending in Linear")
        # Transposed, contiguous copies for the forward pass (``h @ W'`` without a strided view);
        # ReLU layers are applied in place.
        self._forward = [np.ascontiguousarray(W.T) for W in self.weights]
        self._relu = [act is _ACTIVATIONS[nn.ReLU] for act in self.activations]
        self._wide = [min(W.shape) >= _WIDE for W in self.weights]
        layers = (self._forward[:-1], self.biases[:-1], self.activations, self._relu, self._wide[:-1])
        self._hidden = list(zip(*layers, strict=True))

    @property
    def in_features(self) -> int:
        return int(self.weights[0].shape[1])

    def first_outputs(self, k: int) -> FrozenMLP:
        """A copy that computes only the first ``k`` outputs (a SAC actor's means, not its
        log-standard deviations)."""
        head = copy.copy(self)
        head.weights, head.biases = [*self.weights[:-1], self.weights[-1][:k]], [*self.biases[:-1], self.biases[-1][:k]]
        head._forward = [*self._forward[:-1], np.ascontiguousarray(self._forward[-1][:, :k])]
        head._wide = [*self._wide[:-1], min(head.weights[-1].shape) >= _WIDE]
        return head

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Output for one input ``(in,)`` or a batch ``(B, in)``."""
        h: np.ndarray = np.asarray(x, self.dtype)
        rows = h.ndim == 2 and 1 < h.shape[0] <= _ROWS
        for Wt, b, (act, _), relu, wide in self._hidden:
            h = _by_rows(h, Wt) if rows and wide else h @ Wt
            h += b
            h = np.maximum(h, 0.0, out=h) if relu else act(h)
        Wt = self._forward[-1]
        out = _by_rows(h, Wt) if rows and self._wide[-1] else h @ Wt
        return np.asarray(out + self.biases[-1], np.float64)

    def with_jacobian(self, x: np.ndarray, columns: slice, rows: slice) -> tuple[np.ndarray, np.ndarray]:
        """Output for one input ``(in,)`` and the Jacobian of ``out[rows]`` w.r.t. ``x[columns]``."""
        h: np.ndarray = np.asarray(x, self.dtype)
        J = self.weights[0][:, columns]
        layers = zip(self.weights[:-1], self.biases[:-1], self.activations, strict=True)
        for i, (W, b, (act, grad)) in enumerate(layers):
            z = W @ h + b
            if i > 0:
                J = W @ J
            J = grad(z)[:, None] * J
            h = act(z)
        out = self.weights[-1] @ h + self.biases[-1]
        return np.asarray(out, np.float64), np.asarray(self.weights[-1][rows] @ J, np.float64)


def _finite(t: np.ndarray) -> np.ndarray:
    """A squashed output with NaN (a network overflowed by an input near the float32 limit) as 0."""
    if math.isfinite(t.sum()):  # one reduction: tanh's outputs are bounded, so only NaN can stop it
        return t
    return np.where(np.isnan(t), 0.0, t)


class FrozenPolicy:
    """The deterministic action of a :class:`~dimctrl.artifacts.Policy`, in NumPy.

    ``act(obs) = low + (tanh(mu(obs)) + 1) / 2 * (high - low)``, clipped to the box; the
    same as ``Policy.act`` up to float32 rounding (and, as there, the box's centre where an
    observation near the float32 limit overflows the network). An incremental policy
    (:mod:`dimctrl.envs.incremental`) also takes the action applied a step earlier:
    ``act(obs, prev) = clip(prev + limit * (high - low) * tanh(mu(obs, prev)))``; a controller
    keeps ``prev`` (:attr:`rest` before an episode's first action, as in training).
    """

    def __init__(self, policy: Any) -> None:
        self.action_dim = int(policy.action_dim)
        self._net = FrozenMLP(policy.actor.net).first_outputs(self.action_dim)  # the means
        self.obs_dim = int(policy.obs_dim)
        self.increment_limit: float | None = getattr(policy, "increment_limit", None)
        self._low = np.asarray(policy.action_spec.low, float)
        self._high = np.asarray(policy.action_spec.high, float)
        self._half = 0.5 * (self._high - self._low)
        self._mid = self._low + self._half
        self._step = None if self.increment_limit is None else self.increment_limit * (self._high - self._low)

    @property
    def incremental(self) -> bool:
        """Whether the policy outputs increments on the previous action."""
        return self._step is not None

    @property
    def rest(self) -> np.ndarray:
        """The previous action an episode starts from: 0, clipped into the action box."""
        return np.clip(np.zeros(self.action_dim), self._low, self._high)

    def __call__(self, obs: np.ndarray, prev: np.ndarray | None = None) -> np.ndarray:
        """The action (an observation the network overflows on gives the range's centre, or
        for an incremental policy no increment)."""
        if self._step is None:
            action = self._mid + _finite(np.tanh(self._net(obs))) * self._half
        else:
            if prev is None:
                from dimctrl.errors import ControllerError

                raise ControllerError("this policy is incremental: call it with the previous action too")
            obs, prev = np.asarray(obs, float), np.asarray(prev, float)
            mu = self._net(np.concatenate([obs, np.broadcast_to(prev, (*obs.shape[:-1], self.action_dim))], -1))
            action = prev + self._step * _finite(np.tanh(mu))
        return np.minimum(np.maximum(action, self._low), self._high)

    act = __call__

    def with_jacobian(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The action for one observation ``(n,)`` and its Jacobian ``d action / d obs`` ``(m, n)``
        (absolute policies)."""
        if self.incremental:
            raise TypeError("with_jacobian is for absolute policies")
        m = self.action_dim
        out, dmu = self._net.with_jacobian(np.asarray(obs, float), slice(0, self.obs_dim), slice(0, m))
        t = np.tanh(out[:m])
        action = np.minimum(np.maximum(self._mid + t * self._half, self._low), self._high)
        return action, (self._half * (1.0 - t * t))[:, None] * dmu
