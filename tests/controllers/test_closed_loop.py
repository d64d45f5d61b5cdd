"""The closed loop's linearisation held over a few steps (``ResidualConfig.relinearize``)."""

from __future__ import annotations

import itertools

import pytest

from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.envs import make_env


def _counting(ctrl):
    """Count the controller's fresh linearisations (the real method, called through)."""
    calls = []
    linearize = ctrl.loop.linearize

    def counted(*args, **kwargs):
        calls.append(ctrl.state.steps)
        return linearize(*args, **kwargs)

    ctrl.loop.linearize = counted
    return calls


def _run(ctrl, steps, seed=0, scenario=None):
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    total = 0.0
    for _ in range(steps):
        obs, r, terminated, truncated, _ = env.step(ctrl.compute(obs))
        total += r
        assert not (terminated or truncated)
    return total


@pytest.mark.parametrize("every", [1, 3])
def test_the_linearisation_is_made_every_relinearize_steps_on_a_steady_robot(every):
    ctrl = ResidualController.from_artifact(
        "dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(relinearize=every)
    )
    calls = _counting(ctrl)
    total = _run(ctrl, 30)
    # Held for ``every`` steps at most; on the nominal robot the gears-only model's estimate (a
    # motor read as 0.89 from the integrators' difference) moves once, at its first trust.
    assert calls[0] == 0 and all(0 < b - a <= every for a, b in itertools.pairwise(calls))
    assert len(calls) == 30 if every == 1 else len(calls) <= 30 // every + 2
    assert total > 0.99 * 30 * 9.35
    assert ctrl.diagnostics.status == "solved"


def test_a_move_of_the_parameters_in_use_makes_a_new_linearisation():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(relinearize=10))
    calls = _counting(ctrl)
    _run(ctrl, 40, seed=1, scenario="idp-weak-actuator")
    # The weak motor is identified and trusted within the first steps, and its estimate moves
    # by more than 1% several times as it settles: each move linearises anew.
    assert calls[0] == 0 and len(calls) < 40
    assert any(b - a < 10 for a, b in itertools.pairwise(calls))  # before the ten steps ran out
    assert abs(ctrl.gain[0] - 1.0) > 0.1
    before = len(calls)
    _run(ctrl, 3, seed=2, scenario="idp-weak-actuator")
    assert calls[before] == 0  # an episode starts from a new linearisation
