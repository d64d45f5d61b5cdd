r"""A MuJoCo robot as the controllers see it, whatever task it came from.

A :class:`Robot` holds

* the **nominal model** (a private ``MjModel``) and its **control step** (``frame_skip``
  physics steps per action);
* the **state** the controllers work in, :math:`x = [q_{pos}, q_{vel}, act]` (``act`` only
  where the model has actuator activations), read from a robot's ``MjData`` by
  :meth:`Robot.state_of_data` or given as an array (a real robot's encoders);
* the policy's **observation as a function of the state**: the environment's own observation
  code run on a private copy (a Gymnasium MuJoCo environment's ``_get_obs`` on a private
  ``MjData``, a dm_control task's ``get_observation`` on a private physics), or a function the
  user passes with an MJCF file (:meth:`Robot.from_mjcf`);
* the **actuator range** the policy acts in.

Where the observation determines the state, one of the four hand-written layouts of
:mod:`dimctrl.robot.layouts` is the fast path (checked against the environment's own
observation code when the robot is built); elsewhere the robot must give its state with each
observation (``compute(obs, state=...)``), and :meth:`Robot.state_of_obs` says so.

Build one with :meth:`Robot.from_env` (a Gymnasium MuJoCo environment, a dm_control
environment, or :func:`dimctrl.make_env`'s), :meth:`Robot.from_env_id` or
:meth:`Robot.from_mjcf`.
"""

from __future__ import annotations

import copy
import functools
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from dimctrl.errors import ControllerError
from dimctrl.robot.layouts import LAYOUTS, Layout

ObserveFn = Callable[[mujoco.MjModel, mujoco.MjData], np.ndarray]
"""``observe(model, data) -> obs``: the observation of a forward-computed ``data``."""

STATE_SPEC = int(mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT)
"""The parts of MuJoCo's state the controllers' state holds: ``[qpos, qvel, act]``."""

CONSTANT_SCALE = 1e-4
"""A state coordinate whose typical one-step change is at most this share of the largest
coordinate's is taken as constant (Reacher's target): no tracking weight, no model output."""

LAYOUT_TOLERANCE = 1e-6
"""Largest difference between a layout's observation and the environment's own (at the
model's reference state) for the layout to be used."""


@dataclass
class Observer:
    """The policy's observation of states, on one private ``MjData``.

    ``data`` is where the simulator that owns the observer steps too; :meth:`__call__` returns
    the observation of the state ``data`` holds after :func:`mujoco.mj_forward` (which
    :meth:`observe` runs first).
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    read: Callable[[], np.ndarray]
    """The observation of ``data`` as it is (forward-computed)."""
    post_constraint: bool
    """Whether the observation reads contact forces (``cfrc_ext``): computed after the forward pass."""

    def observe(self, x: np.ndarray) -> np.ndarray:
        """The observation ``(n,)`` of one state ``x`` ``(nx,)``."""
        mujoco.mj_setState(self.model, self.data, np.ascontiguousarray(x, float), STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        if self.post_constraint:
            mujoco.mj_rnePostConstraint(self.model, self.data)
        return np.asarray(self.read(), float).ravel()


class Robot:
    """A MuJoCo robot: nominal model, control step, state, observation, actuator range.

    Parameters
    ----------
    model : mujoco.MjModel
        The nominal model (copied: later changes to it are not seen).
    frame_skip : int
        Physics steps per control step.
    observer : callable
        ``observer(model) -> Observer``: the observation code bound to a private ``MjData`` of
        ``model`` (a copy of the nominal model the caller owns).
    obs_dim : int
        Length of the policy's observation.
    low, high : array_like
        The actuator range the policy acts in, one bound per actuator.
    name : str
        What to call the robot in messages (an environment id where there is one).
    layout : Layout, optional
        The fast path from observation to state and back (:mod:`dimctrl.robot.layouts`).
    make_env : callable, optional
        A fresh Gymnasium environment of the nominal robot (for the short nominal run that sets
        the tracking weights; without one the nominal simulator is run).
    """

    def __init__(
        self, model: mujoco.MjModel, frame_skip: int, observer: Callable[[mujoco.MjModel], Observer], obs_dim: int,
        low: Any, high: Any, name: str = "robot", layout: Layout | None = None,
        make_env: Callable[[], Any] | None = None,
    ) -> None:  # fmt: skip
        if not isinstance(model, mujoco.MjModel):
            raise ControllerError(f"a robot's model must be a mujoco.MjModel, got {type(model).__name__}")
        if isinstance(frame_skip, bool) or not isinstance(frame_skip, int | np.integer) or frame_skip < 1:
            raise ControllerError(f"a robot's frame_skip must be a whole number >= 1, got {frame_skip!r}")
        self.model = copy.deepcopy(model)
        self.frame_skip = int(frame_skip)
        self.name = name
        self.nq, self.nv, self.na, self.nu = int(model.nq), int(model.nv), int(model.na), int(model.nu)
        self.state_dim = self.nq + self.nv + self.na
        self.obs_dim = int(obs_dim)
        self.action_dim = self.nu
        lo, hi = np.asarray(low, float).ravel(), np.asarray(high, float).ravel()
        if lo.shape != (self.nu,) or hi.shape != (self.nu,):
            raise ControllerError(f"{name}: the actuator range needs {self.nu} bounds, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ControllerError(f"{name}: the actuator range must be finite with low < high, got {lo} and {hi}")
        self.low, self.high = lo, hi
        self._observer = observer
        self.make_env = make_env
        self.layout = layout if layout is None else self._checked_layout(layout)
        self.cache: dict[Any, Any] = {}
        """What is computed once per robot and policy (the tracking weights)."""

    # -- building ---------------------------------------------------------------------------

    @classmethod
    def from_env(cls, env: Any) -> Robot:
        """The robot of a Gymnasium MuJoCo environment, a dm_control environment, or an
        environment from :func:`dimctrl.make_env` (its wrappers are looked through).

        The nominal model is read again from the environment's model file (a Gymnasium task)
        or built again by the suite (a dm_control task), so changes made to the running
        environment's model (a scenario's) are not taken for the nominal robot.

        Raises
        ------
        ControllerError
            For an environment with no MuJoCo model behind it.
        """
        from dimctrl.envs.dmc import DMCEnv

        inner = getattr(env, "unwrapped", env)
        if isinstance(inner, DMCEnv):
            return _from_dm_control(inner._env, inner.env_id, reload=(inner.domain, inner.task))
        if hasattr(inner, "physics") and hasattr(inner, "task"):  # a dm_control Environment
            return _from_dm_control(inner, type(inner.task).__name__, reload=None)
        model, data = getattr(inner, "model", None), getattr(inner, "data", None)
        if isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData) and hasattr(inner, "_get_obs"):
            return _from_gymnasium(env, inner)
        raise ControllerError(
            f"{type(inner).__name__} is not a MuJoCo environment dimctrl can read (a Gymnasium MuJoCo env, "
            "a dm_control environment); describe the robot with Robot.from_mjcf(path, observe=...)"
        )

    @classmethod
    def from_env_id(cls, env_id: str) -> Robot:
        """The nominal robot of a Gymnasium id or ``dmc:DOMAIN-TASK`` (built once per process;
        each caller gets its own copy of the model through the simulators)."""
        return _robot_of_id(env_id)

    @classmethod
    def from_mjcf(
        cls, path: str | os.PathLike[str], observe: ObserveFn, *, frame_skip: int = 1,
        low: Any = None, high: Any = None, name: str | None = None,
    ) -> Robot:  # fmt: skip
        """A robot from an MJCF file and the user's observation function.

        Parameters
        ----------
        path : path
            The MJCF (XML) file.
        observe : callable
            ``observe(model, data) -> obs`` of a forward-computed ``data`` (it may read
            ``qpos``, ``qvel``, ``xpos``, ``sensordata``, ...).
        frame_skip : int
            Physics steps (of the model's ``timestep``) per control step.
        low, high : array_like, optional
            The actuator range; by default the model's ``ctrlrange`` (each actuator must then
            be ``ctrllimited``).

        Raises
        ------
        ControllerError
            For a file MuJoCo cannot load, an actuator without a range, or an observation
            function that fails or returns a non-finite vector.
        """
        file = Path(path)
        try:
            model = mujoco.MjModel.from_xml_path(str(file))
        except (ValueError, OSError) as exc:
            raise ControllerError(f"{file}: MuJoCo could not load it: {exc}") from exc
        if model.nu == 0:
            raise ControllerError(f"{file}: the model has no actuators to control")
        if low is None or high is None:
            limited = np.asarray(model.actuator_ctrllimited, bool)
            if not np.all(limited):
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in np.flatnonzero(~limited)]
                raise ControllerError(f"{file}: actuators {names} have no ctrlrange; give low= and high=")
            low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]

        def observer(m: mujoco.MjModel) -> Observer:
            d = mujoco.MjData(m)
            return Observer(m, d, lambda: observe(m, d), post_constraint=False)

        probe = observer(copy.deepcopy(model))
        try:
            obs = probe.observe(_reference_state(probe.model, probe.data))
        except Exception as exc:
            raise ControllerError(f"{file}: the observation function failed: {type(exc).__name__}: {exc}") from exc
        if obs.size == 0 or not np.all(np.isfinite(obs)):
            raise ControllerError(f"{file}: the observation function returned {obs!r} (want a finite vector)")
        return cls(model, frame_skip, observer, obs.size, low, high, name or file.stem)

    # -- the state -------------------------------------------------------------------------

    def observer(self, model: mujoco.MjModel) -> Observer:
        """The observation code bound to a new private ``MjData`` of ``model`` (a copy of the
        nominal model owned by the caller)."""
        return self._observer(model)

    def state_of_data(self, data: mujoco.MjData) -> np.ndarray:
        """The state ``[qpos, qvel, act]`` of a robot's ``MjData``."""
        return np.concatenate([data.qpos, data.qvel, data.act]).astype(float)

    def nominal_env(self) -> Any:
        """A fresh environment of the nominal robot (for collecting its closed loop's data).

        Raises
        ------
        ControllerError
            Where the robot was built without one (from an MJCF file).
        """
        if self.make_env is None:
            raise ControllerError(f"{self.name} was built without an environment; this needs one (Robot.from_env)")
        return self.make_env()

    def measure(self, env: Any, obs: np.ndarray) -> np.ndarray:
        """The state ``(nx,)`` of a simulated robot ``env`` showing ``obs``: the layout's state
        of the observation where the robot has a layout, else the state of the env's ``MjData``
        (the measure of :func:`dimctrl.rollout.transitions`)."""
        if self.layout is not None:
            return self.state_of_obs(obs)[0]
        from dimctrl.envs import mujoco_handles

        return self.state_of_data(mujoco_handles(env)[1])

    def as_state(self, state: Any) -> np.ndarray:
        """A state ``(nx,)`` from what a robot gives: an array ``[qpos, qvel, act]`` (``act``
        may be left out: its nominal start, 0), an ``MjData``, a ``(model, data)`` pair
        (:func:`dimctrl.mujoco_handles`) or an environment.

        Raises
        ------
        ControllerError
            For a state of the wrong length, or one with NaN or infinite entries.
        """
        if isinstance(state, mujoco.MjData):
            x = self.state_of_data(state)
        elif isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], mujoco.MjData):
            x = self.state_of_data(state[1])
        elif hasattr(state, "unwrapped") and isinstance(getattr(state.unwrapped, "data", None), mujoco.MjData):
            x = self.state_of_data(state.unwrapped.data)
        else:
            try:
                x = np.asarray(state, float).ravel()
            except (TypeError, ValueError) as exc:
                raise ControllerError(f"{self.name}: a state is an array [qpos, qvel, act], got {state!r}") from exc
            if x.size == self.nq + self.nv and self.na > 0:
                x = np.concatenate([x, np.zeros(self.na)])
        if x.shape != (self.state_dim,):
            raise ControllerError(
                f"{self.name}: a state is [qpos, qvel{', act' if self.na else ''}] of length {self.state_dim} "
                f"(nq={self.nq}, nv={self.nv}, na={self.na}), got {x.size} numbers"
            )
        if not np.all(np.isfinite(x)):
            raise ControllerError(f"{self.name}: the state has NaN or infinite entries: {x}")
        return x

    def state_of_obs(self, obs: np.ndarray) -> np.ndarray:
        """``(B, nx)`` states of ``(B, n)`` observations, where a layout gives them.

        Raises
        ------
        ControllerError
            Where the observation does not determine the state: the robot must give it.
        """
        if self.layout is None:
            raise ControllerError(
                f"{self.name}: its observation does not determine its state; give the measured state with each "
                "observation: compute(obs, state=...) with an array [qpos, qvel], the robot's MjData, or "
                "dimctrl.mujoco_handles(env) in a simulation"
            )
        q, v = self.layout.to_state(np.atleast_2d(obs))
        return np.concatenate([q, v], 1)

    def reference_state(self) -> np.ndarray:
        """The model's reference state: its first keyframe, else ``qpos0`` at rest."""
        data = mujoco.MjData(self.model)
        return _reference_state(self.model, data)

    # -- internals -------------------------------------------------------------------------

    def _checked_layout(self, layout: Layout) -> Layout | None:
        """``layout`` where it reproduces the environment's own observation (at a perturbed
        reference state, velocities included), else None (the generic path)."""
        observer = self._observer(copy.deepcopy(self.model))
        x = self.reference_state() + 0.01 * np.sin(np.arange(self.state_dim) + 1.0)
        own = observer.observe(x)
        q, v = x[None, : self.nq], x[None, self.nq : self.nq + self.nv]
        fast = layout.to_obs(q, v)[0]
        if fast.shape != own.shape or np.max(np.abs(fast - own)) > LAYOUT_TOLERANCE:
            return None
        return layout

    def __repr__(self) -> str:
        path = "layout" if self.layout is not None else "the environment's observation code"
        return (
            f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, na={self.na}, nu={self.nu}, "
            f"obs_dim={self.obs_dim}, frame_skip={self.frame_skip}, observation by {path})"
        )


def _reference_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    if model.nkey > 0:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    else:
        mujoco.mj_resetData(model, data)
    return np.concatenate([data.qpos, data.qvel, data.act]).astype(float)


def _reads_contact_forces(inner: Any) -> bool:
    """Whether a Gymnasium task's observation holds ``cfrc_ext`` (Humanoid's, Ant's with
    contact forces): these are computed after the forward pass."""
    return bool(
        getattr(inner, "_include_cfrc_ext_in_observation", False) or getattr(inner, "_use_contact_forces", False)
    )


def _from_gymnasium(env: Any, inner: Any) -> Robot:
    live: mujoco.MjModel = inner.model
    model = live
    fullpath = getattr(inner, "fullpath", None)
    if isinstance(fullpath, str) and os.path.exists(fullpath):
        fresh = mujoco.MjModel.from_xml_path(fullpath)
        if (fresh.nq, fresh.nv, fresh.nu, fresh.na) == (live.nq, live.nv, live.nu, live.na):
            fresh.opt.timestep = live.opt.timestep
            model = fresh  # the file's: the nominal robot, whatever was done to the live model
    post = _reads_contact_forces(inner)

    def observer(m: mujoco.MjModel) -> Observer:
        d = mujoco.MjData(m)
        private = copy.copy(inner)  # the environment's own observation code, on private model and data
        private.model, private.data = m, d
        return Observer(m, d, private._get_obs, post_constraint=post)

    spec = getattr(inner, "spec", None) or getattr(env, "spec", None)
    env_id = str(spec.id) if spec is not None else type(inner).__name__
    kwargs = dict(getattr(spec, "kwargs", {}) or {}) if spec is not None else {}
    kwargs.pop("max_episode_steps", None)

    def make_env() -> Any:
        import gymnasium as gym

        return gym.make(env_id, **kwargs)

    space = inner.action_space
    layout = LAYOUTS[env_id]() if env_id in LAYOUTS and not kwargs else None
    return Robot(
        model, int(inner.frame_skip), observer, int(np.prod(inner.observation_space.shape)), space.low, space.high,
        env_id, layout, make_env if spec is not None else None,
    )  # fmt: skip


def _from_dm_control(suite_env: Any, name: str, reload: tuple[str, str] | None) -> Robot:
    from dm_control.mujoco import wrapper

    if reload is not None:  # the nominal robot, whatever was done to the running one
        from dm_control import suite

        suite_env = suite.load(*reload)
    physics, task = suite_env.physics, suite_env.task
    keys = list(suite_env.observation_spec())
    physics_type = type(physics)

    def observer(m: mujoco.MjModel) -> Observer:
        private = physics_type.from_model(wrapper.MjModel(m))  # the task's physics class, on a private copy

        def read() -> np.ndarray:
            obs = task.get_observation(private)
            return np.concatenate([np.asarray(obs[k], float).ravel() for k in keys])

        return Observer(m, private.data.ptr, read, post_constraint=False)

    spec = suite_env.action_spec()
    size = int(sum(int(np.prod(s.shape)) for s in suite_env.observation_spec().values()))
    env_id = f"dmc:{reload[0]}-{reload[1]}" if reload is not None else name

    def make_env() -> Any:
        from dimctrl.envs.dmc import DMCEnv

        return DMCEnv(env_id)

    frame_skip = int(getattr(suite_env, "_n_sub_steps", round(suite_env.control_timestep() / physics.timestep())))
    return Robot(
        physics.model.ptr, frame_skip, observer, size, spec.minimum, spec.maximum, env_id, None,
        make_env if reload is not None else None,
    )  # fmt: skip


@functools.cache
def _robot_of_id(env_id: str) -> Robot:
    from dimctrl.envs import make_env

    env = make_env(env_id)
    try:
        return Robot.from_env(env)
    finally:
        env.close()
