r"""A learned :class:`~dimctrl.models.state_twin.StateTwin` behind the simulator's interface.

:class:`LearnedSimulator` steps batches of simulator states as
:class:`~dimctrl.robot.simulator.BatchSimulator` does, with the twin's network (a
NumPy copy, float64) instead of MuJoCo, so the horizon residual runs on it unchanged
(``ResidualConfig(twin="learned")``). Its one identifiable structure is the input gain of
each actuator, :math:`x' = f(x, g \odot a)` (:class:`InputGains`, the role the gears play
in the simulator); everything else the real robot does differently is left to the linear
correction of :mod:`~dimctrl.estimators.correction`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dimctrl.frozen import FrozenMLP
from dimctrl.robot.physics import Parameter
from dimctrl.robot.simulator import BatchSimulator


class LearnedSimulator:
    """Steps ``(B, nx)`` states through a learned state twin (no MuJoCo).

    Parameters
    ----------
    twin : StateTwin
        The fitted twin (its weights are copied).
    """

    def __init__(self, twin: Any) -> None:
        self.env_id = str(twin.env_id)
        self._map = BatchSimulator(self.env_id)  # observations and states, as the simulator maps them
        if not self._map.has_layout:
            raise ValueError(f"no observation layout for {self.env_id}: the learned twin needs one")
        self.state_of, self.obs_of, self.unwrap = self._map.state_of, self._map.obs_of, self._map.unwrap
        self.censored = self._map.censored
        self.state_jacobian, self.obs_jacobian = self._map.state_jacobian, self._map.obs_jacobian
        self.has_layout = True
        self.obs_dim, self.action_dim = int(twin.obs_dim), int(twin.action_dim)
        self.state_dim, self.nq = int(twin.state_dim), int(twin.nq)
        self.nv = self.state_dim - self.nq
        self.set_network(twin.net)
        buf = {k: v.detach().cpu().double().numpy().copy() for k, v in twin.named_buffers()}
        self._x_mean, self._x_std = buf["x_mean"], buf["x_std"]
        self._a_mean, self._a_std = buf["a_mean"], buf["a_std"]
        self._d_mean, self._d_std = buf["d_mean"], buf["d_std"]
        self.gain = np.ones(self.action_dim)
        """Input gain per actuator (set by :class:`InputGains`)."""

    def set_network(self, net: Any) -> None:
        """Step with these weights from now on (an adapted copy of the twin's network; the
        standardisation stays the twin's)."""
        self._net = FrozenMLP(net, dtype=np.float64)

    def step(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Next states of a batch: ``(B, nx)`` states, ``(B, m)`` actions -> ``(B, nx)``."""
        x, action = np.atleast_2d(x), np.atleast_2d(action) * self.gain
        z = np.concatenate([(x - self._x_mean) / self._x_std, (action - self._a_mean) / self._a_std], 1)
        return np.asarray(x + self._net(z) * self._d_std + self._d_mean)

    def step_one(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The next state ``(nx,)`` of one state under one action."""
        return np.asarray(self.step(x[None], action[None])[0])


def gain_parameters(action_dim: int) -> list[Parameter]:
    """One input-gain scale per actuator (named as the simulator's gears are)."""
    return [Parameter(f"actuator_gear[{i}]", "actuator_gear", (i,)) for i in range(action_dim)]


class InputGains:
    """Sets a :class:`LearnedSimulator`'s input gains to scales (the physical model's role)."""

    def __init__(self, sim: LearnedSimulator, parameters: list[Parameter]) -> None:
        self.sim, self.parameters = sim, parameters

    def apply(self, scales: np.ndarray) -> None:
        """Gain ``scales[k]`` on parameter ``k``'s actuator; the others at 1."""
        gain = np.ones(self.sim.action_dim)
        for p, scale in zip(self.parameters, scales, strict=True):
            gain[list(p.rows)] = scale
        self.sim.gain = gain
