"""The default controller on every Gymnasium MuJoCo task and on dm_control suite tasks.

Each task's motors are weakened to 60% on the running environment; the controller (simulator
twin, physical identification, MPC) is built around a small random policy and runs 30 closed
loop steps with the robot's measured state. The ceiling's predictor (the true model) must
predict the robot's steps better than the nominal model does.
"""

from __future__ import annotations

import numpy as np
import pytest

import dimctrl
from dimctrl import ResidualConfig, ResidualController
from dimctrl.robot import BatchSimulator, Robot

GYMNASIUM = [
    "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "HumanoidStandup-v5", "InvertedDoublePendulum-v5",
    "InvertedPendulum-v5", "Pusher-v5", "Reacher-v5", "Swimmer-v5", "Walker2d-v5",
]  # fmt: skip
DM_CONTROL = [
    "dmc:acrobot-swingup", "dmc:cartpole-swingup", "dmc:cheetah-run", "dmc:finger-spin", "dmc:hopper-stand",
    "dmc:pendulum-swingup", "dmc:walker-walk",
]  # fmt: skip
STEPS = 30


def _policy(env):
    """A small random linear policy squashed into the action range."""
    low, high = env.action_space.low.astype(float), env.action_space.high.astype(float)
    W = np.random.default_rng(0).normal(0, 0.1, (low.size, env.observation_space.shape[0]))
    return lambda o: low + (np.tanh(W @ o) + 1.0) * 0.5 * (high - low)


def test_every_gymnasium_mujoco_task_is_listed():
    import gymnasium as gym

    v5 = {k for k, spec in gym.registry.items() if k.endswith("-v5") and "mujoco" in str(spec.entry_point)}
    assert v5 == set(GYMNASIUM)


@pytest.mark.parametrize("env_id", GYMNASIUM + DM_CONTROL)
def test_the_default_controller_runs_on_a_weakened_robot_and_the_ceiling_predicts_it(env_id):
    env = dimctrl.make_env(env_id, seed=0)
    model, data = dimctrl.mujoco_handles(env)
    model.actuator_gear[:, 0] *= 0.6  # the real robot: weaker motors than the nominal model's
    policy = _policy(env)
    solves = ResidualConfig(time_limit=3600.0, max_iter=200)  # bounded by iterations, not by the clock
    ctrl = ResidualController.from_env(env, policy, solves)
    assert ctrl.robot.model.actuator_gear[0, 0] == pytest.approx(model.actuator_gear[0, 0] / 0.6)  # nominal
    robot = ctrl.robot
    nominal, ceiling = BatchSimulator(robot), BatchSimulator(robot, model=model)
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs, state=data)
    errors = {"nominal": [], "ceiling": []}
    for t in range(STEPS):
        x = robot.state_of_data(data)
        action = ctrl.compute(obs, state=data)
        assert np.all(np.isfinite(action)), f"step {t}"
        assert np.all(action >= low - 1e-9) and np.all(action <= high + 1e-9), f"step {t}: {action}"
        obs, _, terminated, truncated, _ = env.step(action)
        x_next = robot.state_of_data(data)
        errors["nominal"].append(np.linalg.norm(nominal.step_one(x, action) - x_next))
        errors["ceiling"].append(np.linalg.norm(ceiling.step_one(x, action) - x_next))
        if terminated or truncated:
            obs, _ = env.reset(seed=t + 1)
            ctrl.reset(obs, state=data)
    assert np.mean(errors["ceiling"]) < 0.5 * np.mean(errors["nominal"]), errors
    env.close()


def test_the_ceiling_controller_predicts_with_the_true_model():
    env = dimctrl.make_env("HalfCheetah-v5", seed=0)
    model, data = dimctrl.mujoco_handles(env)
    model.actuator_gear[:, 0] *= 0.5
    ctrl = ResidualController.from_env(env, _policy(env), true_model=model)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs, state=data)
    x = ctrl.robot.state_of_data(data)
    a = ctrl.compute(obs, state=data)
    env.step(a)
    np.testing.assert_allclose(ctrl.predictor.step_one(x, a), ctrl.robot.state_of_data(data), atol=1e-8)
    assert ctrl.model.identifier.p == 0  # nothing to identify
    model.actuator_gear[:, 0] *= 2.0  # another episode's robot
    ctrl.set_true_model(model)
    assert ctrl.predictor.model.actuator_gear[0, 0] == pytest.approx(model.actuator_gear[0, 0])


def test_a_robot_without_a_layout_asks_for_its_state():
    env = dimctrl.make_env("Walker2d-v5", seed=0)
    ctrl = ResidualController.from_env(env, _policy(env))
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    with pytest.raises(dimctrl.DimctrlError, match=r"compute\(obs, state=\.\.\.\)"):
        ctrl.compute(obs)
    with pytest.raises(dimctrl.DimctrlError, match="length 18"):
        ctrl.compute(obs, state=np.zeros(5))
    with pytest.raises(dimctrl.DimctrlError, match="NaN"):
        ctrl.compute(obs, state=np.full(18, np.nan))
    assert np.all(np.isfinite(ctrl.compute(obs, state=dimctrl.mujoco_handles(env))))


def test_the_four_layouts_agree_with_the_environments_own_observation_code():
    for env_id in ("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Reacher-v5"):
        robot = Robot.from_env_id(env_id)
        assert robot.layout is not None, env_id
        fast, own = BatchSimulator(robot), BatchSimulator(robot)
        own._layout = None  # the environment's observation code
        x = robot.reference_state() + 0.05 * np.cos(np.arange(robot.state_dim))
        np.testing.assert_allclose(fast.obs_of(x), own.obs_of(x), atol=1e-6, err_msg=env_id)


def test_a_gymnasium_env_made_with_other_options_uses_its_own_observation_code():
    import gymnasium as gym

    env = gym.make("Hopper-v5", exclude_current_positions_from_observation=False)
    robot = Robot.from_env(env)
    assert robot.layout is None and robot.obs_dim == 12
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(BatchSimulator(robot).obs_of(robot.as_state(env))[0], obs, atol=1e-12)


def test_a_stable_baselines3_sac_policy_is_copied_to_numpy_with_the_same_actions():
    sb3 = pytest.importorskip("stable_baselines3")
    env = dimctrl.make_env("InvertedDoublePendulum-v5", seed=0)
    model = sb3.SAC("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [32, 32]}, device="cpu")
    from dimctrl.policies import as_policy

    policy = as_policy(model, Robot.from_env(env))
    obs = np.random.default_rng(0).normal(0, 1, (5, 9))
    np.testing.assert_allclose(policy(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)


def test_a_policy_of_the_wrong_size_is_refused():
    env = dimctrl.make_env("Swimmer-v5", seed=0)
    with pytest.raises(dimctrl.DimctrlError, match="actuators"):
        ResidualController.from_env(env, lambda o: np.zeros(3))
    with pytest.raises(dimctrl.DimctrlError, match="a policy is a callable"):
        ResidualController.from_env(env, 42)
