r"""The horizon residual: track the nominal closed loop over a horizon on the real robot.

Each control step, from the measured observation :math:`s_k`:

1. **Identify** from the last step (:math:`x_{k-1}`, the applied :math:`a_{k-1}`, and
   :math:`x_k`): scales :math:`\theta` of the physical parameters of a private copy of the
   simulator, the predictor :math:`\hat f_\theta` (gears, i.e. the input gains, damping,
   armature, masses, friction; :class:`~dimctrl.estimators.physics_id.PhysicsIdentifier`);
   one scale per quantity by default; optionally a correction :math:`\Theta [x; a; 1]` of
   what they leave
   (:class:`~dimctrl.estimators.correction.TwinCorrection`, off by default). On Hopper only
   the innovation gate (and the delay bank) judge the step here; the sensitivities, the
   update and the model selection run after the action is sent, on a worker thread while the
   robot moves, and the next call waits for them (``ResidualConfig.deferred_learning``): the
   plan then uses the estimate learned up to the step before.
2. **Reference**: the nominal closed loop :math:`r_0 = x_k`, :math:`r_{j+1} = f(r_j, \pi(r_j))`,
   the nominal simulator rolled :math:`H` steps with the pretrained policy in the loop.
3. **Prediction**: the real robot's closed loop without residual,
   :math:`\bar x_0 = x_k`, :math:`\bar x_{j+1} = \hat f_\theta(\bar x_j, \bar a_j)`,
   :math:`\bar a_j = \pi(\bar x_j)`.
4. **Linearise** along it: the closed-loop Jacobian
   :math:`A_j = \partial \hat f_\theta(x, \pi(x)) / \partial x` (forward differences through
   the simulator, the policy's feedback included; at the first point and held over the
   horizon, or at every point) and the input matrix :math:`B_j = \partial \hat f_\theta / \partial a`
   (forward differences), and from the same probes the policy's Jacobian
   :math:`F_j = \partial \pi / \partial x` (for the constraints on the applied action).
5. **Solve** for the residual sequence that brings the prediction onto the reference
   (:mod:`~dimctrl.controllers.solvers`: MPC with the applied actions inside the actuator
   range and an optional slew limit, solved exactly where the unconstrained optimum keeps
   them or by DAQP's active-set method, else by OSQP; where none of them solves, the LQR
   plan or, while a contact-free robot's identification is young, no residual
   (``ResidualConfig.fallback``); or the time-varying Riccati recursion with the range
   handled by clamping); apply
   :math:`a_k = \mathrm{clip}(\pi(s_k) + u_0)`. For the next two steps at most the plan is
   kept while the robot goes where it predicted (``ResidualConfig.replan``): the pretrained
   action at the measured state plus the plan's next residual, corrected by the plan's
   time-varying LQR gain for the state's distance from the prediction
   (``ResidualConfig.replan_feedback``).

With a known action delay of :math:`d` steps (:class:`~dimctrl.controllers.facts.RobotFacts`)
the measured state is first rolled through the :math:`d` actions sent but not yet applied,
and everything above acts on that predicted state. With the robot's sensor noise given
(the same facts) the measured state is first filtered
(:class:`~dimctrl.estimators.state_filter.StateFilter`, the identified predictor as its
model). With ``ResidualConfig(twin="learned")`` a learned
:class:`~dimctrl.models.state_twin.StateTwin` takes the simulator's place
(:class:`~dimctrl.robot.learned_simulator.LearnedSimulator`).

An **incremental policy** (:mod:`dimctrl.envs.incremental`, :math:`p_j = \mathrm{clip}(p_{j-1} +
\Delta(x_j, p_{j-1}))`) is fed its own previous output :math:`p_{j-1}`, so that it runs as on the
nominal robot and the residual is added on top, as for an absolute policy. (Fed the applied
action instead, the policy carries the residual into the reference: on InvertedDoublePendulum
with the motor at 0.3 the reference then started from three times the nominal torque and the
oracle lost the pendulum within 15 steps.) The closed loop's state is :math:`z = (x, p)`: its
Jacobian carries the policy's feedback on both parts, its input matrix is :math:`[B; 0]`, and
the tracking weight is 0 on :math:`p`.

The paper's one-step error model :math:`e_{k+1} = e_k + L\,\Delta a_e` is the special case
:math:`H = 1`, :math:`A = I` without policy feedback (see
:class:`~dimctrl.baselines.one_step.OneStepController`, ``error_model="paper"``).

The parts: :class:`~dimctrl.controllers.model.RobotModel` (the nominal simulator, the
identified predictor and their estimators: steps 1 and 3's model),
:class:`~dimctrl.controllers.closed_loop.ClosedLoop` (steps 2-5),
:mod:`~dimctrl.controllers.tracking` (the tracking weights) and
:class:`~dimctrl.controllers.facts.RobotFacts` (what the robot's datasheet says).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from dimctrl.controllers.closed_loop import ClosedLoop
from dimctrl.controllers.config import ResidualConfig
from dimctrl.controllers.diagnostics import ResidualDiagnostics, ResidualState, timings_us
from dimctrl.controllers.facts import RobotFacts
from dimctrl.controllers.limits import check_range
from dimctrl.controllers.model import RobotModel
from dimctrl.controllers.supervisor import Supervisor
from dimctrl.controllers.tracking import state_scale, tracking_weights
from dimctrl.errors import ControllerError, refuse_copy
from dimctrl.frozen import FrozenMLP
from dimctrl.observations import check_single_observation
from dimctrl.threads import on_one_blas_thread

_KEEP = "keep what it identified with identification_state() and give it to a new one's load_identification()"
__all__ = ["ResidualConfig", "ResidualController", "ResidualDiagnostics", "ResidualState", "RobotFacts", "state_scale"]


class ResidualController:
    """Pretrained policy + horizon residual on the real robot; ``reset``/``compute``.

    The reference, the prediction and the residual's tracking problem live in the robot's
    state ``x = [qpos, qvel, act]`` (angles as angles, velocities unclipped); the policy sees
    the observation of each state.

    Parameters
    ----------
    robot : Robot, environment or str
        The robot (:class:`~dimctrl.robot.Robot`), a MuJoCo environment it is read from
        (:meth:`Robot.from_env`), or an environment id.
    policy : callable, Policy, Stable-Baselines3 model or str
        The pretrained policy (:func:`~dimctrl.policies.as_policy`).
    config : ResidualConfig
        Horizon, solver, identification.
    facts : RobotFacts, optional
        The robot's action delay, actuator limits and sensor noise (default: as simulated).
    seed : int
        Seed of the nominal run that sets the tracking weights (once per robot and policy).
    state_twin : StateTwin, optional
        The learned twin, required with ``config.twin == "learned"``.
    value : ValueFunction, optional
        The policy's value on the nominal robot, required with ``config.terminal_value > 0``.
    true_model : mujoco.MjModel, optional
        The ceiling: predict with the real robot's model instead of identifying one.
    """

    def __init__(
        self, robot: Any, policy: Any, config: ResidualConfig | None = None, facts: RobotFacts | None = None, *,
        seed: int = 0, state_twin: Any = None, value: Any = None, true_model: Any = None,
    ) -> None:  # fmt: skip
        from dimctrl.policies import as_policy
        from dimctrl.robot import Robot

        self.config = cfg = config or ResidualConfig()
        robot = Robot.from_env_id(robot) if isinstance(robot, str) else robot
        self.robot = robot = robot if isinstance(robot, Robot) else Robot.from_env(robot)
        self.env_id, self.seed = self.robot.name, seed
        self.n, self.m, self.nx = self.robot.obs_dim, self.robot.action_dim, self.robot.state_dim
        self.policy = as_policy(policy, self.robot)
        self._model = RobotModel(self.robot, cfg, seed, state_twin, true_model)
        self.nominal, fitted = self._model.nominal, None
        if cfg.terminal_value > 0:
            if value is None or value.env_id != self.env_id:
                raise ControllerError(f"terminal_value needs the policy's value for {self.env_id} (dimctrl fit-value)")
            fitted = FrozenMLP(value.folded(), np.float64)
        self.loop = ClosedLoop(self.policy, self._model, cfg, fitted)
        self.incremental = self.loop.incremental
        if self.incremental and fitted is not None:
            raise ControllerError("terminal_value needs an absolute policy (the value takes no previous action)")
        # The policy's range must lie within the robot's (an artifact's bounds checked against the task's).
        spec = getattr(self.policy, "_low", self.robot.low), getattr(self.policy, "_high", self.robot.high)
        self.policy_low, self.policy_high = check_range(*spec, self.m, (robot.low, robot.high), "policy's action range")
        self.state, self.supervisor = ResidualState(), Supervisor(cfg.supervisor)
        self.set_facts(facts or RobotFacts())
        self.diagnostics: ResidualDiagnostics | None = None

    @classmethod
    def from_env(cls, env: Any, policy: Any, config: ResidualConfig | None = None, **kwargs: Any) -> ResidualController:
        """The controller for the robot behind a MuJoCo environment (:meth:`Robot.from_env`)."""
        return cls(env, policy, config, **kwargs)

    @classmethod
    def from_artifact(
        cls, path: Any, mode: str | None = None, env_id: str | None = None, config: ResidualConfig | None = None,
        facts: RobotFacts | None = None, ceiling: bool = False,
    ) -> ResidualController:  # fmt: skip
        """Build from a dimctrl policy artifact (a path, a run folder or a shipped policy's
        name) for ``env_id`` (default: the artifact's); ``mode`` (lqr, mpc, none, gain)
        overrides ``config.mode``; ``ceiling``: predict with the true robot's model (the
        nominal one until :meth:`set_true_model`). With ``config.twin == "learned"`` the
        artifact must carry a state twin (``dimctrl fit-twin``), with
        ``config.terminal_value > 0`` the policy's value (``dimctrl fit-value``)."""
        from dimctrl.artifacts import load_policy, load_state_twin, load_value
        from dimctrl.robot import Robot

        policy = load_policy(path, env_id=env_id)
        cfg = config or ResidualConfig()
        cfg = cfg if mode is None else replace(cfg, mode=mode)  # type: ignore[arg-type]
        twin = load_state_twin(path, policy.env_id) if cfg.twin == "learned" else None
        value = load_value(path, policy.env_id) if cfg.terminal_value > 0 else None
        robot = Robot.from_env_id(policy.env_id)
        return cls(robot, policy, cfg, facts, state_twin=twin, value=value, true_model=robot.model if ceiling else None)

    # -- the robot -------------------------------------------------------------------------

    def set_facts(self, facts: RobotFacts) -> None:
        """The robot's facts from now on (a new delay at once, the actions in flight kept).

        Raises
        ------
        ControllerError
            For facts that do not fit the robot (see :meth:`RobotFacts.resolve`); the facts
            in force stay as they were.
        """
        if not isinstance(facts, RobotFacts):
            raise ControllerError(f"the robot's facts are a RobotFacts, got {type(facts).__name__}")
        self._model.settle()
        within = (self.policy_low, self.policy_high)
        act, delay, var = facts.resolve(self.m, self.n, within, self.config.slew, self.nominal.has_layout)
        self.facts, self.actuators, self.delay, self._sensor_var = facts, act, delay, var
        self._model.delays.reset(prior=delay, keep=False)  # the told delay: where identification starts
        self.state.hold(delay, act.rest)
        self.low, self.high, self.slew = act.low, act.high, act.slew
        self.loop.set_actuators(act)

    def set_true_model(self, model: Any) -> None:
        """The ceiling's robot from now on (a controller built with ``true_model``)."""
        self._model.set_true_model(model)

    @property
    def predictor(self) -> Any:
        """The simulator (or learned twin) that predicts the robot."""
        return self._model.predictor

    @property
    def gain(self) -> np.ndarray:
        """The actuator gains the predictor uses (the identified gear scales, or 1)."""
        return self._ready().gain

    @property
    def wants_state(self) -> bool:
        """Whether ``compute`` needs the robot's measured state (no layout reads it from ``obs``)."""
        return not self.nominal.has_layout

    def identification_state(self) -> dict[str, Any]:
        """What the controller learned of the robot and the actions in flight, as one state."""
        return {**self._ready().state_dict(), **self.state.saved()}

    def load_identification(self, state: dict[str, Any]) -> None:
        """Restore an :meth:`identification_state` (of a controller for the same robot)."""
        self._ready().load_state_dict(state)
        self.delay = self._model.delays.delay
        self.state.restore(state, self.m, (self.low, self.high), self.delay)

    @property
    def model(self) -> RobotModel:
        """What the controller knows of the robot, built on the tracking weights at first use."""
        return self._ready()

    def settle(self) -> float | None:
        """Wait for the identification still learning from the last step, where learning is
        deferred (``ResidualConfig.deferred_learning``: it runs on a worker thread after
        :meth:`compute` has returned the action, while the robot moves); an error it raised is
        raised here. Every method that uses what the controller learned waits for it first, so
        a control loop need not call this; a loop that times its calls may, between them.
        Returns how long the learning took, in µs (None: none was in flight)."""
        return self._model.settle()

    @on_one_blas_thread  # the tracking weights' nominal run
    def _ready(self) -> RobotModel:
        self._model.settle()
        if not self._model.ready:
            scale, weight, contacts = tracking_weights(self.nominal, self.policy, self.seed)
            self._model.prepare(scale, weight, contacts)
            self.loop.prepare(weight, self.seed)
        return self._model

    # -- the protocol ----------------------------------------------------------------------

    def reset(self, obs: Any, state: Any = None, keep_identification: bool = True) -> None:
        """Start an episode at ``obs`` (and the robot's measured ``state``, where it gives one:
        see :meth:`compute`); the identification is kept unless asked otherwise."""
        check_single_observation(obs, self.n, "ResidualController")
        if state is not None:
            self.robot.as_state(state)
        prepared = self._model.ready
        self._ready().reset(keep_identification or not prepared)
        self.delay = self._model.delays.delay
        self.state = ResidualState()
        self.state.hold(self.delay, self.actuators.rest)
        self.loop.reset()
        self.supervisor.reset()

    @on_one_blas_thread  # small products: a second BLAS thread costs more than it gives
    def compute(self, obs: Any, state: Any = None) -> np.ndarray:
        """The action for observation ``obs``: the pretrained one plus the horizon residual.

        ``state`` is the robot's measured state ``[qpos, qvel, act]`` (an array, its ``MjData``
        or ``dimctrl.mujoco_handles(env)``), needed where the observation does not determine it
        (every robot but the four with a layout; else read from ``obs`` unless given).

        Raises
        ------
        ControllerError
            Where the state is needed and not given, or is malformed.
        """
        s = check_single_observation(obs, self.n, "ResidualController")
        model, loop, cfg, st = self._ready(), self.loop, self.config, self.state
        start = time.perf_counter()
        measured, s, gated = model.measure(st, s, state, self.actuators.rest, self._sensor_var)
        try:
            self.delay = model.delays.delay
            x = measured
            for a in st.pending:  # where the robot will be when this action reaches it
                x = model.step(x, a)
            if st.pending:
                s = self.nominal.obs_of(x)[0]
            t_id = time.perf_counter()
            err = model.tracking_error(measured, st.expected)
            clipped, acted = self.diagnostics is not None and self.diagnostics.clipped, (measured, err)
            weight = self.supervisor.update(err, None, None, clipped) if cfg.mode in ("lqr", "mpc") else 1.0
            if cfg.mode == "gain" or weight <= 0.0:  # the plain gain correction
                prev = loop.previous(st)[None] if self.incremental else None
                pretrained = loop.policy_actions(s[None], prev)[0]
                st.policy_output = pretrained if self.incremental else None
                command, expected, fallback, times = pretrained / model.gain, None, False, list[float]()
                status = "gain" if cfg.mode == "gain" else "supervised"
            else:
                filtered = self._sensor_var is not None
                pretrained, u0, ref1, status, fallback, times = loop.plan_step(st, self.actuators, x, s, filtered)
                expected = ref1 if len(st.pending) == 0 else None
                command = self.supervisor.blend(pretrained + u0, pretrained / model.gain)  # the gain correction's
            return self._send(pretrained, command, acted, expected, status, fallback, gated, [start, t_id, *times])
        finally:  # where it is deferred, the learning from this step runs while the robot moves (on an error too)
            model.start_learning()

    act = compute

    def _send(
        self, pretrained: np.ndarray, command: np.ndarray, acted: tuple[np.ndarray, float],
        expected: np.ndarray | None, status: str, fallback: bool, gated: bool, times: list[float],
    ) -> np.ndarray:  # fmt: skip
        """Apply the actuators to ``command`` (a finite action in any case), keep the step's
        state for the next and record the diagnostics; ``acted``: the state acted on and its
        tracking error."""
        st, (measured, err) = self.state, acted
        action = self.actuators(command[None], st.last_action)[0]
        clipped = bool((np.abs(action - command) > 1e-12).any())
        if not np.isfinite(action).all():  # never emit NaN: the pretrained action, else the last one sent
            action = self.actuators.safe((pretrained, st.last_action), st.last_action)
            status, fallback = "non-finite", True
        st.pending.append(action)
        st.applied = st.pending.pop(0)
        st.sent = [*st.sent[-self.config.delay.max_delay :], action]
        st.last_state, st.last_action, st.expected = measured, action, expected
        st.steps += 1
        gains, mode, sup = self.model.gain, self.config.mode, self.supervisor
        self.diagnostics = ResidualDiagnostics(
            action - pretrained, gains, err, mode, status, fallback, clipped, timings_us(times), gated, sup.weight,
            sup.reason,
        )  # fmt: skip
        return action

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise refuse_copy("ResidualController", _KEEP)
