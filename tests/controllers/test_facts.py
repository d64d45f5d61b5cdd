"""The robot's facts given to the horizon residual as one value."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl import ResidualConfig, ResidualController
from dimctrl.controllers.facts import RobotFacts
from dimctrl.errors import ControllerError
from dimctrl.estimators.delay import DelayConfig


@pytest.fixture(scope="module")
def ip():
    return ResidualController.from_artifact("dim-sac-InvertedPendulum-v5")


def test_a_new_delay_takes_effect_at_once_keeping_the_actions_in_flight(ip):
    obs = np.zeros(4)
    ip.set_facts(RobotFacts(action_delay=2))
    ip.reset(obs)
    assert len(ip.state.pending) == 2
    first = ip.compute(obs)
    ip.set_facts(RobotFacts(action_delay=3))  # mid-episode: one more in flight, the sent one kept
    assert len(ip.state.pending) == 3 and np.array_equal(ip.state.pending[-1], first)
    ip.set_facts(RobotFacts(action_delay=1))
    assert len(ip.state.pending) == 1 and np.array_equal(ip.state.pending[-1], first)
    ip.set_facts(RobotFacts())
    assert ip.state.pending == [] and ip.delay == 0


def test_facts_of_a_scenario_are_what_its_datasheet_would_say(ip):
    facts = RobotFacts.of_scenario("ip-delay", ip.policy_low, ip.policy_high)
    assert facts.action_delay == 1 and facts.low is None and facts.sensor_noise == 0.0
    noisy = RobotFacts.of_scenario("ip-noisy", ip.policy_low, ip.policy_high)
    assert noisy.sensor_noise > 0


def test_facts_that_do_not_fit_are_refused_and_the_facts_in_force_stay(ip):
    ip.set_facts(RobotFacts(low=[-2.0], high=[2.0]))
    for bad, message in [
        (RobotFacts(low=[-1.0]), "together"),
        (RobotFacts(low=[1.0], high=[-1.0]), "low"),
        (RobotFacts(sensor_noise=-1.0), "sensor noise"),
        (RobotFacts(action_delay=1.5), "whole number"),
    ]:
        with pytest.raises(ControllerError, match=message):
            ip.set_facts(bad)
        assert ip.high[0] == 2.0
    with pytest.raises(ControllerError, match="RobotFacts"):
        ip.set_facts({"action_delay": 1})  # type: ignore[arg-type]
    ip.set_facts(RobotFacts())


def test_sensor_noise_needs_a_layout_to_filter_by():
    import gymnasium as gym

    env = gym.make("Walker2d-v5")
    with pytest.raises(ControllerError, match="layout"):
        ResidualController.from_env(env, lambda o: np.zeros(6), facts=RobotFacts(sensor_noise=0.1))


def test_the_controllers_state_carries_the_filter_and_the_actions_in_flight():
    # A still observation is no robot: the delay bank would take it for one without delay.
    cfg = ResidualConfig(delay=DelayConfig(enabled=False))
    ctrl = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5", config=cfg, facts=RobotFacts(action_delay=2))
    obs = np.array([0.0, 0.02, 0.0, 0.0])
    ctrl.reset(obs)
    for _ in range(3):
        ctrl.compute(obs)
    ctrl.model.filter._excess[:] = 0.5  # as if learned from innovations
    saved = ctrl.identification_state()
    assert len(saved["pending"]) == 2 and saved["filter"]["excess"] == [0.5] * 4
    facts = RobotFacts(action_delay=2)
    other = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5", config=cfg, facts=facts)
    other.reset(obs)
    other.load_identification(saved)
    np.testing.assert_array_equal(other.state.pending, ctrl.state.pending)
    np.testing.assert_array_equal(other.state.last_action, ctrl.state.last_action)
    np.testing.assert_array_equal(other.model.filter._excess, 0.5)
    saved["pending"] = [[np.nan]]
    with pytest.raises(ControllerError, match="in flight"):
        other.load_identification(saved)
