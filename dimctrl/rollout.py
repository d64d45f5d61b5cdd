"""Closed loops: one evaluated episode (:func:`run_episode`), and the transitions of a noisy
policy over as many episodes as they take (:func:`transitions`).

Every evaluated closed loop of the library runs through :func:`run_episode`: ``dimctrl finetune`` and
``dimctrl evaluate`` (one episode per seeded start), the training's deterministic evaluation
(:func:`~dimctrl.training.evaluate.run_episodes`) and the controller-latency benchmark (a fixed
number of timed calls over as many episodes as they take). The controller protocol is the
one of :class:`~dimctrl.controllers.horizon.ResidualController`,
:class:`~dimctrl.baselines.one_step.OneStepController` and
:class:`~dimctrl.baselines.mfac.MFACController`: ``reset(obs)`` at an episode's start and
``compute(obs)`` for each action; a plain callable (a policy's ``act``) works too. A controller
whose ``wants_state`` is true gets the robot's measured state too (``compute(obs, state=data)``,
the environment's ``MjData``: a simulated robot's encoders).

Every collection of data runs through :func:`transitions`, an actor (usually a policy with
:func:`with_noise`) stepping an environment and restarting it where an episode ends: the
model's data (``dimctrl collect``), the state twin's and the value's training data, the
tracking weights' run and the simulator prior's states.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterator, Sequence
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


Actor = Callable[[np.ndarray], np.ndarray]
"""``act(obs) -> action``; where it has a ``reset()`` attribute, that is called at every
episode's start (after the environment's reset)."""


@dataclass(frozen=True)
class Transition:
    """One step of :func:`transitions`."""

    obs: np.ndarray
    action: np.ndarray
    """The actor's output (sent in the action space's type)."""
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    episode: int
    """The episode's number, from 0."""
    t: int
    """The step within the episode, from 0."""
    state: Any = None
    """``measure(env, obs)`` before the step, where a ``measure`` was given."""
    next_state: Any = None
    """``measure(env, next_obs)`` after the step."""

    @property
    def done(self) -> bool:
        """Whether the episode ended here (the next transition starts a new one)."""
        return self.terminated or self.truncated


def transitions(
    env: Any, act: Actor, seed: int | None, rng: np.random.Generator | None = None,
    measure: Callable[[Any, np.ndarray], Any] | None = None,
) -> Iterator[Transition]:  # fmt: skip
    """The closed loop of ``act`` on ``env``, one transition at a time, without end.

    The consumer stops it (``itertools.islice`` for a number of steps; at an episode's end for
    whole episodes). At a yield the environment is just after the step, before any reset, so
    its simulator state is the transition's next state.

    Parameters
    ----------
    env : gymnasium.Env
        The environment; restarted where an episode ends.
    act : callable
        The actor (:data:`Actor`).
    seed : int or None
        The first reset's seed; None draws it from ``rng``.
    rng : numpy Generator, optional
        Where given, every later reset's seed is drawn from it (``rng.integers(2**31)``); else
        later resets continue the environment's own random stream.
    measure : callable, optional
        ``measure(env, obs)``: the state recorded with each observation (the robot's
        ``MjData`` state, say).
    """
    if seed is None and rng is None:
        raise ValueError("transitions needs a first seed or an rng to draw it from")
    reset = getattr(act, "reset", None)
    dtype = getattr(env.action_space, "dtype", None) or np.float32

    def restart(first: bool) -> np.ndarray:
        if first and seed is not None:
            obs, _ = env.reset(seed=seed)
        elif rng is not None:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
        else:
            obs, _ = env.reset()
        if reset is not None:
            reset()
        return obs

    obs, episode, t = restart(True), 0, 0
    state = measure(env, obs) if measure else None
    while True:
        action = act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(np.asarray(action).astype(dtype, copy=False))
        next_state = measure(env, next_obs) if measure else None
        yield Transition(obs, action, float(reward), next_obs, bool(terminated), bool(truncated), episode, t,
                         state, next_state)  # fmt: skip
        if terminated or truncated:
            obs, episode, t = restart(False), episode + 1, 0
            state = measure(env, obs) if measure else None
        else:
            obs, state, t = next_obs, next_state, t + 1


def with_noise(
    policy: Callable[[np.ndarray], np.ndarray], low: np.ndarray, high: np.ndarray, rng: np.random.Generator,
    shares: Sequence[float] | None = None, std: Any = None, batched: bool = True, dtype: Any = np.float32,
) -> Actor:  # fmt: skip
    """``policy`` plus Gaussian action noise, clipped to ``[low, high]``: an :data:`Actor`.

    Parameters
    ----------
    policy : callable
        ``obs -> action``; with ``batched``, it maps a batch ``(B, n) -> (B, m)`` and is called
        with a batch of one.
    low, high : ndarray
        The action range.
    rng : numpy Generator
        The noise's source.
    shares : sequence of float, optional
        The noise's standard deviation as a share of half the action range, one share drawn
        per episode (``rng.choice``; a policy's data under several noise sizes).
    std : float or ndarray, optional
        A fixed standard deviation in action units instead of ``shares``; neither: no noise.
    batched : bool
        Whether ``policy`` takes a batch.
    dtype : numpy dtype
        The type of the actions returned.

    Notes
    -----
    Where ``policy`` has a ``reset()`` (a policy that keeps its last action), it is called at
    each episode's start.
    """
    if shares is not None and std is not None:
        raise ValueError("with_noise takes shares or std, not both")
    half = 0.5 * (np.asarray(high, float) - np.asarray(low, float))
    sigma = {"now": 0.0}
    inner_reset = getattr(policy, "reset", None)

    def act(obs: np.ndarray) -> np.ndarray:
        a = np.asarray(policy(obs[None])[0] if batched else policy(obs), float)
        if std is not None:
            a = a + np.asarray(std, float) * rng.normal(size=a.shape)
        elif shares is not None:  # drawn even where this episode's share is 0: one stream for any shares
            a = a + sigma["now"] * half * rng.normal(size=a.shape)
        return np.clip(a, low, high).astype(dtype)

    def reset() -> None:
        if shares is not None:
            sigma["now"] = float(rng.choice(shares)) if len(shares) else 0.0
        if inner_reset is not None:
            inner_reset()

    act.reset = reset  # type: ignore[attr-defined]
    return act
