"""A known linear robot with a pretrained linear policy: the residual controller's test bed.

Two carts (position, velocity) track a reference oscillator (cos, sin), state
``(p1, v1, p2, v2, cos, sin)``, two inputs. The "pretrained policy" is a PD tracking law
designed for the model's input matrix ``B``; the "real" robot may have ``B_real = B diag(gain)``
and a constant drift. Used by the tests and by ``docs/examples/residual_linear_plant.py``
to check that the controller identifies the gain and restores the nominal closed loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dimctrl.baselines.one_step import OneStepConfig, OneStepController
from dimctrl.baselines.twin import LinearTwin

DT, OMEGA = 0.05, 0.8
GAINS = np.array([[4.0, 3.0, 0.0, 0.0], [0.0, 0.0, 4.0, 3.0]])
BOUND = 20.0


@dataclass
class Plant:
    """The nominal model and the real robot of the test bed."""

    A: np.ndarray
    B: np.ndarray
    """The model's input matrix."""
    B_real: np.ndarray
    """The real robot's input matrix."""
    drift: np.ndarray

    def step(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.A @ s + self.B_real @ a + self.drift

    def nominal_step(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.A @ s + self.B @ a


def make_plant(
    gain: tuple[float, float] = (1.0, 1.0), drift: float = 0.0, spring: float = 0.0, damping: float = 0.1
) -> Plant:
    """The test bed with real input gains ``gain``, velocity drift ``drift`` (+ on cart 1,
    - on cart 2), and the carts' spring and damping constants."""
    A, B = np.eye(6), np.zeros((6, 2))
    for i in range(2):
        p, v = 2 * i, 2 * i + 1
        A[p, v] = DT
        A[v, p] = -spring * DT
        A[v, v] = 1.0 - damping * DT
        B[v, i] = DT
    c, s = np.cos(OMEGA * DT), np.sin(OMEGA * DT)
    A[4:, 4:] = [[c, -s], [s, c]]
    return Plant(A, B, B * np.asarray(gain)[None, :], np.array([0.0, drift, 0.0, -drift, 0.0, 0.0]))


def policy(s: np.ndarray) -> np.ndarray:
    """The pretrained policy: PD tracking of the oscillator (cart 1 tracks cos, cart 2 sin)."""
    return -GAINS @ (s[:4] - np.array([s[4], 0.0, s[5], 0.0]))


START = np.array([0.5, 0.0, -0.5, 0.0, 1.0, 0.0])


def controller(
    plant: Plant, config: OneStepConfig, pol: Callable[[np.ndarray], np.ndarray] = policy
) -> OneStepController:
    """A residual controller for the test bed, with the nominal model as its twin."""
    return OneStepController(pol, LinearTwin(plant.A, plant.B), -BOUND * np.ones(2), BOUND * np.ones(2), config)


def run(
    plant: Plant, ctrl: OneStepController, steps: int, s: np.ndarray | None = None
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Closed loop from ``s`` (default START, with reset); returns the states and actions."""
    if s is None:
        s = START.copy()
        ctrl.reset(s)
    states, actions = [], []
    for _ in range(steps):
        a = ctrl.compute(s)
        actions.append(a)
        s = plant.step(s, a)
        states.append(s)
    return np.array(states), actions


def nominal(plant: Plant, s: np.ndarray, steps: int) -> np.ndarray:
    """The nominal robot under the pretrained policy alone, from ``s``."""
    out = []
    for _ in range(steps):
        s = plant.nominal_step(s, policy(s))
        out.append(s)
    return np.array(out)
