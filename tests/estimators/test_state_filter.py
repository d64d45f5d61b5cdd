"""The Kalman filter on the simulator state: alone on a linear plant, and in the horizon residual."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.controllers.facts import RobotFacts
from dimctrl.controllers.horizon import ResidualController
from dimctrl.envs import make_env
from dimctrl.errors import ControllerError
from dimctrl.estimators.state_filter import StateFilter


def test_the_filter_removes_most_of_the_noise_of_a_known_linear_plant():
    rng = np.random.default_rng(0)
    A = np.array([[1.0, 0.05], [0.0, 0.98]])
    noise = 0.05
    kf = StateFilter(scale=np.array([0.05, 0.1]), process_std=0.05)
    R = noise**2 * np.eye(2)
    x = np.array([0.3, -0.2])
    estimate, raw_err, filt_err = None, [], []
    for k in range(400):
        measured = x + noise * rng.normal(size=2)
        prior = None if estimate is None else A @ estimate
        estimate = kf.update(measured, R, prior, A if k else None)
        if k >= 50:
            raw_err.append(measured - x)
            filt_err.append(estimate - x)
        x = A @ x + 0.0025 * rng.normal(size=2)  # the model's error: 0.05 typical steps
    raw, filt = np.sqrt(np.mean(np.square(raw_err), 0)), np.sqrt(np.mean(np.square(filt_err), 0))
    assert np.all(filt < 0.5 * raw), (raw, filt)
    with pytest.raises(ValueError, match="process_std"):
        StateFilter(np.ones(2), 0.0)


def test_the_controller_filters_a_noisy_robots_measurements():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", mode="none")
    with pytest.raises(ControllerError, match="finite"):
        ctrl.set_facts(RobotFacts(sensor_noise=float("nan")))
    ctrl.set_facts(RobotFacts(sensor_noise=0.05))
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-noisy", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    data = env.unwrapped.data
    raw, filtered = [], []
    for _ in range(100):
        true = np.concatenate([data.qpos, data.qvel])
        action = ctrl.compute(obs)
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        raw.append(ctrl.nominal.state_of(obs)[0] - true)
        filtered.append(ctrl.state.last_state - true)
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            break
    env.close()
    raw_rms, filtered_rms = np.sqrt(np.mean(np.square(raw[10:]), 0)), np.sqrt(np.mean(np.square(filtered[10:]), 0))
    # Positions and angles: most of the noise gone; velocities (the unstable modes'): some.
    assert np.all(filtered_rms[:3] < 0.4 * raw_rms[:3]), (raw_rms, filtered_rms)
    assert np.all(filtered_rms < 0.9 * raw_rms), (raw_rms, filtered_rms)
    ctrl.set_facts(RobotFacts(sensor_noise=0.0))  # off again
    assert ctrl._sensor_var is None
