"""Your own robot: a hand-written MJCF arm, its own observation function and a PD policy.

    python docs/examples/own_mjcf_robot.py

A two-link arm holds a posture against gravity with a PD law tuned on the nominal model. The
"real" arm's motors have half their strength, so it sags. The ResidualController is built
from the MJCF file and the observation function alone (no environment, no dimctrl artifact);
the robot gives its measured state (its ``MjData``: the encoders) with each observation.
Printed: the RMS angle error to the posture (what the task is for) over 5 starts, for the
policy alone, the MPC residual, and its ceiling predicting with the true arm's model, then
what the identification found.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import mujoco
import numpy as np

from dimctrl import ResidualConfig, ResidualController, Robot

ARM = """
<mujoco model="two-link arm">
  <option timestep="0.005"/>
  <worldbody>
    <body name="upper" pos="0 0 1">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.025" mass="0.5"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="12" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="elbow" gear="6" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
FRAME_SKIP, STEPS = 4, 150
TARGET = np.array([-0.6, 0.9])  # shoulder and elbow angles (rad) to hold


def observe(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The policy's observation: the angles' error to the posture, and the velocities."""
    return np.concatenate([data.qpos - TARGET, data.qvel])


def policy(obs: np.ndarray) -> np.ndarray:
    """A PD law tuned on the nominal arm (no gravity model: it leans on its gains)."""
    return np.clip(-np.array([2.0, 1.5]) * obs[:2] - np.array([0.2, 0.1]) * obs[2:], -1.0, 1.0)


def episode(model: mujoco.MjModel, act, start: np.ndarray) -> float:
    """RMS angle error to the posture over one episode from ``start`` (qpos)."""
    data = mujoco.MjData(model)
    data.qpos[:] = start
    mujoco.mj_forward(model, data)
    errors = []
    for _ in range(STEPS):
        data.ctrl[:] = act(observe(model, data), data)
        mujoco.mj_step(model, data, FRAME_SKIP)
        errors.append(np.sum((data.qpos - TARGET) ** 2))
    return float(np.sqrt(np.mean(errors)))


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "arm.xml"
        path.write_text(ARM)
        robot = Robot.from_mjcf(path, observe, frame_skip=FRAME_SKIP)
        real = mujoco.MjModel.from_xml_path(str(path))
    real.actuator_gear[:, 0] *= 0.5  # the real arm: motors at half strength
    starts = np.random.default_rng(0).uniform(-0.3, 0.3, (5, 2)) + TARGET
    print(robot)
    print(f"{'setting':>16}  RMS angle error (rad), 5 starts")
    print(f"{'nominal arm':>16}  {np.mean([episode(robot.model, lambda o, d: policy(o), s) for s in starts]):.4f}")
    print(f"{'policy alone':>16}  {np.mean([episode(real, lambda o, d: policy(o), s) for s in starts]):.4f}")
    ctrl_id = ResidualController(robot, policy, ResidualConfig(mode="mpc"))
    for name, ctrl in (
        ("MPC residual", ctrl_id),
        ("ceiling", ResidualController(robot, policy, ResidualConfig(mode="mpc"), true_model=real)),
    ):
        errors = []
        for s in starts:  # the identification carries over from one start to the next
            data = mujoco.MjData(real)
            data.qpos[:] = s
            ctrl.reset(observe(real, data), state=data)
            errors.append(episode(real, lambda o, d, c=ctrl: c.compute(o, state=d), s))
        print(f"{name:>16}  {np.mean(errors):.4f}")
    scales = dict(
        zip([p.name for p in ctrl_id.model.identifier.parameters], ctrl_id.model.identifier.used_scales, strict=True)
    )
    print("identified scales:", {k: round(float(v), 2) for k, v in scales.items()})
    # An arm that mostly holds still shows the motors' strength relative to the weight they hold,
    # not each (one mass scale per body here: MuJoCo's geoms of the two links could touch).
    shoulder = scales["actuator_gear[#0]"] / np.mean([scales["body_mass[upper]"], scales["body_mass[fore]"]])
    elbow = scales["actuator_gear[#1]"] / scales["body_mass[fore]"]
    print(f"motor strength / weight held: shoulder {shoulder:.2f}, elbow {elbow:.2f} (true 0.50)")


if __name__ == "__main__":
    main()
