"""The shared closed-loop episode."""

from __future__ import annotations

import numpy as np

from dimctrl.envs import make_env
from dimctrl.rollout import run_episode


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
