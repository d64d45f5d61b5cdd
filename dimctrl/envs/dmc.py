"""A Gymnasium adapter for dm_control suite tasks (``dmc:DOMAIN-TASK``)."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from dimctrl.errors import UnknownNameError

# dm_control picks a renderer at import; the adapter never renders, and on a headless
# machine GLFW would warn. An explicit MUJOCO_GL from the user still wins.
os.environ.setdefault("MUJOCO_GL", "disable")

from dm_control import suite


def suite_tasks() -> list[str]:
    """Every suite task as an env id, e.g. ``dmc:cartpole-balance``."""
    return [f"dmc:{domain}-{task}" for domain, task in suite.ALL_TASKS]


def parse_dmc_id(env_id: str) -> tuple[str, str]:
    """Split ``dmc:DOMAIN-TASK`` into ``(domain, task)``, checking it names a suite task."""
    body = env_id.removeprefix("dmc:")
    for domain, task in suite.ALL_TASKS:
        if body == f"{domain}-{task}":
            return domain, task
    raise UnknownNameError(
        f"unknown dm_control task {env_id!r}; use dmc:DOMAIN-TASK, one of: {', '.join(suite_tasks())}"
    )


class DMCEnv(gym.Env[np.ndarray, np.ndarray]):
    """A dm_control suite task behind the Gymnasium API.

    Observations are the task's observation dict flattened in spec order (float64).
    ``terminated`` is true when the task ends an episode with discount 0, ``truncated``
    when its time limit ends it. ``model`` and ``data`` are the compiled MuJoCo structures
    that dm_control's physics wraps, so scenarios can act on them.

    Parameters
    ----------
    env_id : str
        ``dmc:DOMAIN-TASK``.
    seed : int, optional
        Seed of the task's random state (initial states and any task randomness).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium declares it so)

    def __init__(self, env_id: str, seed: int | None = None) -> None:
        self.env_id = env_id
        self.domain, self.task = parse_dmc_id(env_id)
        self._env = suite.load(self.domain, self.task, task_kwargs={"random": seed})
        obs_spec = self._env.observation_spec()
        self._keys = list(obs_spec)
        size = int(sum(int(np.prod(spec.shape)) for spec in obs_spec.values()))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float64)
        act = self._env.action_spec()
        self.action_space = gym.spaces.Box(
            act.minimum.astype(np.float32), act.maximum.astype(np.float32), act.shape, np.float32
        )
        self.dt = float(self._env.control_timestep())

    @property
    def model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model the task steps."""
        return self._env.physics.model.ptr

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data the task steps."""
        return self._env.physics.data.ptr

    def _flatten(self, observation: dict[str, Any]) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], dtype=np.float64).ravel() for k in self._keys])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        step = self._env.reset()
        return self._flatten(step.observation), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        step = self._env.step(np.asarray(action, dtype=np.float64))
        last = step.last()
        terminated = bool(last and step.discount == 0.0)
        return self._flatten(step.observation), float(step.reward or 0.0), terminated, bool(last and not terminated), {}
