import gymnasium as gym
import mujoco
import numpy as np
import pytest

from dimctrl.envs import list_envs, make_env, mujoco_handles
from dimctrl.envs.dmc import DMCEnv
from dimctrl.errors import DimctrlError, UnknownNameError

GYM_TASKS = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Reacher-v5"]
DMC_TASKS = ["dmc:cartpole-balance", "dmc:pendulum-swingup", "dmc:walker-walk"]


@pytest.mark.parametrize("env_id", GYM_TASKS + DMC_TASKS)
def test_env_follows_the_gymnasium_api_and_exposes_mujoco(env_id):
    env = make_env(env_id, seed=0)
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == obs.shape and isinstance(info, dict)
    assert np.all(np.isfinite(obs))
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.shape == env.observation_space.shape and np.isfinite(reward)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
    model, data = mujoco_handles(env)
    assert (
        isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData) and model.nu == env.action_space.shape[0]
    )


@pytest.mark.parametrize("env_id", ["Hopper-v5", "dmc:cartpole-balance"])
def test_same_seed_same_trajectory(env_id):
    def rollout():
        env = make_env(env_id, seed=7)
        obs, _ = env.reset(seed=7)
        out = [obs]
        for _ in range(20):
            out.append(env.step(env.action_space.sample())[0])
        return np.array(out)

    np.testing.assert_array_equal(rollout(), rollout())


def test_dmc_episode_is_truncated_by_its_time_limit():
    env = DMCEnv("dmc:cartpole-balance", seed=0)
    env.reset()
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        *_, terminated, truncated, _ = env.step(np.zeros(1))
        steps += 1
    assert truncated and not terminated and steps == 1000


def test_dmc_model_edits_reach_the_physics():
    env = DMCEnv("dmc:cartpole-balance", seed=0)
    env.model.body_mass[2] = 7.0
    assert env._env.physics.model.body_mass[2] == 7.0


def test_unknown_names_are_refused_with_choices():
    with pytest.raises(UnknownNameError, match="unknown environment 'Hoper-v5'"):
        make_env("Hoper-v5")
    with pytest.raises(UnknownNameError, match=r"unknown dm_control task 'dmc:cartpole-dance'.*dmc:cartpole-balance"):
        make_env("dmc:cartpole-dance")


def test_non_mujoco_env_is_refused():
    with pytest.raises(DimctrlError, match="not a MuJoCo environment"):
        make_env("CartPole-v1")


def test_listing_includes_both_families():
    envs = list_envs()
    assert "Hopper-v5" in envs and "dmc:cartpole-balance" in envs


def test_gym_make_kwargs_pass_through():
    env = make_env("Reacher-v5", max_episode_steps=7)
    env.reset(seed=0)
    done, n = False, 0
    while not done:
        *_, term, trunc, _ = env.step(env.action_space.sample())
        done, n = term or trunc, n + 1
    assert n == 7 and isinstance(env, gym.Env)


def _shipped_scenarios():
    from dimctrl.scenarios import list_scenarios

    return [s.name for s in list_scenarios() if s.env]


@pytest.mark.parametrize("name", _shipped_scenarios())
def test_gymnasium_env_checker_passes_on_every_shipped_scenario(name):
    import warnings

    from gymnasium.utils.env_checker import check_env

    from dimctrl.scenarios import get_scenario

    env = make_env(get_scenario(name).env, scenario=name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on observation bounds of MuJoCo tasks
        check_env(env, skip_render_check=True)
    env.close()


def test_gymnasium_env_checker_passes_on_the_dm_control_adapter():
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = make_env("dmc:cartpole-balance")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)


def test_editing_a_steps_info_does_not_change_the_perturbation():
    env = make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=0)
    env.reset(seed=0)
    _, _, _, _, first = env.step(env.action_space.sample())
    first["scenario"]["actuator_gear[*]"] = 5.0
    _, _, _, _, second = env.step(env.action_space.sample())
    assert second["scenario"]["actuator_gear[*]"] == 0.6 and first["scenario"] is not second["scenario"]
    model, _ = mujoco_handles(env)
    assert model.actuator_gear[0, 0] == pytest.approx(0.6 * 200)
