import numpy as np
import pytest
import torch

from dimctrl.envs import make_env
from dimctrl.models.tasks import task_functions


def _rollout(env_id, steps=3000, seed=0):
    env = make_env(env_id, seed=seed)
    rng = np.random.default_rng(seed)
    rows = []
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        rows.append((obs, a, nxt, r, term))
        obs = env.reset()[0] if term or trunc else nxt
    s, a, s2, r, d = (torch.as_tensor(np.array(x), dtype=torch.float32) for x in zip(*rows, strict=True))
    return s, a, s2, r, d.bool()


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "Reacher-v5"])
def test_exact_tasks_match_the_environment(env_id):
    s, a, s2, r, d = _rollout(env_id)
    fns = task_functions(env_id)
    torch.testing.assert_close(fns.reward(s, a, s2), r, atol=1e-4, rtol=1e-4)
    assert torch.equal(fns.terminated(s2), d)


def test_hopper_termination_is_exact_and_reward_close():
    s, a, s2, r, d = _rollout("Hopper-v5")
    fns = task_functions("Hopper-v5")
    assert torch.equal(fns.terminated(s2), d)
    assert (fns.reward(s, a, s2) - r).abs().mean() < 0.05


def test_double_pendulum_functions_agree_almost_always():
    s, a, s2, r, d = _rollout("InvertedDoublePendulum-v5")
    fns = task_functions("InvertedDoublePendulum-v5")
    assert (fns.terminated(s2) == d).float().mean() > 0.97
    assert (fns.reward(s, a, s2) - r).abs().median() < 0.1


def test_unknown_task_has_no_functions():
    assert task_functions("dmc:cartpole-balance") is None
