"""Environments: Gymnasium MuJoCo tasks and dm_control suite tasks behind one factory."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import mujoco

from dimctrl.envs.wrappers import ScenarioWrapper
from dimctrl.errors import DimctrlError, ScenarioError, UnknownNameError
from dimctrl.scenarios import Scenario, get_scenario

GYMNASIUM_TASKS = (
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Hopper-v5",
    "Reacher-v5",
    "HalfCheetah-v5",
    "Walker2d-v5",
    "Swimmer-v5",
    "Ant-v5",
    "Humanoid-v5",
    "Pusher-v5",
)
"""Gymnasium MuJoCo tasks known to work (any MuJoCo-based Gymnasium id is accepted)."""

__all__ = ["GYMNASIUM_TASKS", "ScenarioWrapper", "list_envs", "make_env", "mujoco_handles"]


def list_envs() -> list[str]:
    """Gymnasium MuJoCo tasks and every dm_control suite task id."""
    from dimctrl.envs.dmc import suite_tasks

    return [*GYMNASIUM_TASKS, *suite_tasks()]


def make_env(
    env_id: str,
    scenario: str | os.PathLike[str] | Scenario | None = None,
    seed: int | None = None,
    **kwargs: Any,
) -> gym.Env[Any, Any]:
    """Create a MuJoCo environment, optionally perturbed by a scenario.

    Parameters
    ----------
    env_id : str
        A Gymnasium MuJoCo id such as ``"Hopper-v5"``, or ``"dmc:DOMAIN-TASK"`` for the
        dm_control suite (e.g. ``"dmc:cartpole-balance"``).
    scenario : str, path or Scenario, optional
        A scenario name from ``dimctrl scenarios list``, a TOML path, or a loaded
        :class:`~dimctrl.scenarios.Scenario`.
    seed : int, optional
        If given, the environment is reset once with this seed and its action and
        observation spaces are seeded, so the first episode and later ones are
        reproducible.
    **kwargs
        Passed to ``gymnasium.make`` (Gymnasium tasks only).

    Returns
    -------
    gymnasium.Env
        ``env.unwrapped.model`` / ``env.unwrapped.data`` are the compiled MuJoCo model
        and data (see :func:`mujoco_handles`).

    Raises
    ------
    UnknownNameError
        For an unknown environment or scenario name.
    ScenarioError
        If the scenario is malformed, is written for another environment, or names a
        MuJoCo element the model lacks.
    """
    env: gym.Env[Any, Any]
    if env_id.startswith("dmc:"):
        from dimctrl.envs.dmc import DMCEnv

        if kwargs:
            raise TypeError(f"dm_control tasks take no extra arguments, got {sorted(kwargs)}")
        env = DMCEnv(env_id, seed=seed)
    else:
        try:
            env = gym.make(env_id, **kwargs)
        except gym.error.Error as exc:
            raise UnknownNameError(
                f"unknown environment {env_id!r} ({exc}); known MuJoCo tasks: {', '.join(GYMNASIUM_TASKS)}, "
                "or dmc:DOMAIN-TASK (see `dimctrl envs`)"
            ) from exc
        if not isinstance(getattr(env.unwrapped, "model", None), mujoco.MjModel):
            env.close()
            raise DimctrlError(f"environment {env_id!r} is not a MuJoCo environment; dimctrl needs a MuJoCo model")
    if scenario is not None:
        spec = get_scenario(scenario)
        if spec.env is not None and spec.env != env_id:
            raise ScenarioError(f"scenario {spec.name!r} is written for {spec.env}, not for {env_id}")
        env = ScenarioWrapper(env, spec, env_id=env_id, seed=seed)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        env.observation_space.seed(seed)
    return env


def mujoco_handles(env: gym.Env[Any, Any]) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The compiled MuJoCo ``(model, data)`` behind any environment from :func:`make_env`."""
    inner = env.unwrapped
    model, data = getattr(inner, "model", None), getattr(inner, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise DimctrlError(f"{type(inner).__name__} exposes no MuJoCo model/data")
    return model, data
