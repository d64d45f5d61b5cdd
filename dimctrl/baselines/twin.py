r"""Twins: what the nominal robot would do, and its local linearisation.

The residual controller needs, at the measured point :math:`(s_k, a_{k-1})`, the nominal
prediction :math:`f(s_k, a_{k-1}, a)` for the intended and the applied action, and its
input matrix :math:`B = \partial f / \partial a` (and for ``error_model="linearized"``
:math:`A = \partial f / \partial s`). Three twins provide them:

* :class:`ModelTwin`: the learned incremental model of an artifact. For the affine and the
  paper form the prediction is exactly linear in the action, so one network evaluation
  gives ``f``, ``B = L`` and, by the chain rule, ``A = I + dg/ds`` (NumPy, no torch
  overhead); other models go through torch and ``linearize``;
* :class:`SimulatorTwin`: the nominal MuJoCo simulator. The observation is mapped back to
  the simulator state (supported tasks only: the mapping must exist), stepped with the
  action, and differentiated by central differences;
* :class:`LinearTwin`: ``s' = A s + B a + c``, for known linear systems and tests.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from dimctrl.errors import ControllerError
from dimctrl.frozen import FrozenMLP
from dimctrl.robot.description import CONSTANT_SCALE


@dataclass(frozen=True)
class LocalModel:
    """The twin at one point: ``f(s, a_prev, a) ~= f_prev + B (a - a_prev)``."""

    f_prev: np.ndarray
    """``(n,)`` the prediction for an unchanged action, ``f(s, a_prev, a_prev)``."""
    B: np.ndarray
    """``(n, m)`` input matrix at ``a = a_prev``."""
    A: np.ndarray | None
    """``(n, n)`` state Jacobian (None when not asked for)."""
    exact: bool
    """Whether the prediction is exactly linear in the action (then :meth:`predict` is exact)."""

    def predict(self, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray:
        """First-order (or, when ``exact``, exact) prediction for action ``a``."""
        return self.f_prev + self.B @ (a - a_prev)


def error_scale(twin: Twin) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate scale of tracking errors, and its inverse as the error's weight.

    The scale is the twin's typical one-step change. Coordinates it never saw change (a
    goal position, a task parameter: Reacher's target) carry no error to regulate, only
    sensor noise; they get unit scale and weight 0, so they neither dominate the error
    measure nor the controller's cost.
    """
    raw = np.asarray(twin.scale(), float)
    constant = raw <= CONSTANT_SCALE * np.max(raw)
    scale = np.where(constant, 1.0, np.maximum(raw, 1e-9))
    return scale, np.where(constant, 0.0, 1.0 / scale)


class Twin(Protocol):
    """What the residual controller asks of a nominal model of the robot."""

    obs_dim: int
    action_dim: int
    can_linearize_state: bool

    def local(self, s: np.ndarray, a_prev: np.ndarray, with_A: bool) -> LocalModel: ...

    def predict(self, s: np.ndarray, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray: ...

    def scale(self) -> np.ndarray: ...


class ModelTwin:
    """A learned dynamics model as the twin.

    Parameters
    ----------
    model : IncrementalModel or ProbabilisticEnsemble
        Any model with ``predict(s, a_prev, a)`` and ``linearize(s, a_prev)`` (torch).
        Affine and paper-form :class:`IncrementalModel` s whose networks do not take
        ``a_t`` use the NumPy fast path.
    """

    can_linearize_state = True

    def __init__(self, model: Any) -> None:
        self.model = model
        self.obs_dim, self.action_dim = int(model.obs_dim), int(model.action_dim)
        self._fast = getattr(model, "config", None) is not None and _fast_path_ok(model)
        if self._fast:
            self._init_fast(model)

    def _init_fast(self, model: Any) -> None:
        n, m = self.obs_dim, self.action_dim
        buf = {k: v.detach().cpu().double().numpy().copy() for k, v in model.named_buffers()}
        self._net = FrozenMLP(model.net)
        self._s_mean, self._s_std = buf["s_mean"], buf["s_std"]
        self._a_mean, self._a_std, self._d_std = buf["a_mean"], buf["a_std"], buf["d_std"]
        self._L0 = buf["L0"]
        self._diag = bool(model.config.diagonal)
        self._l_size = n if self._diag else n * m
        self._affine = model.config.form == "affine"
        self._order = tuple(model.inputs)
        s_at = self._order.index("s")
        widths = {"s": n, "a_prev": m}
        start = sum(widths[name] for name in self._order[:s_at])
        self._s_cols = slice(start, start + n)
        self._g_rows = slice(self._l_size, self._l_size + n)
        self._scale = self._d_std[:, None] / self._a_std[None, :]

    def scale(self) -> np.ndarray:
        """Typical size of a one-step state change per coordinate (the model's ``d_std``)."""
        return np.asarray(self.model.d_std.detach().cpu().double().numpy(), float).copy()

    def _features(self, s: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        parts = {"s": (s - self._s_mean) / self._s_std, "a_prev": (a_prev - self._a_mean) / self._a_std}
        return np.concatenate([parts[name] for name in self._order])

    def local(self, s: np.ndarray, a_prev: np.ndarray, with_A: bool) -> LocalModel:
        """Prediction, ``B`` and (optionally) ``A`` at ``(s, a_prev)``."""
        if not self._fast:
            return self._local_torch(s, a_prev, with_A)
        n, m = self.obs_dim, self.action_dim
        x = self._features(s, a_prev)
        A = None
        if with_A and self._affine:
            out, jac = self._net.with_jacobian(x, self._s_cols, self._g_rows)
            A = np.eye(n) + self._d_std[:, None] * jac / self._s_std[None, :]
        else:
            out = self._net(x)
            A = np.eye(n) if with_A else None
        raw = out[: self._l_size]
        L = self._L0 + (np.diag(raw) if self._diag else raw.reshape(n, m)) * self._scale
        f_prev = s + out[self._g_rows] * self._d_std if self._affine else s.astype(float).copy()
        return LocalModel(f_prev, L, A, exact=True)

    def _local_torch(self, s: np.ndarray, a_prev: np.ndarray, with_A: bool) -> LocalModel:
        A, B = self.model.linearize(s, a_prev)
        f_prev = self.predict(s, a_prev, a_prev)
        return LocalModel(f_prev, np.asarray(B, float), np.asarray(A, float) if with_A else None, exact=False)

    def predict(self, s: np.ndarray, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The model's next state for action ``a``."""
        if self._fast:
            return self.local(s, a_prev, with_A=False).predict(a_prev, a)
        with torch.inference_mode():
            t = [torch.as_tensor(np.asarray(v, np.float32))[None] for v in (s, a_prev, a)]
            return self.model.predict(*t)[0].double().numpy()


def _fast_path_ok(model: Any) -> bool:
    from dimctrl.models.incremental import IncrementalModel

    if not isinstance(model, IncrementalModel) or model.config.form not in ("affine", "paper"):
        return False
    if "a" in model.inputs or model.ensemble:  # an ensemble's mean goes through torch
        return False
    try:
        FrozenMLP(model.net)  # type: ignore[arg-type]
    except TypeError:
        return False
    return True


class LinearTwin:
    """A known linear robot ``s' = A s + B a + c`` as the twin.

    Parameters
    ----------
    A : ndarray
        ``(n, n)``.
    B : ndarray
        ``(n, m)``.
    c : ndarray, optional
        ``(n,)`` constant drift.
    scale : ndarray, optional
        Typical size of a one-step change per coordinate (default ones).
    """

    can_linearize_state = True

    def __init__(
        self, A: np.ndarray, B: np.ndarray, c: np.ndarray | None = None, scale: np.ndarray | None = None
    ) -> None:
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.obs_dim, self.action_dim = self.B.shape
        if self.A.shape != (self.obs_dim, self.obs_dim):
            raise ControllerError(f"A must be ({self.obs_dim}, {self.obs_dim}) to match B {self.B.shape}")
        self.c = np.zeros(self.obs_dim) if c is None else np.asarray(c, float)
        self._scale = np.ones(self.obs_dim) if scale is None else np.asarray(scale, float)

    def scale(self) -> np.ndarray:
        return self._scale.copy()

    def local(self, s: np.ndarray, a_prev: np.ndarray, with_A: bool) -> LocalModel:
        return LocalModel(self.A @ s + self.B @ a_prev + self.c, self.B, self.A if with_A else None, exact=True)

    def predict(self, s: np.ndarray, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.A @ s + self.B @ a + self.c


# -- the nominal simulator -----------------------------------------------------------------------

StateFromObs = Callable[[np.ndarray, Any], tuple[np.ndarray, np.ndarray]]


def _ip_state(obs: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray]:
    return obs[:2], obs[2:4]


def _idp_state(obs: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray]:
    qpos = np.array([obs[0], np.arctan2(obs[1], obs[3]), np.arctan2(obs[2], obs[4])])
    return qpos, obs[5:8]


def _hopper_state(obs: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([[0.0], obs[:5]]), obs[5:11]  # the x position does not affect the dynamics


def _reacher_state(obs: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray]:
    theta = np.arctan2(obs[2:4], obs[0:2])
    return np.concatenate([theta, obs[4:6]]), np.concatenate([obs[6:8], [0.0, 0.0]])


# Observation -> MuJoCo state, and whether the observation coordinates are independent
# (so that finite differences in them are meaningful for A).
STATE_FROM_OBS: dict[str, tuple[StateFromObs, bool]] = {
    "InvertedPendulum-v5": (_ip_state, True),
    "InvertedDoublePendulum-v5": (_idp_state, False),
    "Hopper-v5": (_hopper_state, True),
    "Reacher-v5": (_reacher_state, False),
}


class SimulatorTwin:
    """The nominal MuJoCo simulator as the twin.

    Parameters
    ----------
    env_id : str
        A task listed in :data:`STATE_FROM_OBS` (its observation determines the simulator
        state). A nominal copy is made; the robot's own environment is not touched.
    scale : ndarray, optional
        Typical size of a one-step change per coordinate (default: the learned model's,
        or ones).
    fd_step : float
        Central-difference step, relative to the action range (and absolute for states).
    """

    def __init__(self, env_id: str, scale: np.ndarray | None = None, fd_step: float = 1e-4) -> None:
        from dimctrl.envs import make_env

        if env_id not in STATE_FROM_OBS:
            raise ControllerError(
                f"the simulator twin needs the simulator state from the observation, known for "
                f"{', '.join(sorted(STATE_FROM_OBS))}; not for {env_id} (use the learned model as the twin)"
            )
        self.env_id = env_id
        self._env = make_env(env_id, seed=0)
        self._env.reset(seed=0)
        self._sim: Any = self._env.unwrapped
        self._state_of, self.can_linearize_state = STATE_FROM_OBS[env_id]
        obs_space: Any = self._env.observation_space
        space: Any = self._env.action_space
        self.obs_dim, self.action_dim = int(obs_space.shape[0]), int(space.shape[0])
        self._h = fd_step * (space.high - space.low)
        self._fd = fd_step
        self._scale = np.ones(self.obs_dim) if scale is None else np.asarray(scale, float)

    def scale(self) -> np.ndarray:
        return self._scale.copy()

    def predict(self, s: np.ndarray, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Set the simulator to the state of observation ``s``, step with ``a``, observe."""
        qpos, qvel = self._state_of(np.asarray(s, float), self._sim.model)
        self._sim.set_state(qpos, qvel)
        self._sim.do_simulation(np.asarray(a, float), self._sim.frame_skip)
        return np.array(self._sim._get_obs(), dtype=np.float64)

    def local(self, s: np.ndarray, a_prev: np.ndarray, with_A: bool) -> LocalModel:
        n, m = self.obs_dim, self.action_dim
        f_prev = self.predict(s, a_prev, a_prev)
        B = np.empty((n, m))
        for j in range(m):
            step = np.zeros(m)
            step[j] = self._h[j]
            up, down = self.predict(s, a_prev, a_prev + step), self.predict(s, a_prev, a_prev - step)
            B[:, j] = (up - down) / (2 * self._h[j])
        A = None
        if with_A:
            if not self.can_linearize_state:
                raise ControllerError(
                    f"{self.env_id}'s observation has dependent coordinates (sin/cos), so the simulator twin "
                    "cannot give A; use error_model='paper' or the learned model as the twin"
                )
            A = np.empty((n, n))
            for i in range(n):
                step = np.zeros(n)
                step[i] = self._fd
                up, down = self.predict(s + step, a_prev, a_prev), self.predict(s - step, a_prev, a_prev)
                A[:, i] = (up - down) / (2 * self._fd)
        return LocalModel(f_prev, B, A, exact=False)

    def close(self) -> None:
        self._env.close()
