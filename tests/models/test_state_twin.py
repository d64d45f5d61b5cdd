"""The learned state twin: fitting, its NumPy stepping, artifacts, and the horizon residual on it."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from dimctrl.artifacts import ArtifactError, load_policy, load_state_twin, save_state_twin
from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.errors import ControllerError
from dimctrl.estimators.correction import CorrectionConfig
from dimctrl.frozen import FrozenPolicy
from dimctrl.models.state_twin import StateTwinConfig, collect_transitions, fit_state_twin
from dimctrl.resources import shipped_policy
from dimctrl.robot import Robot
from dimctrl.robot.learned_simulator import InputGains, LearnedSimulator, gain_parameters

ENV = "InvertedDoublePendulum-v5"
TINY = StateTwinConfig(hidden=(64, 64), steps=2000, epochs=10, batch_size=64, jacobian_weight=1.0)


@pytest.fixture(scope="module")
def fitted():
    policy = FrozenPolicy(load_policy(f"dim-sac-{ENV}"))
    twin, report = fit_state_twin(ENV, policy, TINY, seed=0)
    return policy, twin, report


def test_collected_jacobians_are_the_simulators_sensitivities():
    policy = FrozenPolicy(load_policy(f"dim-sac-{ENV}"))
    data = collect_transitions(ENV, policy, 20, (0.1,), seed=0, jacobians=True)
    from dimctrl.robot.simulator import BatchSimulator

    sim = BatchSimulator(ENV)
    x, a, J = data["x"][5], data["a"][5], data["jacobian"][5]
    dx = 1e-4 * np.random.default_rng(0).normal(size=x.shape)
    moved = sim.step_one(x + dx, a) - sim.step_one(x, a)
    np.testing.assert_allclose(moved, J[:, : len(x)] @ dx, atol=1e-6)
    np.testing.assert_allclose(data["x_next"][5], sim.step_one(x, a))


def test_the_fit_reports_held_out_errors_and_the_closed_loop_drift(fitted):
    _, _, report = fitted
    assert report["transitions"] == TINY.steps
    for key in ("holdout_one_step_mse", "holdout_jacobian_mse", "final_loss"):
        assert np.isfinite(report[key]) and report[key] >= 0
    assert set(report["rollout_error"]) == {"5", "10", "20"}
    # Better than predicting no change (the standardised change has variance 1) even when tiny.
    assert report["holdout_one_step_mse"] < 0.5


def test_the_numpy_twin_steps_as_the_network(fitted):
    _, twin, _ = fitted
    sim = LearnedSimulator(twin)
    rng = np.random.default_rng(1)
    x, a = rng.normal(size=(4, twin.state_dim)) * 0.1, rng.uniform(-1, 1, (4, twin.action_dim))
    with torch.no_grad():
        expected = twin(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(a, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(sim.step(x, a), expected, atol=1e-4)
    np.testing.assert_allclose(sim.step_one(x[0], a[0]), sim.step(x, a)[0])
    # The input gain scales the action the network sees.
    InputGains(sim, gain_parameters(twin.action_dim)).apply(np.array([0.5]))
    np.testing.assert_allclose(sim.step(x, a), LearnedSimulator(twin).step(x, 0.5 * a))


def test_the_twin_is_saved_into_an_artifact_and_loaded_back(fitted, tmp_path):
    _, twin, report = fitted
    folder = tmp_path / "policy"
    shutil.copytree(shipped_policy(f"dim-sac-{ENV}"), folder)
    for stale in folder.glob("state_twin-*.safetensors"):  # start from an artifact without one
        stale.unlink()
    save_state_twin(folder, twin, report)
    loaded = load_state_twin(folder, ENV)
    x = torch.zeros(1, twin.state_dim)
    a = torch.zeros(1, twin.action_dim)
    with torch.no_grad():
        assert torch.equal(loaded(x, a), twin(x, a))
    assert load_policy(folder).env_id == ENV  # the policy is untouched
    with pytest.raises(ArtifactError, match="fitted for"):
        load_state_twin(folder, "Hopper-v5")


def test_an_artifact_without_a_twin_says_how_to_add_one():
    with pytest.raises(ArtifactError, match="fit-twin"):
        load_state_twin(shipped_policy("sac-Hopper-v5"))


def test_the_learned_twin_needs_a_twin(fitted):
    policy, twin, _ = fitted
    cfg = ResidualConfig(twin="learned")
    with pytest.raises(ArtifactError, match="fit-twin"):  # the shipped SAC policy carries no twin
        ResidualController.from_artifact(
            shipped_policy("sac-InvertedPendulum-v5"),
            config=cfg,
        )
    with pytest.raises(ControllerError, match="state twin fitted for"):
        ResidualController(ENV, policy, cfg)
    with pytest.raises(ControllerError, match="simulator"):
        ResidualController(ENV, policy, cfg, state_twin=twin, true_model=Robot.from_env_id(ENV).model)


def test_the_horizon_residual_identifies_the_input_gain_of_a_learned_plant(fitted):
    """The plant is the twin itself with its motor at half strength: the controller, planning
    with the twin, identifies the gain and keeps every action finite and in range."""
    policy, twin, _ = fitted
    cfg = ResidualConfig(twin="learned", correction=CorrectionConfig(enabled=True))
    ctrl = ResidualController(ENV, policy, cfg, state_twin=twin)
    plant = LearnedSimulator(twin)
    InputGains(plant, gain_parameters(1)).apply(np.array([0.5]))
    rng = np.random.default_rng(0)
    x = np.zeros(twin.state_dim)
    x[1:3] = 0.02 * rng.normal(size=2)
    obs = plant.obs_of(x)[0]
    ctrl.reset(obs)
    for _ in range(40):
        action = ctrl.compute(obs)
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        x = plant.step_one(x, action + 0.05 * rng.normal(size=1))  # excitation
        obs = plant.obs_of(x)[0]
    assert ctrl.model.identifier.trusted
    assert abs(ctrl.gain[0] - 0.5) < 0.1


def test_a_coordinate_that_never_changes_is_predicted_constant():
    from dimctrl.models.state_twin import StateTwin

    twin = StateTwin("Reacher-v5", 10, 8, 2, 4, (8,))
    rng = np.random.default_rng(0)
    x, a = rng.normal(size=(50, 8)), rng.normal(size=(50, 2))
    x_next = x + 0.1 * rng.normal(size=(50, 8))
    x_next[:, 2:4] = x[:, 2:4]  # the target does not move
    x[:, 6] = 0.0  # an input that never varies (as Hopper's x position, which its observation lacks)
    twin.set_normalizer(x, a, x_next)
    assert twin.moving.tolist() == [True, True, False, False, True, True, True, True]
    sim = LearnedSimulator(twin)
    stepped = sim.step(x, a)
    np.testing.assert_array_equal(stepped[:, 2:4], x[:, 2:4])
    moved = x.copy()
    moved[:, 6] = 3.0  # far outside the data: no effect on the prediction of the others
    np.testing.assert_allclose(np.delete(sim.step(moved, a) - moved, 6, 1), np.delete(stepped - x, 6, 1))


def test_a_diverging_twin_is_reported_not_a_crash(fitted):
    import json

    from dimctrl.models.state_twin import StateTwin, rollout_error

    policy, good, _ = fitted
    bad = StateTwin(ENV, good.obs_dim, good.state_dim, good.action_dim, good.nq, (8,))
    with torch.no_grad():
        bad.d_std.fill_(1e30)  # every step explodes
        bad.net[-1].bias.fill_(1e30)
    starts = np.zeros((5, good.state_dim))
    report = rollout_error(bad, policy, starts)
    json.dumps(report, allow_nan=False)  # what the artifact's metadata must hold
    assert report["20"]["diverged"] == 1.0 and report["20"]["median"] is None
