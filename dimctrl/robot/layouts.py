r"""The four hand-written observation layouts: the fast path where the observation
determines the simulator state.

For these tasks the controller maps an observation to the state ``x = [qpos, qvel]`` and back
with vectorised NumPy, without MuJoCo (a few microseconds for a batch); every other robot
gives its state (``compute(obs, state=...)``) and has its observations computed by its own
observation code (:mod:`dimctrl.robot.description`).

==========================  ===================================================================
InvertedPendulum-v5         ``obs = [qpos, qvel]``
InvertedDoublePendulum-v5   ``obs = [x, sin q1, sin q2, cos q1, cos q2, clip(qvel), f_c]``; the
                            angles come back by ``arctan2``; the cart's constraint force ``f_c``
                            (non-zero only at the end of the rail) is not predicted (0)
Hopper-v5                   ``obs = [qpos[1:], clip(qvel)]``; the x position does not affect
                            the dynamics (0)
Reacher-v5                  ``obs = [cos q, sin q, target, qdot, fingertip - target]``; the
                            fingertip by the arm's forward kinematics (links 0.1 and 0.11 m) of
                            the new state; Gymnasium reports the kinematics of RK4's last stage,
                            about 1e-3 m away while the arm moves
==========================  ===================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Layout:
    """How one task's observation maps to the simulator state and back."""

    to_state: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    """(B, n) observations -> (B, nq) qpos, (B, nv) qvel."""
    to_obs: Callable[[np.ndarray, np.ndarray], np.ndarray]
    """qpos, qvel -> (B, n) observations."""
    angles: tuple[int, ...] = ()
    """qpos coordinates the observation gives as cos/sin (recovered modulo 2 pi)."""
    clipped: tuple[tuple[int, int], ...] = ()
    """``(observation index, state index)`` of the velocities the observation clips at
    :data:`CLIP`: where one sits at the clip, the state read from it is only a bound (Hopper's
    foot turns past 10 rad/s on 5-8% of its steps)."""


CLIP = 10.0
"""The velocity clip of the tasks' observations."""


def _clip10(v: np.ndarray, out: np.ndarray) -> None:
    """``out[:] = clip(v, -10, 10)``, the velocity clip of the tasks' observations."""
    np.minimum(np.maximum(v, -CLIP), CLIP, out=out)


def _ip() -> Layout:
    return Layout(lambda o: (o[:, :2], o[:, 2:4]), lambda q, v: np.concatenate([q, v], 1))


def _idp() -> Layout:
    def to_state(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.stack([o[:, 0], np.arctan2(o[:, 1], o[:, 3]), np.arctan2(o[:, 2], o[:, 4])], 1)
        return q, o[:, 5:8]

    def to_obs(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.empty((q.shape[0], 9))  # written in place: this runs in every rollout step
        out[:, 0], out[:, 8] = q[:, 0], 0.0
        np.sin(q[:, 1:], out=out[:, 1:3])
        np.cos(q[:, 1:], out=out[:, 3:5])
        _clip10(v, out[:, 5:8])
        return out

    return Layout(to_state, to_obs, angles=(1, 2), clipped=tuple((5 + i, 3 + i) for i in range(3)))


def _hopper() -> Layout:
    def to_state(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate([np.zeros((o.shape[0], 1)), o[:, :5]], 1), o[:, 5:11]

    def to_obs(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.empty((q.shape[0], 11))
        out[:, :5] = q[:, 1:]
        _clip10(v, out[:, 5:])
        return out

    return Layout(to_state, to_obs, clipped=tuple((5 + i, 6 + i) for i in range(6)))


def _reacher() -> Layout:
    def to_state(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.arctan2(o[:, 2:4], o[:, 0:2])
        q = np.concatenate([theta, o[:, 4:6]], 1)
        return q, np.concatenate([o[:, 6:8], np.zeros((o.shape[0], 2))], 1)

    def to_obs(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.empty((q.shape[0], 10))  # written in place: this runs in every rollout step
        np.cos(q[:, :2], out=out[:, 0:2])
        np.sin(q[:, :2], out=out[:, 2:4])
        out[:, 4:6], out[:, 6:8] = q[:, 2:4], v[:, :2]
        elbow = q[:, 0] + q[:, 1]  # the fingertip minus the target
        out[:, 8] = 0.1 * out[:, 0] + 0.11 * np.cos(elbow) - q[:, 2]
        out[:, 9] = 0.1 * out[:, 2] + 0.11 * np.sin(elbow) - q[:, 3]
        return out

    return Layout(to_state, to_obs, angles=(0, 1))


LAYOUTS: dict[str, Callable[[], Layout]] = {
    "InvertedPendulum-v5": _ip,
    "InvertedDoublePendulum-v5": _idp,
    "Hopper-v5": _hopper,
    "Reacher-v5": _reacher,
}
"""Tasks whose observation determines the simulator state."""
