"""Network-level adaptation of the learned twin."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dimctrl.artifacts import load_policy
from dimctrl.controllers.horizon import ResidualConfig
from dimctrl.estimators.adaptation import AdaptationConfig, NetworkAdaptation
from dimctrl.frozen import FrozenPolicy
from dimctrl.models.state_twin import StateTwinConfig, collect_transitions, fit_state_twin
from dimctrl.robot.learned_simulator import LearnedSimulator
from dimctrl.robot.simulator import BatchSimulator
from dimctrl.scenarios import ModelPerturber, get_scenario

ENV = "InvertedDoublePendulum-v5"


@pytest.fixture(scope="module")
def twin_and_damped():
    policy = FrozenPolicy(load_policy(f"dim-sac-{ENV}"))
    twin, _ = fit_state_twin(ENV, policy, StateTwinConfig(hidden=(64, 64), steps=2000, epochs=10), seed=0)
    data = collect_transitions(ENV, policy, 600, (0.1, 0.3), seed=1)
    real = BatchSimulator(ENV)  # the damped robot's step of the same states
    ModelPerturber(real.model, real._data, get_scenario("idp-damped"), ENV).apply(
        get_scenario("idp-damped").sample(np.random.default_rng(0))
    )
    x_next = real.step(data["x"], data["a"])
    return twin, data["x"], data["a"], x_next


def _error(sim: LearnedSimulator, x, a, x_next, scale):
    return float(np.mean(((sim.step(x, a) - x_next) / scale) ** 2))


def test_adapting_on_a_changed_robot_cuts_its_prediction_error(twin_and_damped):
    twin, x, a, x_next = twin_and_damped
    before = [p.detach().clone() for p in twin.net.parameters()]
    cfg = AdaptationConfig(enabled=True, every=25, gradient_steps=20, buffer=400)
    adaptation = NetworkAdaptation(twin, cfg, seed=0)
    scale = np.where(twin.d_std.numpy() > 0, twin.d_std.numpy(), np.inf)
    train, test = slice(0, 400), slice(400, 600)
    sim = LearnedSimulator(twin)
    nominal_error = _error(sim, x[test], a[test], x_next[test], scale)
    changed = [adaptation.observe(x[i], a[i], x_next[i]) for i in range(train.stop)]
    assert sum(changed) == adaptation.rounds == 400 // 25 - 2  # none before a minibatch's worth (64)
    sim.set_network(adaptation.twin.net)
    adapted_error = _error(sim, x[test], a[test], x_next[test], scale)
    assert adapted_error < 0.5 * nominal_error  # held-out steps of the damped robot
    assert all(torch.equal(p, q) for p, q in zip(twin.net.parameters(), before, strict=True))  # a copy adapts
    adaptation.reset()
    sim.set_network(adaptation.twin.net)
    assert _error(sim, x[test], a[test], x_next[test], scale) == pytest.approx(nominal_error)


def test_the_adaptation_state_round_trips_and_checks_its_shapes(twin_and_damped):
    twin, x, a, x_next = twin_and_damped
    cfg = AdaptationConfig(enabled=True, every=10, buffer=100, batch_size=16)
    first = NetworkAdaptation(twin, cfg)
    for i in range(50):
        first.observe(x[i], a[i], x_next[i])
    state = json.loads(json.dumps(first.state_dict(), default=lambda v: v.tolist()))
    second = NetworkAdaptation(twin, cfg)
    second.load_state_dict(state)
    assert second.count == 50 and second.rounds == first.rounds > 0
    for p, q in zip(first.twin.net.parameters(), second.twin.net.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    with pytest.raises(ValueError, match="buffer"):
        NetworkAdaptation(twin, AdaptationConfig(enabled=True, buffer=10)).load_state_dict(state)
    assert not first.observe(x[0] * np.nan, a[0], x_next[0])  # a non-finite step is not kept
    assert first.count == 50


def test_adaptation_is_configured_only_for_the_learned_twin():
    with pytest.raises(ValueError, match="twin='learned'"):
        ResidualConfig(adaptation=AdaptationConfig(enabled=True))
    with pytest.raises(ValueError, match=">= 1"):
        AdaptationConfig(every=0)


def test_the_controller_predicts_with_the_adapted_network_and_keeps_it():
    from dimctrl.controllers.horizon import ResidualController
    from dimctrl.envs import make_env
    from dimctrl.estimators.physics_id import PhysicsConfig

    config = ResidualConfig(twin="learned", physics=PhysicsConfig(enabled=False),
                            adaptation=AdaptationConfig(enabled=True, every=20, batch_size=32))  # fmt: skip
    ctrl = ResidualController.from_artifact(f"dim-sac-{ENV}", config=config)
    env = make_env(ENV, scenario="idp-damped", seed=0)
    steps, seed = 0, 0
    while steps < 120:
        obs, _ = env.reset(seed=seed)
        ctrl.reset(obs)
        done = False
        while not done and steps < 120:
            obs, _, terminated, truncated, _ = env.step(ctrl.compute(obs))
            done, steps = terminated or truncated, steps + 1
        seed += 1
    adaptation = ctrl.model.adaptation
    assert adaptation is not None and 100 < adaptation.count < 120  # an episode's first step is no transition
    assert adaptation.rounds == adaptation.count // 20 - 1  # every 20, from 32 transitions on
    x = ctrl.state.last_state
    a = np.zeros(1)
    assert np.abs(ctrl.predictor.step_one(x, a) - ctrl.nominal.step_one(x, a)).max() > 0  # it moved
    state = ctrl.identification_state()
    other = ResidualController.from_artifact(f"dim-sac-{ENV}", config=config)
    other.load_identification(state)
    np.testing.assert_allclose(other.predictor.step_one(x, a), ctrl.predictor.step_one(x, a))
