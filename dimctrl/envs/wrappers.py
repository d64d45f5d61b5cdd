"""The Gymnasium wrapper that turns a nominal task into a perturbed "real" robot."""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from dimctrl.scenarios import ModelPerturber, Range, Scenario


def actuate(
    command: np.ndarray, low: np.ndarray, high: np.ndarray, slew: np.ndarray | None, previous: np.ndarray | None
) -> np.ndarray:
    """What actuators with range ``[low, high]`` and a slew limit per step (None: none) do with
    ``command``, given the command they applied last (None: no limit on the first)."""
    applied = np.minimum(np.maximum(command, low), high)  # np.clip, without its dispatch cost
    if slew is not None and previous is not None:
        applied = np.minimum(np.maximum(applied, previous - slew), previous + slew)
    return np.asarray(applied)


class ScenarioWrapper(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs):
    """Applies a :class:`~dimctrl.scenarios.Scenario` to a MuJoCo environment.

    The scenario is applied at construction; on every ``reset`` values given as ranges
    are drawn anew and the compiled model is set to nominal-changed-by-them before the
    inner reset. Actions reach the robot ``action_delay`` steps late (zeros fill the first
    steps), then meet its actuators' limits (``action_range`` around the range's centre,
    ``action_slew`` per step from the command applied last); observations get Gaussian
    noise. ``info["scenario"]`` carries the values in force (a fresh copy at every reset and
    step).

    Parameters
    ----------
    env : gymnasium.Env
        A MuJoCo environment whose ``unwrapped`` has ``model`` and ``data``.
    scenario : Scenario
        The perturbation.
    env_id : str
        For error messages.
    seed : int, optional
        Seed of the per-episode draws and the observation noise; a seed passed to
        ``reset`` re-seeds them.
    """

    def __init__(self, env: gym.Env[Any, Any], scenario: Scenario, env_id: str = "", seed: int | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, scenario=scenario, env_id=env_id, seed=seed)
        super().__init__(env)
        model, data = env.unwrapped.model, env.unwrapped.data  # type: ignore[attr-defined]
        box = env.action_space
        if not isinstance(box, gym.spaces.Box):
            raise TypeError(f"scenarios need a Box action space, got {box}")
        self._zero_action = np.zeros(box.shape, dtype=box.dtype)
        self._low, self._high, self._slew = scenario.actuator_limits(box.low, box.high)
        self._applied: np.ndarray | None = None
        self.scenario = scenario
        self.perturber = ModelPerturber(model, data, scenario, env_id)
        self._rng = self._make_rng(seed)
        self._randomised = any(isinstance(c.value, Range) for c in scenario.changes)
        self.values = scenario.sample(self._rng)
        self.perturber.apply(self.values)  # in force from the start, not only after reset
        self._queue: deque[np.ndarray] = deque()
        self._t = 0

    @staticmethod
    def _make_rng(seed: int | None) -> np.random.Generator:
        # A stream of its own, so scenario draws do not mirror the env's initial-state noise.
        return np.random.default_rng(None if seed is None else [seed, 0x5CE7A810])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = self._make_rng(seed)
        values = self.scenario.sample(self._rng)
        if self._randomised:
            self.values = values
            self.perturber.apply(values)
        else:  # constant changes stay applied; only the noise level is (re)drawn
            self.values = {**self.values, "observation_noise": values["observation_noise"]}
        if self.scenario.at_step and self.scenario.changes:  # the nominal robot until the change
            self.perturber.restore()
        obs, info = self.env.reset(seed=seed, options=options)
        self._t = 0
        self._queue = deque([self._zero_action] * self.scenario.action_delay)
        self._applied = None
        info["scenario"] = dict(self.values)
        return self._noisy(obs), info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.scenario.action_delay:
            self._queue.append(np.array(action, copy=True))
            action = self._queue.popleft()
        action = self._actuate(np.asarray(action))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        if self._t == self.scenario.at_step and self.scenario.changes:  # in force from the next step on
            self._change_now()
        info["scenario"] = dict(self.values)  # a copy: a caller's edit must not change the robot
        return self._noisy(obs), float(reward), terminated, truncated, info

    def _change_now(self) -> None:
        """The model changes in force from this step on, the robot's state kept (``mj_setConst``,
        run where masses change, would move it)."""
        model, data = self.env.unwrapped.model, self.env.unwrapped.data  # type: ignore[attr-defined]
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, state, spec)
        self.perturber.apply(self.values)
        mujoco.mj_setState(model, data, state, spec)
        mujoco.mj_forward(model, data)

    def _actuate(self, command: np.ndarray) -> np.ndarray:
        """What the robot's actuators do with a command: their range, then their slew rate."""
        sc = self.scenario
        if sc.action_range == 1.0 and sc.action_slew is None:
            return command
        self._applied = actuate(command, self._low, self._high, self._slew, self._applied).astype(command.dtype)
        return self._applied

    def actuator_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The robot's actuator range ``(low, high)`` and slew per step (None: none): its datasheet."""
        return self._low.copy(), self._high.copy(), None if self._slew is None else self._slew.copy()

    def _noisy(self, obs: np.ndarray) -> np.ndarray:
        std = self.values.get("observation_noise", 0.0)
        if std <= 0:
            return obs
        return obs + self._rng.normal(0.0, std, size=np.shape(obs)).astype(np.asarray(obs).dtype)

    def close(self) -> None:
        self.perturber.restore()
        super().close()
