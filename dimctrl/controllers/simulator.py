r"""The nominal MuJoCo simulator as a batched, observation-space step function.

The horizon residual rolls the nominal closed loop, the predicted real closed loop and their
finite-difference perturbations forward. :class:`BatchSimulator` steps a batch of
observations (the control step's ``frame_skip`` physics steps each) on one private
``MjData``, mapping observations to simulator states and back with vectorised, per-task
functions. A plain loop over ``mj_step`` is used rather than MuJoCo's ``rollout`` module:
measured on this project's 2-core machines, ``rollout`` costs about 80 µs per call before
any physics and more per state than the loop at the batch sizes used here (10 states of
InvertedDoublePendulum: 526 µs against 380 µs).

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

The private model's physical parameters can be changed (``model``; see
:class:`~dimctrl.controllers.physics_id.PhysicalModel`): the predictor of a robot whose
motors, damping or masses differ from nominal is the simulator with them scaled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from dimctrl.controllers.lqr import ControllerError


@dataclass(frozen=True)
class _Layout:
    """How one task's observation maps to the simulator state and back."""

    to_state: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    """(B, n) observations -> (B, nq) qpos, (B, nv) qvel."""
    to_obs: Callable[[np.ndarray, np.ndarray], np.ndarray]
    """qpos, qvel -> (B, n) observations."""
    angles: tuple[int, ...] = ()
    """qpos coordinates the observation gives as cos/sin (recovered modulo 2 pi)."""


def _clip10(v: np.ndarray, out: np.ndarray) -> None:
    """``out[:] = clip(v, -10, 10)``, the velocity clip of the tasks' observations."""
    np.minimum(np.maximum(v, -10.0), 10.0, out=out)


def _ip() -> _Layout:
    return _Layout(lambda o: (o[:, :2], o[:, 2:4]), lambda q, v: np.concatenate([q, v], 1))


def _idp() -> _Layout:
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

    return _Layout(to_state, to_obs, angles=(1, 2))


def _hopper() -> _Layout:
    def to_state(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate([np.zeros((o.shape[0], 1)), o[:, :5]], 1), o[:, 5:11]

    def to_obs(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.empty((q.shape[0], 11))
        out[:, :5] = q[:, 1:]
        _clip10(v, out[:, 5:])
        return out

    return _Layout(to_state, to_obs)


def _reacher() -> _Layout:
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

    return _Layout(to_state, to_obs, angles=(0, 1))


LAYOUTS: dict[str, Callable[[], _Layout]] = {
    "InvertedPendulum-v5": _ip,
    "InvertedDoublePendulum-v5": _idp,
    "Hopper-v5": _hopper,
    "Reacher-v5": _reacher,
}
"""Tasks whose observation determines the simulator state."""


class ObservationMap:
    """A task's observations as simulator states ``x = [qpos, qvel]`` and back (the layouts of
    :data:`LAYOUTS`); shared by the simulator and the learned twin."""

    _layout: _Layout
    obs_dim: int
    state_dim: int
    nq: int

    def state_of(self, obs: np.ndarray) -> np.ndarray:
        """``(B, nx)`` simulator states of ``(B, n)`` observations."""
        q, v = self._layout.to_state(np.atleast_2d(obs))
        return np.concatenate([q, v], 1)

    def unwrap(self, x: np.ndarray, near: np.ndarray) -> np.ndarray:
        """``x`` ``(nx,)`` with the angles that observations give modulo 2 pi moved to within pi
        of ``near``'s: a measured state continues the simulator's own (a revolving joint's
        angle grows past pi in MuJoCo; its observation wraps)."""
        out = x.copy()
        for i in self._layout.angles:
            out[i] = near[i] + (x[i] - near[i] + np.pi) % (2 * np.pi) - np.pi
        return out

    def obs_of(self, x: np.ndarray) -> np.ndarray:
        """``(B, n)`` observations of ``(B, nx)`` states."""
        x = np.atleast_2d(x)
        return self._layout.to_obs(x[:, : self.nq], x[:, self.nq :])

    def state_jacobian(self, obs: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """``(nx, n)`` derivative of :meth:`state_of` at one observation (central differences)."""
        probes = np.concatenate([obs[None] + h * np.eye(self.obs_dim), obs[None] - h * np.eye(self.obs_dim)])
        x = self.state_of(probes)
        return ((x[: self.obs_dim] - x[self.obs_dim :]) / (2 * h)).T

    def obs_jacobian(self, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """``(n, nx)`` derivative of :meth:`obs_of` at one state (central differences)."""
        eye = np.eye(self.state_dim)
        o = self.obs_of(np.concatenate([x[None] + h * eye, x[None] - h * eye]))
        return ((o[: self.state_dim] - o[self.state_dim :]) / (2 * h)).T


def can_collide(model: mujoco.MjModel) -> bool:
    """Whether any two geoms of ``model`` can touch: an explicit contact pair, or two geoms of
    different bodies that pass MuJoCo's ``contype``/``conaffinity`` filter."""
    if model.npair > 0:
        return True
    contype, conaffinity, body = model.geom_contype, model.geom_conaffinity, model.geom_bodyid
    passes = (contype[:, None] & conaffinity[None, :]) | (contype[None, :] & conaffinity[:, None])
    return bool(np.any((passes != 0) & (body[:, None] != body[None, :])))


class BatchSimulator(ObservationMap):
    """Steps batches of simulator states through a private copy of the nominal simulator.

    States are ``x = [qpos, qvel]`` (``nx = nq + nv``); :meth:`state_of` and :meth:`obs_of`
    convert from and to the task's observations.

    Parameters
    ----------
    env_id : str
        A task of :data:`LAYOUTS`.

    Raises
    ------
    ControllerError
        For a task whose observation does not determine the simulator state.
    """

    def __init__(self, env_id: str) -> None:
        import gymnasium as gym

        if env_id not in LAYOUTS:
            raise ControllerError(
                f"the simulator twin maps observations to simulator states for {', '.join(sorted(LAYOUTS))}; "
                f"not for {env_id} (use the learned model as the twin)"
            )
        self.env_id = env_id
        self._layout = LAYOUTS[env_id]()
        env = gym.make(env_id)
        inner = env.unwrapped
        self.model = mujoco.MjModel.from_xml_path(inner.fullpath)  # type: ignore[attr-defined]
        self.frame_skip = int(inner.frame_skip)  # type: ignore[attr-defined]
        obs_space, act_space = env.observation_space, env.action_space
        self.obs_dim = int(obs_space.shape[0])  # type: ignore[index]
        self.action_dim = int(act_space.shape[0])  # type: ignore[index]
        env.close()
        self.nq, self.nv = int(self.model.nq), int(self.model.nv)
        self.state_dim = self.nq + self.nv
        if not can_collide(self.model):
            # No contact can ever occur, so collision detection is skipped: the same physics,
            # about 30% less time per step (InvertedDoublePendulum, Reacher, InvertedPendulum).
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self._data = mujoco.MjData(self.model)
        self._ctrl = self._data.ctrl  # a view fetched once: each attribute access builds an array
        self._spec = int(mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL)

    def step(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Next states of a batch: ``(B, nx)`` states, ``(B, m)`` actions -> ``(B, nx)``."""
        x = np.atleast_2d(x)
        action = np.atleast_2d(action)
        out = np.empty_like(x)
        for i in range(x.shape[0]):
            out[i] = self.step_one(x[i], action[i])
        return out

    def step_one(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The next state ``(nx,)`` of one state ``(nx,)`` under one action ``(m,)``."""
        mujoco.mj_setState(self.model, self._data, np.ascontiguousarray(x, float), self._spec)
        self._ctrl[:] = action
        mujoco.mj_step(self.model, self._data, self.frame_skip)
        out = np.empty(self.state_dim)
        mujoco.mj_getState(self.model, self._data, out, self._spec)  # [qpos, qvel]
        return out
