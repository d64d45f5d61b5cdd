"""The nominal closed loop's measurements: whether an over-strong first push sends it away."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.controllers.horizon import ResidualController
from dimctrl.controllers.tracking import push_departs

ARM = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <body name="upper" pos="0 0 1">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="shoulder" gear="12" ctrlrange="-1 1" ctrllimited="true"/></actuator>
</mujoco>
"""


@pytest.mark.parametrize("env_id, departs", [("InvertedDoublePendulum-v5", True), ("Reacher-v5", False)])
def test_a_doubled_first_push_sends_the_balancing_loop_away_and_not_the_reaching_one(env_id, departs):
    ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}")
    model = ctrl.model  # the tracking weights
    assert push_departs(model.nominal, ctrl.loop.policy, model.weight, seed=0) is departs
    # and the controller's first action follows: cautious (1.5) where the push departs
    assert ctrl.loop.first_gain == (1.5 if departs else 1.0)


def test_a_robot_without_an_environment_is_tested_from_its_reference_state(tmp_path):
    from dimctrl import Robot

    path = tmp_path / "arm.xml"
    path.write_text(ARM)
    robot = Robot.from_mjcf(path, lambda model, data: np.concatenate([data.qpos - 0.5, data.qvel]), frame_skip=4)
    assert robot.make_env is None

    def pd(obs):  # a posture held by a PD law: a push is absorbed
        return np.clip(-2.0 * obs[:1] - 0.2 * obs[1:], -1.0, 1.0)

    ctrl = ResidualController(robot, pd)
    ctrl.reset(np.zeros(2), state=robot.reference_state())
    model = ctrl.model
    assert not push_departs(model.nominal, ctrl.loop.policy, model.weight, seed=0)
    assert ctrl.loop.first_gain == 1.0
