"""The MFAC baseline on the linear test bed."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.baselines.identification import IdentificationConfig
from dimctrl.baselines.mfac import MFACConfig, MFACController
from dimctrl.baselines.one_step import OneStepConfig
from dimctrl.baselines.testbed import BOUND, START, controller, make_plant, nominal, policy, run
from dimctrl.baselines.twin import LinearTwin
from dimctrl.errors import ControllerError, ObservationError


def mfac(plant):
    return MFACController(policy, LinearTwin(plant.A, plant.B), -BOUND * np.ones(2), BOUND * np.ones(2))


def closed_loop(plant, ctrl, steps=600):
    s = START.copy()
    ctrl.reset(s)
    states, actions = [], []
    for _ in range(steps):
        a = ctrl.compute(s)
        s = plant.step(s, a)
        states.append(s)
        actions.append(a)
    return np.array(states), np.array(actions)


def test_nominal_robot_gets_the_pretrained_action():
    plant = make_plant()
    states, actions = closed_loop(plant, mfac(plant), 100)
    for s, a in zip([START, *states[:-1]], actions, strict=True):
        np.testing.assert_allclose(a, policy(s), atol=1e-9)


@pytest.mark.parametrize("gain", [(0.5, 0.5), (2.0, 2.0)])
def test_mfac_helps_but_less_than_the_identified_residual(gain):
    plant = make_plant(gain, drift=0.01)
    ideal = nominal(plant, START, 600)

    def deviation(states):
        return np.abs(states[-200:, :4] - ideal[-200:, :4]).mean()

    alone = controller(plant, OneStepConfig(mode="none", identification=IdentificationConfig(mode="off")))
    pretrained = deviation(run(plant, alone, 600)[0])
    anchor = deviation(closed_loop(plant, mfac(plant))[0])
    ours = deviation(run(plant, controller(plant, OneStepConfig(mode="lqr", cancel_drift=True)), 600)[0])
    assert anchor < pretrained / 2 and ours < anchor


def test_outputs_stay_finite_and_bounded_on_a_wrong_signed_robot():
    plant = make_plant((-1.0, -1.0), spring=6.0, damping=4.0)
    states, actions = closed_loop(plant, mfac(plant), 400)
    assert np.all(np.isfinite(states)) and np.all(np.abs(actions) <= BOUND)


def test_bad_input_is_refused():
    plant = make_plant()
    ctrl = mfac(plant)
    with pytest.raises(ControllerError, match="reset"):
        ctrl.compute(START)
    ctrl.reset(START)
    with pytest.raises(ObservationError, match="non-finite"):
        ctrl.compute(np.full(6, np.nan))
    with pytest.raises(ValueError, match="MFAC needs"):
        MFACConfig(step=3.0)
