"""dimctrl: sim-to-real fine-tuning of robot controllers with deep incremental models.

The parts most users need are importable from the top level::

    import dimctrl
    env = dimctrl.make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=0)
    policy = dimctrl.load_policy("runs/hopper/policy")
    obs, _ = env.reset(seed=0)
    action = policy.act(obs)
"""

__version__ = "0.1.0"

from dimctrl.artifacts import Policy, load_policy
from dimctrl.config import SACConfig, TrainConfig
from dimctrl.envs import list_envs, make_env, mujoco_handles
from dimctrl.errors import ArtifactError, DimctrlError, ObservationError, ScenarioError, UnknownNameError
from dimctrl.scenarios import Scenario, get_scenario, list_scenarios, load_scenario

__all__ = [
    "ArtifactError",
    "DimctrlError",
    "ObservationError",
    "Policy",
    "SACConfig",
    "Scenario",
    "ScenarioError",
    "TrainConfig",
    "UnknownNameError",
    "__version__",
    "get_scenario",
    "list_envs",
    "list_scenarios",
    "load_policy",
    "load_scenario",
    "make_env",
    "mujoco_handles",
]
