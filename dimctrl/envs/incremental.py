"""The paper's incremental policy as an environment view: ``(s_t, a_{t-1})`` in, a bounded increment out.

The paper writes the policy's output as an increment ``da_d`` and remarks that the previous
action belongs in the state when data arrive with a delay. :class:`IncrementalActions`
turns a task into that form without changing the learner: the agent observes
``x_t = (s_t, a_{t-1})`` and acts with ``u_t`` in ``[-1, 1]^m``; the robot receives

    a_t = clip(a_{t-1} + limit * (high - low) * u_t, low, high),

so one step moves each actuator by at most ``limit`` of its range. The pair is Markov, so SAC
learns on it unchanged. :class:`IncrementalMap` is the same map on batches of tensors, for
the model-based learners: they fit their dynamics model on the robot's own
``(s, a_{t-1}, a_t, s')`` and imagine in that space, so the deep incremental model's
``L (a_t - a_{t-1})`` is the policy's increment itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from dimctrl.batch import Batch


class IncrementalActions(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Observations ``(s_t, a_{t-1})``, actions: increments in ``[-1, 1]^m`` (see the module).

    Parameters
    ----------
    env : gymnasium.Env
        A task with Box observation and action spaces.
    limit : float
        The largest change of an actuator in one step, as a share of its range.

    Notes
    -----
    An episode starts from the action ``clip(0, low, high)`` (the middle of a symmetric
    range). ``info["action"]`` is the action the robot received.
    """

    def __init__(self, env: gym.Env[Any, Any], limit: float) -> None:
        super().__init__(env)
        obs, act = env.observation_space, env.action_space
        if not (isinstance(obs, gym.spaces.Box) and isinstance(act, gym.spaces.Box)):
            raise TypeError("incremental actions need Box observation and action spaces")
        if not 0.0 < limit <= 1.0:
            raise ValueError(f"the increment limit must be in (0, 1], got {limit}")
        self.limit = float(limit)
        self._low, self._high = act.low.astype(np.float64), act.high.astype(np.float64)
        self._step = self.limit * (self._high - self._low)
        self._rest = np.clip(0.0, self._low, self._high)
        self._previous = self._rest.copy()
        self.observation_space = gym.spaces.Box(
            np.concatenate([obs.low, act.low]).astype(np.float32),
            np.concatenate([obs.high, act.high]).astype(np.float32),
            dtype=np.float32,
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, act.shape, dtype=np.float32)

    def _augment(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([obs, self._previous]).astype(np.float32)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._previous = self._rest.copy()
        return self._augment(obs), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        u = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        applied = np.clip(self._previous + self._step * u, self._low, self._high)
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(self.env.action_space.dtype))
        self._previous = applied
        info = {**info, "action": applied}
        return self._augment(obs), reward, terminated, truncated, info


@dataclass(frozen=True)
class IncrementalMap:
    """The increment map on batches of tensors, between the agent's view and the robot's.

    Parameters
    ----------
    obs_dim : int
        Width of the robot's observation ``s`` (the agent sees ``obs_dim + m``).
    low, high : Tensor
        The robot's action bounds ``(m,)``.
    limit : float
        As in :class:`IncrementalActions`.
    """

    obs_dim: int
    low: Tensor
    high: Tensor
    limit: float

    def applied(self, x: Tensor, u: Tensor) -> Tensor:
        """The robot's action ``(B, m)`` for views ``x = (s, a_prev)`` and increments ``u``."""
        previous = x[:, self.obs_dim :]
        return torch.minimum(torch.maximum(previous + self.limit * (self.high - self.low) * u, self.low), self.high)

    def robot(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(s, a_prev, a, s')`` of the robot from transitions in the agent's view."""
        n = self.obs_dim
        return batch.obs[:, :n], batch.obs[:, n:], batch.next_obs[:, n:], batch.next_obs[:, :n]
