"""One closed-loop episode: a controller (or a bare policy) acting on an environment.

Every closed loop of the library runs through :func:`run_episode`: ``dimctrl finetune`` and
``dimctrl evaluate`` (one episode per seeded start), the training's deterministic evaluation
(:func:`~dimctrl.training.evaluate.run_episodes`) and the controller-latency benchmark (a fixed
number of timed calls over as many episodes as they take). The controller protocol is the
one of :class:`~dimctrl.controllers.horizon.ResidualController`,
:class:`~dimctrl.baselines.one_step.OneStepController` and
:class:`~dimctrl.baselines.mfac.MFACController`: ``reset(obs)`` at an episode's start and
``compute(obs)`` for each action; a plain callable (a policy's ``act``) works too. A controller
whose ``wants_state`` is true gets the robot's measured state too (``compute(obs, state=data)``,
the environment's ``MjData``: a simulated robot's encoders).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class EpisodeResult:
    """What one episode returned."""

    ret: float
    """The sum of the rewards."""
    steps: int
    distance_return: float | None
    """Where the task reports it (Reacher's ``info["reward_dist"]``): the sum of that part of the
    reward, the negative distance to the target; None elsewhere."""
    latency_us: list[float]
    """Microseconds of each call for an action."""


OnCall = Callable[[int, np.ndarray, np.ndarray, float], None]
"""``on_call(step, obs, action, seconds)``: after each action is computed, before it is sent."""


OnReset = Callable[[np.ndarray, dict[str, Any]], None]
"""``on_reset(obs, info)``: after the environment's reset, before the controller's."""


def run_episode(
    env: Any, controller: Any, seed: int, max_steps: int | None = None, on_call: OnCall | None = None,
    on_reset: OnReset | None = None,
) -> EpisodeResult:  # fmt: skip
    """Reset ``env`` with ``seed`` (and the controller with the first observation), then act
    until the episode ends or ``max_steps`` actions were sent.

    Parameters
    ----------
    env : gymnasium.Env
        The robot (its scenario applied by :func:`~dimctrl.envs.make_env`).
    controller : object or callable
        Something with ``compute(obs)`` (and optionally ``reset(obs)``), or a function of the
        observation.
    seed : int
        The episode's start.
    max_steps : int, optional
        At most this many steps (None: the environment's own limit only).
    on_call : callable, optional
        Called after each action is computed (to read the controller's diagnostics).
    on_reset : callable, optional
        Called with the first observation and the reset's ``info`` (for evaluation: the
        scenario values in force this episode, ``info["scenario"]``).
    """
    compute = getattr(controller, "compute", controller)
    reset = getattr(controller, "reset", None)
    if getattr(controller, "wants_state", False):  # the robot's measured state with each observation
        from dimctrl.envs import mujoco_handles

        data = mujoco_handles(env)[1]
        compute = functools.partial(compute, state=data)
        reset = functools.partial(reset, state=data) if reset is not None else None
    obs, info = env.reset(seed=seed)
    if on_reset is not None:
        on_reset(obs, info)
    if reset is not None:
        reset(obs)
    total, steps, distance, latency = 0.0, 0, None, []
    while max_steps is None or steps < max_steps:
        start = time.perf_counter()
        action = compute(obs)
        elapsed = time.perf_counter() - start
        latency.append(elapsed * 1e6)
        if on_call is not None:
            on_call(steps, obs, action, elapsed)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        steps += 1
        if "reward_dist" in info:
            distance = (distance or 0.0) + float(info["reward_dist"])
        if terminated or truncated:
            break
    return EpisodeResult(total, steps, distance, latency)
