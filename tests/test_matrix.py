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


def test_bad_settings_and_counts_are_refused_before_any_episode():
    from dimctrl.errors import DimctrlError, UnknownNameError

    with pytest.raises(UnknownNameError, match="'pid'"):
        matrix.run("dmc:cartpole-swingup", lambda o: np.zeros(1), ["cartpole-swingup-strong-motor"], ("mpc", "pid"))
    with pytest.raises(DimctrlError, match="episodes"):
        matrix.run("dmc:cartpole-swingup", lambda o: np.zeros(1), ["cartpole-swingup-strong-motor"], episodes=0)


# -- the command line: any policy by name ------------------------------------------------------------

_OWN_POLICY = """
import numpy as np

def act(obs):
    return np.array([np.clip(2.0 * obs[1] + 0.5 * obs[3], -3.0, 3.0)])
"""


def test_the_matrix_command_runs_a_users_own_function_on_a_robot(tmp_path, monkeypatch, capsys):
    import json

    from dimctrl.cli import main

    (tmp_path / "my_controller.py").write_text(_OWN_POLICY)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "m.json"
    args = ["matrix", "--policy", "my_controller:act", "--env", "InvertedPendulum-v5", "--scenarios",
            "ip-weak-actuator", "--settings", "pretrained,gain", "--episodes", "2", "--max-steps", "20", "--json",
            str(out)]  # fmt: skip
    assert main(args) == 0
    result = json.loads(out.read_text())
    assert result["policy"] == "my_controller:act" and result["env_id"] == "InvertedPendulum-v5"
    assert len(result["cells"]["ip-weak-actuator"]["gain"]["returns"]) == 2
    assert "| ip-weak-actuator |" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("spec", "env", "message"),
    [
        ("no-such-policy", None, "not a dimctrl artifact, a Stable-Baselines3 .zip or module:function"),
        ("sb3-sac-HalfCheetah-v5", None, "give --env"),
        ("not_a_module_here:act", "InvertedPendulum-v5", "module 'not_a_module_here' does not import"),
        ("numpy:no_such_thing", "InvertedPendulum-v5", "numpy has no attribute 'no_such_thing'"),
        ("dim-sac-Hopper-v5", "InvertedPendulum-v5", "trained for Hopper-v5"),
    ],
)
def test_a_policy_that_cannot_be_had_is_refused_naming_why(spec, env, message):
    from dimctrl.errors import DimctrlError
    from dimctrl.policies import load_any

    with pytest.raises(DimctrlError, match=message):
        load_any(spec, env)
