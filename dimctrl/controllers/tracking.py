"""The tracking weights: the typical one-step change of each state coordinate on the nominal
robot under the policy, measured once per robot and policy and kept on the robot
(:attr:`Robot.cache <dimctrl.robot.description.Robot.cache>`)."""

from __future__ import annotations

import hashlib
import itertools
from typing import Any

import numpy as np

from dimctrl.envs import mujoco_handles
from dimctrl.robot.description import CONSTANT_SCALE
from dimctrl.robot.learned_simulator import LearnedSimulator
from dimctrl.robot.simulator import BatchSimulator
from dimctrl.rollout import transitions, with_noise


def tracking_weights(
    sim: BatchSimulator | LearnedSimulator, policy: Any, seed: int
) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`state_scale` of ``policy`` on ``sim``'s robot, computed on first use and cached."""
    robot = sim.robot if isinstance(sim, BatchSimulator) else sim._map.robot
    key = ("state_scale", policy_key(policy), seed, type(sim).__name__)
    if key not in robot.cache:
        robot.cache[key] = state_scale(sim, policy, seed)
    return robot.cache[key]


def state_scale(
    sim: BatchSimulator | LearnedSimulator, policy: Any, seed: int, steps: int = 1000
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Typical one-step change of each state coordinate under the policy on the nominal robot,
    its inverse as the tracking weight, and whether any contact occurred.

    The weight is 0 for coordinates that never change (Reacher's target) and for those the
    observation does not see (the x position of Hopper, Walker2d, HalfCheetah: progress, not a
    deviation the task corrects). Measured on a seeded run of ``steps`` steps with small action
    noise, on a fresh environment of the nominal robot where it has one (restarted where the
    task ends), else on the nominal simulator from the model's reference state (restarted every
    200 steps or where the state stops being finite)."""
    mapper = sim if isinstance(sim, BatchSimulator) else sim._map  # observations <-> states
    robot = mapper.robot
    rng = np.random.default_rng(seed)
    incremental = bool(getattr(policy, "incremental", False))
    m = robot.action_dim

    def act(obs: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        pi = policy(obs[None], prev[None]) if prev is not None else policy(obs[None])
        return np.asarray(pi[0], float)

    changes, contacts = [], False
    start = robot.reference_state()
    if robot.make_env is not None:
        env = robot.make_env()
        last = {"prev": np.asarray(policy.rest) if incremental else None}

        def policy_alone(obs: np.ndarray) -> np.ndarray:
            pi = act(obs, last["prev"])
            if incremental:
                last["prev"] = pi  # the policy's own output, as the controller feeds it
            return pi

        policy_alone.reset = lambda: last.update(prev=np.asarray(policy.rest) if incremental else None)  # type: ignore[attr-defined]
        actor = with_noise(policy_alone, robot.low, robot.high, rng, std=0.05, batched=False, dtype=float)
        for step in itertools.islice(transitions(env, actor, seed, measure=robot.measure), steps):
            changes.append(step.next_state - step.state)
            contacts = contacts or int(mujoco_handles(env)[1].ncon) > 0
        start = step.next_state
        env.close()
    else:
        x, prev = start.copy(), (np.asarray(policy.rest) if incremental else None)
        for k in range(steps):
            pi = act(mapper.obs_of(x)[0], prev)
            nxt = mapper.step_one(x, np.clip(pi + 0.05 * rng.normal(size=m), robot.low, robot.high))
            contacts = contacts or int(mapper._data.ncon) > 0
            if np.all(np.isfinite(nxt)):
                changes.append(nxt - x)
            prev = pi if prev is not None else None
            x = nxt if (k + 1) % 200 and np.all(np.isfinite(nxt)) else start.copy()
            if not (k + 1) % 200 and prev is not None:
                prev = np.asarray(policy.rest)
    raw = np.std(np.array(changes), 0) if changes else np.ones(robot.state_dim)
    constant = raw <= CONSTANT_SCALE * raw.max()
    constant |= ~np.any(np.abs(mapper.obs_jacobian(start)) > 1e-9, axis=0)  # coordinates the observation does not see
    scale = np.where(constant, 1.0, np.maximum(raw, 1e-12))
    return scale, np.where(constant, 0.0, 1.0 / scale), contacts


def policy_key(policy: Any) -> Any:
    """What identifies a policy's actions for the cache of tracking weights: a digest of a
    dimctrl policy's weights; the identity of any other policy object."""
    net = getattr(policy, "_net", None)
    if net is not None and hasattr(net, "weights"):
        digest = hashlib.sha256()
        for w in (*net.weights, *net.biases):
            digest.update(np.ascontiguousarray(w).tobytes())
        return ("weights", digest.hexdigest(), getattr(policy, "increment_limit", None))
    return ("object", id(getattr(policy, "_act", policy)))
