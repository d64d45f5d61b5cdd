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


@pytest.mark.parametrize(("env_id", "first"), [("Hopper-v5", 6), ("InvertedDoublePendulum-v5", 3)])
def test_a_velocity_at_the_observations_clip_is_reported_as_only_a_bound(env_id, first):
    sim = BatchSimulator(env_id)
    x = np.concatenate([sim.model.qpos0, np.zeros(sim.nv + sim.na)])
    assert sim.censored(sim.obs_of(x)[0]) is None
    x[first] = -15.0  # past the clip: the observation says -10
    x[first + 2] = 9.9  # within it
    obs = sim.obs_of(x)[0]
    assert sim.state_of(obs[None])[0][first] == -10.0
    censored = sim.censored(obs)
    assert censored is not None and np.flatnonzero(censored).tolist() == [first]
    obs[5] = -1e3  # the same velocity past the clip: a glitch, not a clipped reading
    assert sim.censored(obs) is None
    assert BatchSimulator("InvertedPendulum-v5").censored(np.full(4, 10.0)) is None  # its observation clips nothing
