r"""A robot's MuJoCo model as a batched step function on the controllers' states.

The horizon residual rolls the nominal closed loop, the predicted real closed loop and their
finite-difference perturbations forward. :class:`BatchSimulator` steps a batch of states
``x = [qpos, qvel, act]`` (the control step's ``frame_skip`` physics steps each) on one
private ``MjData``, and gives the policy's observation of each state: by the robot's layout
(the fast path, vectorised) or by the environment's own observation code on that ``MjData``
(:class:`~dimctrl.robot.description.Observer`). A plain loop over ``mj_step`` is used rather
than MuJoCo's ``rollout`` module: measured on this project's 2-core machines, ``rollout``
costs about 80 µs per call before any physics and more per state than the loop at the batch
sizes used here (10 states of InvertedDoublePendulum: 526 µs against 380 µs).

The private model's physical parameters can be changed (``model``; see
:class:`~dimctrl.estimators.physics_id.PhysicalModel`): the predictor of a robot whose motors,
damping or masses differ from nominal is the simulator with them scaled, and the ceiling's
predictor is the simulator of the true robot (``model=`` a perturbed copy).
"""

from __future__ import annotations

import contextlib
import copy
from concurrent.futures import Executor

import mujoco
import numpy as np

from dimctrl.errors import ControllerError
from dimctrl.robot.description import STATE_SPEC, Robot
from dimctrl.robot.layouts import CLIP
from dimctrl.threads import side_by_side


def can_collide(model: mujoco.MjModel) -> bool:
    """Whether any two geoms of ``model`` can touch: an explicit contact pair, or two geoms of
    different bodies that pass MuJoCo's ``contype``/``conaffinity`` filter."""
    if model.npair > 0:
        return True
    contype, conaffinity, body = model.geom_contype, model.geom_conaffinity, model.geom_bodyid
    passes = (contype[:, None] & conaffinity[None, :]) | (contype[None, :] & conaffinity[:, None])
    return bool(np.any((passes != 0) & (body[:, None] != body[None, :])))


_RK4, _EULER = int(mujoco.mjtIntegrator.mjINT_RK4), int(mujoco.mjtIntegrator.mjINT_EULER)
_UNCHANGED = contextlib.nullcontext()


class _Integrating:
    """Steps with another MuJoCo integrator within a block, the planned one restored after (a
    plain context manager: this runs on every batch of probes)."""

    __slots__ = ("_integrator", "_option", "_planned")

    def __init__(self, option: mujoco.MjOption, integrator: int) -> None:
        self._option, self._integrator, self._planned = option, integrator, 0

    def __enter__(self) -> None:
        self._planned = self._option.integrator
        self._option.integrator = self._integrator

    def __exit__(self, *exc: object) -> None:
        self._option.integrator = self._planned


INTEGRATORS: dict[str, mujoco.mjtIntegrator | None] = {
    "model": None,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
"""The integrators a simulator copy can step with (``model``: the model's own)."""


class BatchSimulator:
    """Steps batches of states through a private copy of a robot's model.

    Parameters
    ----------
    robot : Robot or str
        The robot, or an environment id (:meth:`Robot.from_env_id`).
    model : mujoco.MjModel, optional
        Step this model instead of the robot's nominal one (copied): the true robot's, for the
        ceiling. It must have the nominal model's sizes.
    integrator : {"model", "auto", "euler", "implicitfast"}
        The numerical integrator of the private copy: the model's own, one of MuJoCo's two
        one-evaluation integrators (:data:`INTEGRATORS`), or ``auto``: semi-implicit Euler
        where no contact can occur, else the model's own. The four shipped tasks integrate with
        RK4, four evaluations of the dynamics per physics step; a one-evaluation integrator
        steps them 3-3.5x faster, for a one-step error of 1-6% of what a shipped scenario's
        perturbation changes. Through Hopper's contacts that error cost the controller (see
        ``docs/controller.md``), hence ``auto``.

    Raises
    ------
    ControllerError
        For a model whose sizes are not the robot's.
    """

    def __init__(self, robot: Robot | str, model: mujoco.MjModel | None = None, integrator: str = "model") -> None:
        self.robot = robot = Robot.from_env_id(robot) if isinstance(robot, str) else robot
        self.env_id = robot.name
        if model is not None:
            sizes = (model.nq, model.nv, model.na, model.nu)
            if sizes != (robot.nq, robot.nv, robot.na, robot.nu):
                raise ControllerError(
                    f"the predictor's model has sizes (nq, nv, na, nu) = {sizes}; {robot.name}'s are "
                    f"{(robot.nq, robot.nv, robot.na, robot.nu)}"
                )
        self.model = copy.deepcopy(model if model is not None else robot.model)
        if integrator not in (*INTEGRATORS, "auto"):
            raise ControllerError(f"integrator must be one of {sorted([*INTEGRATORS, 'auto'])}, got {integrator!r}")
        self.frame_skip = robot.frame_skip
        self.obs_dim, self.action_dim = robot.obs_dim, robot.action_dim
        self.nq, self.nv, self.na = robot.nq, robot.nv, robot.na
        self.state_dim = robot.state_dim
        self._layout = robot.layout
        self.contacts_possible = can_collide(self.model)
        if not self.contacts_possible:
            # No contact can ever occur, so collision detection is skipped: the same physics,
            # about 30% less time per step (InvertedDoublePendulum, Reacher, InvertedPendulum).
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        if integrator == "auto":
            integrator = "model" if self.contacts_possible else "euler"
        self._own_integrator = int(self.model.opt.integrator)
        chosen = INTEGRATORS[integrator]
        if chosen is not None:
            self.model.opt.integrator = int(chosen)
        self.integrator = integrator
        """The integrator stepped (``auto`` resolved)."""
        self.planned_integrator = int(self.model.opt.integrator)
        """The MuJoCo integrator the copy steps with (outside :meth:`exactly`)."""
        self._observer = robot.observer(self.model)
        self._data = self._observer.data
        self._ctrl = self._data.ctrl  # a view fetched once: each attribute access builds an array
        self._apart: mujoco.MjData | None = None
        self._side: mujoco.MjData | None = None  # the second half of a split batch

    def load_model(self, model: mujoco.MjModel) -> None:
        """Step ``model``'s parameters from now on: its arrays copied into the private model,
        which keeps its own options and ``MjData`` (the constraint solver's warm start carries
        on, as it does from one step to the next; a new ``MjData`` each episode changed Hopper's
        steps at the solver's tolerance, and its contacts made that a different episode).

        Raises
        ------
        ControllerError
            For a model whose sizes are not the robot's.
        """
        sizes = (model.nq, model.nv, model.na, model.nu)
        robot = self.robot
        if sizes != (robot.nq, robot.nv, robot.na, robot.nu) or model.nbody != self.model.nbody:
            raise ControllerError(f"the model has sizes (nq, nv, na, nu) = {sizes}; {robot.name}'s differ")
        for name in dir(model):
            target = getattr(self.model, name, None) if not name.startswith("_") else None
            if isinstance(target, np.ndarray) and target.flags.writeable:
                source = getattr(model, name)
                if isinstance(source, np.ndarray) and source.shape == target.shape:
                    target[...] = source

    # -- observations and states ------------------------------------------------------------

    @property
    def has_layout(self) -> bool:
        """Whether the observation determines the state (a layout's fast path)."""
        return self._layout is not None

    def state_of(self, obs: np.ndarray) -> np.ndarray:
        """``(B, nx)`` states of ``(B, n)`` observations (a layout's robot only; see
        :meth:`Robot.state_of_obs`)."""
        return self.robot.state_of_obs(obs)

    def obs_of(self, x: np.ndarray) -> np.ndarray:
        """``(B, n)`` observations of ``(B, nx)`` states."""
        x = np.atleast_2d(x)
        if self._layout is not None:
            return self._layout.to_obs(x[:, : self.nq], x[:, self.nq : self.nq + self.nv])
        return np.stack([self._observer.observe(row) for row in x])

    def censored(self, obs: np.ndarray) -> np.ndarray | None:
        """``(nx,)`` which coordinates of the state read from one observation ``obs`` are only a
        bound: velocities the observation clips, at the clip (None: none is; a robot without a
        layout gives its state itself). A value past the clip is no clipped reading (a glitch,
        for the innovation gate)."""
        if self._layout is None or not self._layout.clipped:
            return None
        at = [(i, j) for i, j in self._layout.clipped if abs(obs[i]) == CLIP]  # past it: no clipped reading
        if not at:
            return None
        mask = np.zeros(self.state_dim, dtype=bool)
        mask[[j for _, j in at]] = True
        return mask

    def unwrap(self, x: np.ndarray, near: np.ndarray) -> np.ndarray:
        """``x`` ``(nx,)`` with the angles that observations give modulo 2 pi moved to within pi
        of ``near``'s: a measured state continues the simulator's own (a revolving joint's
        angle grows past pi in MuJoCo; its observation wraps)."""
        if self._layout is None:
            return x
        out = x.copy()
        for i in self._layout.angles:
            out[i] = near[i] + (x[i] - near[i] + np.pi) % (2 * np.pi) - np.pi
        return out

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

    # -- stepping --------------------------------------------------------------------------

    def integrating(self, integrator: int | None) -> contextlib.AbstractContextManager[None]:
        """Within the block, step with the MuJoCo ``integrator`` (None: as the copy does)."""
        if integrator is None:  # the common case, on every batch stepped: nothing to switch
            return _UNCHANGED
        return _Integrating(self.model.opt, integrator)

    def exactly(self) -> contextlib.AbstractContextManager[None]:
        """Within the block, step with the model's own integrator (the identification judges
        the robot's steps against the model's physics, not against a cheaper integration)."""
        return self.integrating(self._own_integrator)

    @property
    def cheaper(self) -> bool:
        """Whether this copy plans with another integrator than the model's own (outside
        :meth:`exactly`)."""
        return self.planned_integrator != self._own_integrator

    @property
    def fast_probes(self) -> bool:
        """Whether ``fast=True`` steps differently: this copy integrates by RK4 now (as it
        plans, or within :meth:`exactly`), and its probes can step by semi-implicit Euler, a
        quarter of the work."""
        return int(self.model.opt.integrator) == _RK4

    def probing(self) -> contextlib.AbstractContextManager[None]:
        """Within the block, :meth:`step_one` steps as ``step(..., fast=True)`` does (by
        semi-implicit Euler where :attr:`fast_probes`): a run of probes set up once, not per step."""
        return self.integrating(_EULER if self.fast_probes else None)

    def step(self, x: np.ndarray, action: np.ndarray, fast: bool = False) -> np.ndarray:
        """Next states of a batch: ``(B, nx)`` states, ``(B, m)`` actions -> ``(B, nx)``.

        ``fast``: by semi-implicit Euler where this copy integrates by RK4
        (:attr:`fast_probes`), for finite-difference probes, whose differences need the
        response, not the step's last digits (compare them with a base stepped alike)."""
        x = np.atleast_2d(x)
        action = np.atleast_2d(action)
        out = np.empty_like(x)
        probe = _EULER if fast and self.fast_probes else None
        with self.integrating(probe):
            self._run(self._data, self._ctrl, x, action, out)
        return out

    def step_split(
        self, x: np.ndarray, action: np.ndarray, fast: bool = False, pool: Executor | None = None
    ) -> np.ndarray:
        """:meth:`step` with the batch's second half on a second private ``MjData``: on
        ``pool``'s thread while this one steps the first half (MuJoCo's step releases the
        interpreter lock), or after it where ``pool`` is None. The numbers do not depend on
        ``pool``: each half always steps on its own ``MjData`` (whose constraint solver warm
        starts from its own last step)."""
        x, action = np.atleast_2d(x), np.atleast_2d(action)
        out = np.empty_like(x)
        if self._side is None:
            self._side = mujoco.MjData(self.model)
        half, side = (x.shape[0] + 1) // 2, self._side
        probe = _EULER if fast and self.fast_probes else None
        with self.integrating(probe):
            if pool is None:
                self._run(self._data, self._ctrl, x[:half], action[:half], out[:half])
                self._run(side, side.ctrl, x[half:], action[half:], out[half:])
            else:  # the second MjData is free again only once its half has ended
                side_by_side(
                    pool,
                    lambda: self._run(self._data, self._ctrl, x[:half], action[:half], out[:half]),
                    lambda: self._run(side, side.ctrl, x[half:], action[half:], out[half:]),
                )
        return out

    def _run(self, data: mujoco.MjData, ctrl: np.ndarray, x: np.ndarray, action: np.ndarray, out: np.ndarray) -> None:
        """One control step of each row of ``x`` on ``data``, into the rows of ``out``."""
        for i in range(x.shape[0]):
            out[i] = self._advance(data, ctrl, x[i], action[i])

    def step_apart(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """:meth:`step` on a second private ``MjData`` of the same model: a side computation (the
        delay identification's candidates) that leaves the constraint solver's warm start of the
        main stream as it was, so the controller's own predictions do not depend on it."""
        if self._apart is None:
            self._apart = mujoco.MjData(self.model)
        data = self._apart
        x, action = np.atleast_2d(x), np.atleast_2d(action)
        return np.stack([self._advance(data, data.ctrl, x[i], action[i]) for i in range(x.shape[0])])

    def step_one(self, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The next state ``(nx,)`` of one state ``(nx,)`` under one action ``(m,)``."""
        return self._advance(self._data, self._ctrl, x, action)

    def _advance(self, data: mujoco.MjData, ctrl: np.ndarray, x: np.ndarray, action: np.ndarray) -> np.ndarray:
        """One control step of ``data`` (``ctrl`` its control view) from ``x`` under ``action``."""
        mujoco.mj_setState(self.model, data, np.ascontiguousarray(x, float), STATE_SPEC)
        ctrl[:] = action
        mujoco.mj_step(self.model, data, self.frame_skip)
        out = np.empty(self.state_dim)
        mujoco.mj_getState(self.model, data, out, STATE_SPEC)  # [qpos, qvel, act]
        return out
