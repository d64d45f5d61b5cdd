"""A batch split over two ``MjData`` (:meth:`BatchSimulator.step_split`): the same numbers on
one thread or on two, each half a plain step of its own data."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.robot.simulator import BatchSimulator
from dimctrl.threads import helper


def _batch(sim: BatchSimulator, rows: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.concatenate([sim.model.qpos0, np.zeros(sim.nv + sim.na)])
    states = x[None] + 0.01 * rng.standard_normal((rows, sim.state_dim))
    return states, rng.uniform(-0.5, 0.5, (rows, sim.action_dim))


@pytest.mark.parametrize("env_id", ["Hopper-v5", "InvertedDoublePendulum-v5"])
def test_a_split_batch_gives_the_same_states_on_one_thread_and_on_two(env_id):
    one, two = BatchSimulator(env_id), BatchSimulator(env_id)
    for seed in range(3):  # the warm starts carry on from call to call alike
        x, a = _batch(one, 7, seed)
        alone, beside = one.step_split(x, a), two.step_split(x, a, pool=helper())
        np.testing.assert_array_equal(alone, beside)
    # Each half is a plain step: where nothing touches, the batch stepped in one piece.
    if env_id != "Hopper-v5":
        np.testing.assert_allclose(alone, BatchSimulator(env_id).step(x, a), rtol=0, atol=1e-12)
