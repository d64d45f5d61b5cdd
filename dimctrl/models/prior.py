"""A prior ``L0`` for the incremental gain from the nominal simulator.

The paper suggests starting ``L(theta)`` from prior knowledge (e.g. a nominal mass
matrix). With a simulator at hand the natural prior is the true discrete-time input matrix
``B = d s_{t+1} / d a_t`` of one control step, in observation coordinates. It is computed
here by central finite differences through the environment's own step (``frame_skip``
physics steps and its observation function) at states the nominal simulator visits under
random actions, and averaged into one constant ``(n, m)`` matrix. For a task whose
observation is ``(qpos, qvel)`` this equals the product of MuJoCo's per-step derivatives
from ``mjd_transitionFD`` chained over the frame skip (a test checks it).
"""

from __future__ import annotations

import itertools
from typing import Any

import mujoco
import numpy as np

from dimctrl.envs import make_env
from dimctrl.errors import DimctrlError
from dimctrl.rollout import transitions


def _step_from(env: Any, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    model, data = env.model, env.data
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    env.do_simulation(action, env.frame_skip)
    return np.asarray(env._get_obs(), dtype=np.float64)


def input_matrix_at(env: Any, state: np.ndarray, action: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """``d obs_{t+1} / d a_t`` at one full physics state, by central differences ``(n, m)``."""
    cols = []
    for e in np.eye(len(action)):
        cols.append((_step_from(env, state, action + eps * e) - _step_from(env, state, action - eps * e)) / (2 * eps))
    return np.stack(cols, 1)


def simulator_prior(env_id: str, samples: int = 32, seed: int = 0, eps: float = 1e-4) -> np.ndarray:
    """The mean input matrix of the nominal simulator over states it visits.

    Parameters
    ----------
    env_id : str
        A Gymnasium MuJoCo task (``do_simulation`` and ``_get_obs`` are used).
    samples : int
        States at which ``B`` is computed (from random-action episodes).
    seed : int
        Seed of those episodes.
    eps : float
        Finite-difference step in action units.

    Returns
    -------
    ndarray
        ``(n, m)``.
    """
    env = make_env(env_id, seed=seed)
    inner: Any = env.unwrapped
    box: Any = env.action_space
    if not (hasattr(inner, "do_simulation") and hasattr(inner, "_get_obs")):
        raise DimctrlError(f"a simulator prior needs a Gymnasium MuJoCo task; {env_id} is not one")
    rng = np.random.default_rng(seed)
    size = mujoco.mj_stateSize(inner.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mats: list[np.ndarray] = []

    def act_and_record(obs: np.ndarray) -> np.ndarray:
        """A random action, recording the input matrix at the state it is sent in."""
        action = rng.uniform(box.low, box.high).astype(np.float64)
        state = np.empty(size)
        mujoco.mj_getState(inner.model, inner.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mats.append(input_matrix_at(inner, state, action, eps))
        mujoco.mj_setState(inner.model, inner.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        return action

    for _ in itertools.islice(transitions(env, act_and_record, seed), samples):
        pass
    env.close()
    return np.mean(mats, axis=0)
