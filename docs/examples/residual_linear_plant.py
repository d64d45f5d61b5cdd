"""The residual controller on the known linear test bed: identified gains and closed-loop match.

    python docs/examples/residual_linear_plant.py

For each real input gain (and a drift case) the controller runs 300 steps from the start
state; then the real robot with the controller and the nominal robot with the pretrained
policy alone are run side by side for 200 steps from the same state. Printed: the identified
gains, the largest tracking deviation between the two as a percentage of the trajectory's
amplitude, and the same for the pretrained policy alone on the real robot.
"""

from __future__ import annotations

import numpy as np

from dimctrl.baselines.identification import IdentificationConfig
from dimctrl.baselines.one_step import OneStepConfig
from dimctrl.baselines.testbed import controller, make_plant, nominal, run

PRETRAINED_ONLY = OneStepConfig(mode="none", identification=IdentificationConfig(mode="off"))
SETTINGS = {
    # The drift here is within the inputs' reach, so the linearized error model is asked to
    # cancel it (cancel_drift; off by default, see OneStepConfig).
    "lqr": OneStepConfig(mode="lqr", cancel_drift=True),
    "mpc": OneStepConfig(mode="mpc", cancel_drift=True),
    "lqr paper": OneStepConfig(mode="lqr", error_model="paper"),
    "gain only": OneStepConfig(mode="none"),
}


def deviation(plant, config, settle=300, steps=200):
    ctrl = controller(plant, config)
    states, _ = run(plant, ctrl, settle)
    real, _ = run(plant, ctrl, steps, s=states[-1])
    ideal = nominal(plant, states[-1], steps)
    gain = ctrl.diagnostics.gain if ctrl.diagnostics is not None else None
    return 100 * np.abs(real[:, :4] - ideal[:, :4]).max() / np.abs(ideal[:, :4]).max(), gain


def main() -> None:
    cases = {"gain 0.5x": ((0.5, 0.5), 0.0), "gain 2x": ((2.0, 2.0), 0.0), "gains 0.5x, 2x": ((0.5, 2.0), 0.0),
             "gain 0.5x + drift": ((0.5, 0.5), 0.01)}  # fmt: skip
    for case, (gain, drift) in cases.items():
        plant = make_plant(gain, drift=drift)
        alone, _ = deviation(plant, PRETRAINED_ONLY)
        print(f"{case}: pretrained policy alone deviates {alone:.2f}% from the nominal closed loop")
        for name, config in SETTINGS.items():
            dev, identified = deviation(plant, config)
            print(f"  {name:10s} identified gain {np.round(identified, 4)}  deviation {dev:.2f}%")


if __name__ == "__main__":
    main()
