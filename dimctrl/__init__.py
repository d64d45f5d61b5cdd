"""dimctrl: sim-to-real fine-tuning of robot controllers with deep incremental models.

The parts most users need are importable from the top level::

    import dimctrl
    env = dimctrl.make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=0)
    policy = dimctrl.load_policy("runs/hopper/policy")
    obs, _ = env.reset(seed=0)
    action = policy.act(obs)

and, for run-time fine-tuning (loaded on first use: python-control and OSQP take a while
to import)::

    ctrl = dimctrl.ResidualController.from_artifact("runs/ip-dim-sac", mode="mpc")
    ctrl.reset(obs)
    action = ctrl.compute(obs)
"""

from typing import TYPE_CHECKING, Any

from dimctrl.artifacts import Policy, load_policy
from dimctrl.config import SACConfig, TrainConfig
from dimctrl.envs import list_envs, make_env, mujoco_handles
from dimctrl.errors import ArtifactError, DimctrlError, ObservationError, ScenarioError, UnknownNameError
from dimctrl.logs import route_mujoco_warnings
from dimctrl.scenarios import Scenario, get_scenario, list_scenarios, load_scenario
from dimctrl.version import __version__

route_mujoco_warnings()

if TYPE_CHECKING:
    from dimctrl.baselines.one_step import OneStepConfig, OneStepController
    from dimctrl.controllers.horizon import ResidualConfig, ResidualController
    from dimctrl.policies import as_policy, load_sb3
    from dimctrl.robot import Robot

_LAZY = {
    "ResidualController": "dimctrl.controllers.horizon",
    "ResidualConfig": "dimctrl.controllers.horizon",
    "OneStepController": "dimctrl.baselines.one_step",
    "OneStepConfig": "dimctrl.baselines.one_step",
    "Robot": "dimctrl.robot",
    "as_policy": "dimctrl.policies",
    "load_sb3": "dimctrl.policies",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dimctrl' has no attribute {name!r}")


__all__ = [
    "ArtifactError",
    "DimctrlError",
    "ObservationError",
    "OneStepConfig",
    "OneStepController",
    "Policy",
    "ResidualConfig",
    "ResidualController",
    "Robot",
    "SACConfig",
    "Scenario",
    "ScenarioError",
    "TrainConfig",
    "UnknownNameError",
    "__version__",
    "as_policy",
    "get_scenario",
    "list_envs",
    "list_scenarios",
    "load_policy",
    "load_sb3",
    "load_scenario",
    "make_env",
    "mujoco_handles",
]
