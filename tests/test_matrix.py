"""The evaluation matrix for any robot and policy (short episodes of a dm_control task)."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl import matrix


def test_the_matrix_runs_every_setting_from_the_same_starts_and_reads_as_a_table():
    def policy(obs):
        return np.tanh(np.array([0.5 * obs[1] - 0.2 * obs[3]]))

    result = matrix.run("dmc:cartpole-swingup", policy, ["cartpole-swingup-strong-motor"], episodes=2, max_steps=15)
    cells = result["cells"]["cartpole-swingup-strong-motor"]
    assert list(cells) == list(matrix.SETTINGS)
    for cell in cells.values():
        assert len(cell["returns"]) == 2 and np.all(np.isfinite(cell["returns"]))
    assert cells["oracle"]["returns"] != cells["pretrained"]["returns"]  # the residual acted
    text = matrix.markdown(result, "cartpole")
    assert "| cartpole-swingup-strong-motor |" in text and "oracle" in text


def test_an_unknown_setting_is_refused():
    from dimctrl.errors import UnknownNameError
    from dimctrl.robot import Robot

    with pytest.raises(UnknownNameError, match="pretrained, gain"):
        matrix.build("pid", Robot.from_env_id("dmc:cartpole-swingup"), lambda o: np.zeros(1), None, None)
