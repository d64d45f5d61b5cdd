"""Deterministic policy evaluation over seeded episodes."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from dimctrl.rollout import run_episode


def run_episodes(
    act: Callable[[np.ndarray], np.ndarray],
    env: gym.Env[Any, Any],
    episodes: int,
    seed: int,
) -> dict[str, Any]:
    """Run ``episodes`` episodes with ``act`` and summarise the returns.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, so evaluations at different
    points of training see the same initial states.

    Returns
    -------
    dict
        ``return_mean``, ``return_std``, ``length_mean``, ``returns`` and ``lengths``.
    """
    episodes_run = [run_episode(env, act, seed + i) for i in range(episodes)]
    returns = [e.ret for e in episodes_run]
    lengths = [e.steps for e in episodes_run]
    return {
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "length_mean": float(np.mean(lengths)),
        "returns": returns,
        "lengths": lengths,
    }
