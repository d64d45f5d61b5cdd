"""OneStepController built from an artifact, in the real MuJoCo task."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.baselines.mpc import MPCConfig
from dimctrl.baselines.one_step import OneStepConfig, OneStepController
from dimctrl.envs import make_env
from dimctrl.errors import ArtifactError, ControllerError, ObservationError
from tests.conftest import IP_POLICY


@pytest.mark.parametrize(
    ("mode", "twin", "error_model"),
    [("lqr", "learned", "linearized"), ("mpc", "learned", "linearized"), ("lqr", "simulator", "paper")],
)
@pytest.mark.parametrize("scenario", [None, "ip-weak-actuator"])
def test_controller_balances_the_pendulum_and_identifies_the_gain(ip_artifact, mode, twin, error_model, scenario):
    env = make_env("InvertedPendulum-v5", scenario=scenario, seed=1)
    ctrl = OneStepController.from_artifact(
        ip_artifact, mode=mode, env_id="InvertedPendulum-v5", twin=twin,
        config=OneStepConfig(error_model=error_model, mpc=MPCConfig(time_limit=1.0)),  # no timeouts: not a timing test
    )  # fmt: skip
    obs, _ = env.reset(seed=1)
    ctrl.reset(obs)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(300):
        a = ctrl.act(obs)
        assert np.all(np.isfinite(a)) and np.all((a >= low) & (a <= high))
        obs, _, terminated, truncated, _ = env.step(a)
        assert not (terminated or truncated)
    d = ctrl.diagnostics
    assert d is not None and d.gain is not None and d.counts["steps"] == 300
    expected = 0.3 if scenario else 1.0
    assert abs(d.gain[0] - expected) < 0.1 * expected
    if mode == "mpc":
        assert d.solver == "osqp" and d.counts["fallbacks"] == 0
    env.close()


def test_policy_and_model_from_separate_artifacts(ip_artifact):
    ctrl = OneStepController.from_artifact(IP_POLICY, model_path=ip_artifact)
    obs = np.zeros(4)
    ctrl.reset(obs)
    assert ctrl.compute(obs).shape == (1,)


def test_artifact_for_another_env_or_without_a_model_is_refused(ip_artifact):
    with pytest.raises(ArtifactError, match="not for Hopper-v5"):
        OneStepController.from_artifact(ip_artifact, env_id="Hopper-v5")
    with pytest.raises(ArtifactError, match="no dynamics model"):
        OneStepController.from_artifact(IP_POLICY)
    with pytest.raises(ControllerError, match="twin"):
        OneStepController.from_artifact(ip_artifact, twin="oracle")


def test_a_huge_observation_is_named_as_such_not_as_a_policy_failure(ip_artifact):
    ctrl = OneStepController.from_artifact(ip_artifact, mode="mpc", env_id="InvertedPendulum-v5")
    obs = np.zeros(4)
    ctrl.reset(obs)
    with pytest.raises(ObservationError, match=r"beyond float32 range \(.*index \[1\]\)"):
        ctrl.compute(np.array([0.0, 1e300, 0.0, 0.0]))
    assert np.all(np.isfinite(ctrl.compute(obs)))  # the controller is still usable
