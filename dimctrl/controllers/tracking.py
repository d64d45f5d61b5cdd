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
        robot.cache[key] = state_scale(_scratch(sim), policy, seed)
    return robot.cache[key]


def _scratch(sim: Any) -> Any:
    """A copy of a simulator to measure on, so that the controller's own copy starts its episodes
    from a fresh ``MjData`` whether or not the measurement ran in its process: through Hopper's
    contacts the constraint solver warm-starts from the last step, and the first controller of a
    process (where the measurement stepped its nominal copy) ran other episodes than the ones
    after it (hopper-combined, identification kept: from the 95th step on)."""
    return BatchSimulator(sim.robot, integrator=sim.integrator) if isinstance(sim, BatchSimulator) else sim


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


def first_push_departs(sim: BatchSimulator, policy: Any, weight: np.ndarray, seed: int) -> bool:
    """:func:`push_departs` of ``policy`` on ``sim``'s robot, computed on first use and cached."""
    key = ("first_push", policy_key(policy), seed)
    if key not in sim.robot.cache:
        sim.robot.cache[key] = push_departs(_scratch(sim), policy, weight, seed)
    return bool(sim.robot.cache[key])


def push_departs(
    sim: BatchSimulator, policy: Any, weight: np.ndarray, seed: int,
    factor: float = 2.0, starts: int = 10, steps: int = 30, growth: float = 10.0,
) -> bool:  # fmt: skip
    """Whether one first action ``factor`` times too strong sends the nominal closed loop away.

    From ``starts`` seeded start states (the nominal environment's resets where the robot has
    one, else its reference state with small noise) the policy's closed loop on the nominal
    simulator is rolled ``steps`` steps twice: as it is, and with its first action multiplied
    by ``factor`` (within the actuator range). Where on some start the weighted distance
    between the two after ``steps`` steps exceeds ``growth`` times that after the first step,
    the loop amplifies an over-strong push instead of absorbing it (a balancing robot whose
    motor is stronger than its model says falls from its first action). Measured (the shipped
    policies, seeds 0-9): InvertedDoublePendulum 3 of 10 starts grew 15-109x; on
    InvertedPendulum and Reacher the gap after 30 steps was at most 0.16x and 1.7x the first."""
    robot = sim.robot
    rng = np.random.default_rng(seed)
    incremental = bool(getattr(policy, "incremental", False))
    states = []
    if robot.make_env is not None:
        env = robot.make_env()
        try:
            for i in range(starts):
                obs, _ = env.reset(seed=seed + i)
                states.append(robot.measure(env, obs))
        finally:
            env.close()
    else:
        scale = np.where(weight > 0, 1.0 / np.where(weight > 0, weight, 1.0), 0.0)
        states = [robot.reference_state() + scale * rng.normal(size=robot.state_dim) for _ in range(starts)]

    def act(obs: np.ndarray, prev: np.ndarray) -> np.ndarray:
        return np.asarray(policy(obs, prev[None]) if incremental else policy(obs), float)[0]

    for x0 in states:
        ends = []
        for k in (1.0, factor):
            x, prev, path = np.asarray(x0, float), np.asarray(getattr(policy, "rest", 0.0), float), []
            for j in range(steps):
                a = prev = act(sim.obs_of(x), prev)  # an incremental policy's previous output
                x = sim.step_one(x, np.clip(a * k, robot.low, robot.high) if j == 0 else a)
                path.append(x)
            ends.append(np.array(path))
        gap = np.sqrt(np.sum((weight * (ends[1] - ends[0])) ** 2, axis=1))
        if not np.all(np.isfinite(gap)) or gap[-1] > growth * max(gap[0], 1e-12):
            return True
    return False
