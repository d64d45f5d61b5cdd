"""The policy's value function: fitting, the folded network, artifacts, and the horizon residual's terminal term."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from dimctrl.artifacts import ArtifactError, load_policy, load_value, save_value
from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.envs import make_env
from dimctrl.errors import ControllerError
from dimctrl.frozen import FrozenMLP, FrozenPolicy
from dimctrl.models.value import ValueConfig, collect_returns, fit_value
from dimctrl.resources import shipped_policy

ENV = "InvertedDoublePendulum-v5"
TINY = ValueConfig(hidden=(32, 32), steps=3000, iterations=1500, batch_size=128, truncation_margin=100)


@pytest.fixture(scope="module")
def fitted():
    policy = FrozenPolicy(load_policy(f"dim-sac-{ENV}"))
    value, report = fit_value(ENV, policy, TINY, seed=0)
    return policy, value, report


def test_the_returns_are_discounted_sums_to_the_episode_end():
    policy = FrozenPolicy(load_policy(f"dim-sac-{ENV}"))
    cfg = ValueConfig(steps=200, noise=(0.3,), truncation_margin=0, gamma=0.9)
    obs, ret, episodes = collect_returns(ENV, policy, cfg, seed=1)
    assert episodes >= 1 and obs.shape == (len(ret), 9) and np.all(np.isfinite(ret))
    # IDP pays at most 10 a step: a return is at most that over the discounted future, and the
    # last state's (no margin kept back) is its one reward.
    assert np.all(ret <= 10.0 / (1 - 0.9)) and ret[-1] <= 10.0
    # Within an episode each return is the reward plus the discounted next one.
    rewards = ret[:-1] - 0.9 * ret[1:]
    assert np.mean(rewards <= 10.0 + 1e-9) > 0.95


def test_the_value_fits_held_out_returns_and_folds_into_a_plain_network(fitted):
    _, value, report = fitted
    assert report["holdout_r2"] > 0.3 and report["states"] > 1000
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(5, 9)), dtype=torch.float32)
    with torch.no_grad():
        folded = value.folded()(obs)[:, 0]
        np.testing.assert_allclose(folded.numpy(), value(obs).numpy(), rtol=1e-4, atol=1e-3)
    # The NumPy copy's gradient is the network's.
    frozen = FrozenMLP(value.folded(), np.float64)
    x = obs[0].double().numpy()
    _, grad = frozen.with_jacobian(x, slice(0, 9), slice(0, 1))
    probe = obs[:1].clone().requires_grad_(True)
    value(probe).sum().backward()
    np.testing.assert_allclose(grad[0], probe.grad[0].numpy(), rtol=1e-3, atol=1e-3)


def test_the_value_is_saved_into_an_artifact_and_loaded_back(fitted, tmp_path):
    _, value, report = fitted
    folder = tmp_path / "policy"
    shutil.copytree(shipped_policy(f"dim-sac-{ENV}"), folder)
    save_value(folder, value, report)
    loaded = load_value(folder, ENV)
    obs = torch.zeros(2, 9)
    with torch.no_grad():
        assert torch.equal(loaded(obs), value(obs))
    assert load_policy(folder).env_id == ENV  # the rest is untouched
    with pytest.raises(ArtifactError, match="fitted for"):
        load_value(folder, "Hopper-v5")
    with pytest.raises(ArtifactError, match="fit-value"):
        load_value(shipped_policy("sac-Hopper-v5"))


def test_config_is_checked():
    for bad in ({"gamma": 1.0}, {"steps": 10}, {"noise": (-0.1,)}, {"hidden": ()}):
        with pytest.raises(ValueError):
            ValueConfig(**bad)
    with pytest.raises(ValueError, match="terminal_value"):
        ResidualConfig(terminal_value=-1.0)


def _actions(ctrl, steps=30):
    env = make_env(ENV, scenario="idp-weak-actuator", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    out = []
    for _ in range(steps):
        a = ctrl.compute(obs)
        out.append(a)
        obs, *_ = env.step(a)
    env.close()
    return np.array(out)


def test_the_terminal_value_enters_the_residual(fitted):
    policy, value, _ = fitted
    with pytest.raises(ControllerError, match="fit-value"):
        ResidualController(ENV, policy, ResidualConfig(terminal_value=1.0))
    # An iteration bound instead of the 5 ms time limit, so that load cannot change the solves.
    bounded = ResidualConfig(time_limit=10.0, max_iter=1000)
    plain = _actions(ResidualController(ENV, policy, bounded))
    flat = type(value)(ENV, 9, (32, 32), 0.99)  # a value without a gradient: the tracking alone
    torch.nn.init.zeros_(flat.net[-1].weight)
    cfg = replace(bounded, terminal_value=1.0)
    np.testing.assert_allclose(_actions(ResidualController(ENV, policy, cfg, value=flat)), plain)
    valued = _actions(ResidualController(ENV, policy, cfg, value=value))
    assert np.all(np.isfinite(valued)) and np.all(np.abs(valued) <= 1.0)
    assert not np.allclose(valued, plain)
