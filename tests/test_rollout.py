"""The shared closed loops: one evaluated episode, and the collector of transitions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dimctrl.envs import make_env, mujoco_handles
from dimctrl.rollout import run_episode, transitions, with_noise


class _Counting:
    """A controller that records its protocol calls and pushes the cart one way."""

    def __init__(self) -> None:
        self.resets: list[np.ndarray] = []
        self.calls = 0

    def reset(self, obs: np.ndarray) -> None:
        self.resets.append(obs.copy())

    def compute(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        return np.array([3.0])


def test_an_episode_resets_the_controller_and_ends_with_the_environment():
    env = make_env("InvertedPendulum-v5", seed=0)
    ctrl = _Counting()
    seen = []
    result = run_episode(env, ctrl, seed=4, on_call=lambda k, obs, a, s: seen.append((k, float(a[0]))))
    first, _ = env.reset(seed=4)
    np.testing.assert_array_equal(ctrl.resets[0], first)  # reset with the seeded start
    assert len(ctrl.resets) == 1 and ctrl.calls == result.steps == len(result.latency_us) == len(seen)
    assert [k for k, _ in seen] == list(range(result.steps))
    assert result.steps < 1000  # pushed one way, the pole falls: the environment ended it
    assert result.ret == result.steps - 1  # a point per step, none for the one where it falls
    assert result.distance_return is None


def test_a_step_limit_and_a_plain_policy():
    env = make_env("Reacher-v5", seed=0)
    result = run_episode(env, lambda obs: np.zeros(2), seed=0, max_steps=7)
    assert result.steps == 7
    assert result.distance_return is not None and result.distance_return < 0  # Reacher's distance part
    assert result.ret <= 0


def test_transitions_restart_episodes_and_reseed_from_the_rng():
    env = make_env("InvertedPendulum-v5", seed=0)
    starts = []

    def push(obs):
        return np.array([3.0], dtype=np.float32)

    push.reset = lambda: starts.append(True)
    rng = np.random.default_rng(5)
    steps = list(itertools.islice(transitions(env, push, seed=4, rng=rng), 60))
    ends = [k for k, s in enumerate(steps) if s.done]
    assert len(ends) >= 2  # pushed one way the pole falls within tens of steps, again and again
    assert len(starts) == 1 + sum(s.done for s in steps[:-1])  # the actor's reset at every episode's start
    assert [s.episode for s in steps[: ends[0] + 1]] == [0] * (ends[0] + 1)
    assert steps[ends[0] + 1].episode == 1 and steps[ends[0] + 1].t == 0
    for a, b in itertools.pairwise(steps):
        if not a.done:
            np.testing.assert_array_equal(a.next_obs, b.obs)  # one continuous trajectory within an episode
    first, _ = env.reset(seed=4)
    np.testing.assert_array_equal(steps[0].obs, first)
    second_seed = int(np.random.default_rng(5).integers(2**31))
    np.testing.assert_array_equal(steps[ends[0] + 1].obs, env.reset(seed=second_seed)[0])


def test_transitions_measure_the_state_before_and_after_each_step():
    env = make_env("Hopper-v5", seed=0)
    data = mujoco_handles(env)[1]
    zero = np.zeros(3, dtype=np.float32)
    for step in itertools.islice(transitions(env, lambda o: zero, seed=1, measure=lambda e, o: data.qpos.copy()), 5):
        np.testing.assert_array_equal(step.next_state, data.qpos)  # at the yield: just after the step
        assert not np.array_equal(step.state, step.next_state)


def test_with_noise_draws_one_share_per_episode_and_stays_in_range():
    rng = np.random.default_rng(0)
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    actor = with_noise(lambda b: np.zeros((len(b), 2)), low, high, rng, shares=(0.0, 5.0))
    spreads = set()
    for _ in range(20):
        actor.reset()
        actions = np.array([actor(np.zeros(3)) for _ in range(50)])
        assert np.all(actions >= low) and np.all(actions <= high) and actions.dtype == np.float32
        spreads.add(bool(np.any(actions != 0)))
    assert spreads == {True, False}  # some episodes drew the share 0, some the share 5
    fixed = with_noise(lambda o: np.zeros(2), low, high, np.random.default_rng(1), std=0.1, batched=False)
    assert 0.05 < np.std([fixed(np.zeros(3)) for _ in range(400)]) < 0.15
    with pytest.raises(ValueError, match="not both"):
        with_noise(lambda o: o, low, high, rng, shares=(0.1,), std=0.1)
