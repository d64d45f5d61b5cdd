"""Twins and the frozen NumPy networks agree with torch and with MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dimctrl.artifacts import load_model, load_policy
from dimctrl.baselines.one_step import OneStepConfig, OneStepController
from dimctrl.baselines.twin import LinearTwin, ModelTwin, SimulatorTwin, error_scale
from dimctrl.config import ModelConfig
from dimctrl.envs import make_env
from dimctrl.errors import ControllerError
from dimctrl.frozen import FrozenMLP, FrozenPolicy
from dimctrl.models.incremental import IncrementalModel
from dimctrl.networks import mlp


@pytest.mark.parametrize("activation", [torch.nn.ReLU, torch.nn.SiLU, torch.nn.Tanh])
def test_frozen_mlp_and_its_jacobian_match_torch(activation):
    torch.manual_seed(0)
    net = mlp(7, 5, (32, 16), activation=activation).double()
    x = np.random.default_rng(0).normal(size=7)
    frozen = FrozenMLP(net, dtype=np.float64)
    out, jac = frozen.with_jacobian(x, slice(2, 6), slice(1, 4))
    xt = torch.as_tensor(x)
    np.testing.assert_allclose(out, net(xt).detach().numpy(), atol=1e-12)
    full = torch.autograd.functional.jacobian(net, xt).numpy()
    np.testing.assert_allclose(jac, full[1:4, 2:6], atol=1e-10)
    np.testing.assert_allclose(frozen(np.stack([x, x])), net(torch.stack([xt, xt])).detach().numpy(), atol=1e-12)
    single = FrozenMLP(net)  # float32 arithmetic, float64 out
    assert single(x).dtype == np.float64
    np.testing.assert_allclose(single(x), out, atol=1e-5)


@pytest.mark.parametrize("batch", [1, 2, 3, 4])
def test_frozen_mlp_of_wide_layers_matches_torch_at_every_small_batch(batch):
    # Batches of 2 and 3 go through the wide layers row by row, the others as one matrix product.
    torch.manual_seed(2)
    net = mlp(9, 6, (96, 80)).double()
    x = np.random.default_rng(batch).normal(size=(batch, 9))
    expected = net(torch.as_tensor(x)).detach().numpy()
    np.testing.assert_allclose(FrozenMLP(net, dtype=np.float64)(x), expected, atol=1e-12)
    np.testing.assert_allclose(FrozenMLP(net)(x), expected, atol=1e-4)
    head = FrozenMLP(net, dtype=np.float64).first_outputs(2)
    np.testing.assert_allclose(head(x), expected[:, :2], atol=1e-12)
    np.testing.assert_allclose(head.with_jacobian(x[0], slice(0, 9), slice(0, 2))[0], expected[0, :2], atol=1e-12)


def test_frozen_mlp_refuses_other_layers():
    with pytest.raises(TypeError, match="FrozenMLP"):
        FrozenMLP(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(), torch.nn.Linear(2, 2)))


def test_frozen_policy_matches_the_policy(ip_artifact):
    policy = load_policy(ip_artifact)
    frozen = FrozenPolicy(policy)
    obs = np.random.default_rng(0).normal(size=(20, 4)) * 0.3
    np.testing.assert_allclose(frozen(obs), policy.act(obs), atol=1e-5)
    for batch in (1, 2, 3):
        np.testing.assert_allclose(frozen(obs[:batch]), policy.act(obs[:batch]), atol=1e-5)
    np.testing.assert_allclose(frozen(obs[0]), policy.act(obs[:1])[0], atol=1e-5)


@pytest.mark.parametrize("form", ["affine", "paper"])
@pytest.mark.parametrize("diagonal", [False, True])
def test_model_twin_fast_path_matches_the_torch_model(form, diagonal):
    torch.manual_seed(1)
    n = m = 3
    model = IncrementalModel(n, m, ModelConfig(form=form, hidden=(32, 32), diagonal=diagonal)).eval()
    with torch.no_grad():
        for name, value in (("s_mean", 0.3), ("s_std", 2.0), ("a_mean", -0.1), ("a_std", 0.5), ("d_std", 0.2)):
            getattr(model, name).fill_(value)
    twin = ModelTwin(model)
    assert twin._fast
    rng = np.random.default_rng(0)
    for _ in range(5):
        s, a_prev, a = rng.normal(size=n), rng.normal(size=m), rng.normal(size=m)
        loc = twin.local(s, a_prev, with_A=True)
        A, B = model.linearize(s, a_prev)
        np.testing.assert_allclose(loc.B, B, atol=1e-5)
        np.testing.assert_allclose(loc.A, A, atol=1e-5)
        t = [torch.as_tensor(v, dtype=torch.float32)[None] for v in (s, a_prev, a)]
        expected = model.predict(*t)[0].detach().numpy()
        np.testing.assert_allclose(twin.predict(s, a_prev, a), expected, atol=1e-5)


@pytest.mark.parametrize(
    "config", [ModelConfig(form="delta", hidden=(16,)), ModelConfig(form="affine", hidden=(16,), members=3)]
)
def test_model_twin_torch_path_for_the_delta_form_and_ensembles(config):
    model = IncrementalModel(3, 2, config).eval()
    twin = ModelTwin(model)
    assert not twin._fast
    s, a = np.ones(3), np.zeros(2)
    loc = twin.local(s, a, with_A=True)
    A, B = model.linearize(s, a)
    np.testing.assert_allclose(loc.B, B)
    assert loc.A is not None
    np.testing.assert_allclose(loc.A, A)


def test_model_twin_of_an_artifact(ip_artifact):
    twin = ModelTwin(load_model(ip_artifact))
    assert twin._fast and twin.obs_dim == 4 and twin.action_dim == 1
    assert np.all(twin.scale() > 0)


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Reacher-v5"])
def test_simulator_twin_reproduces_the_environment_step(env_id):
    env = make_env(env_id, seed=3)
    twin = SimulatorTwin(env_id)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    a_prev = np.zeros(env.action_space.shape)
    for _ in range(10):
        a = rng.uniform(env.action_space.low, env.action_space.high)
        predicted = twin.predict(obs, a_prev, a)
        obs, *_ = env.step(a)
        np.testing.assert_allclose(predicted, obs, atol=1e-6)
        a_prev = a
    loc = twin.local(obs, a_prev, with_A=twin.can_linearize_state)
    assert loc.B.shape == (env.observation_space.shape[0], env.action_space.shape[0])
    assert np.all(np.isfinite(loc.B)) and np.abs(loc.B).max() > 0
    env.close()


def test_simulator_twin_refuses_what_it_cannot_do():
    with pytest.raises(ControllerError, match="not for Walker2d-v5"):
        SimulatorTwin("Walker2d-v5")
    twin = SimulatorTwin("InvertedDoublePendulum-v5")
    with pytest.raises(ControllerError, match="dependent coordinates"):
        twin.local(np.r_[0, 0, 0, 1, 1, np.zeros(4)], np.zeros(1), with_A=True)


def test_coordinates_that_never_change_are_left_out_of_the_error():
    # A double integrator plus a goal coordinate that the data never saw change.
    A = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    B = np.array([[0.0], [0.1], [0.0]])
    twin = LinearTwin(A, B, scale=np.array([0.05, 0.1, 1e-6]))
    scale, weight = error_scale(twin)
    np.testing.assert_allclose(scale, [0.05, 0.1, 1.0])
    np.testing.assert_allclose(weight, [20.0, 10.0, 0.0])

    def policy(s):
        return np.array([-s[0] - s[1]])

    def actions(goal_noise):
        ctrl = OneStepController(policy, twin, [-1.0], [1.0], OneStepConfig(mode="lqr"))
        s = np.array([0.3, 0.0, 2.0])
        ctrl.reset(s)
        out, rng = [], np.random.default_rng(0)
        for _ in range(50):
            a = ctrl.compute(s + np.array([0.0, 0.0, goal_noise * rng.standard_normal()]))
            s = A @ s + 0.5 * B @ a  # a weaker actuator than the twin's
            out.append(a)
        return np.array(out), ctrl.diagnostics

    clean, _ = actions(0.0)
    noisy, diagnostics = actions(0.01)
    # Noise on the goal coordinate reaches neither the action nor the error measure.
    np.testing.assert_allclose(noisy, clean, atol=1e-9)
    assert diagnostics is not None and np.isfinite(diagnostics.error_rms) and diagnostics.error_rms < 1.0
