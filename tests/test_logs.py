"""MuJoCo's warnings go to the library's log, not to a MUJOCO_LOG.TXT in the working folder."""

from __future__ import annotations

import subprocess
import sys

UNSTABLE = """
import mujoco, numpy as np
import dimctrl
model = mujoco.MjModel.from_xml_string(
    "<mujoco><worldbody><body><joint name='j' type='hinge'/><geom size='0.1'/></body></worldbody>"
    "<actuator><motor joint='j'/></actuator></mujoco>")
data = mujoco.MjData(model)
data.ctrl[:] = np.inf
mujoco.mj_step(model, data)
"""


def test_an_unstable_simulation_warns_through_logging_and_writes_no_log_file(tmp_path):
    r = subprocess.run([sys.executable, "-c", UNSTABLE], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "MuJoCo: Nan, Inf or huge value in CTRL" in r.stderr and "unstable" in r.stderr
    assert "WARNING: Nan" not in r.stdout  # MuJoCo's own printing is replaced
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
