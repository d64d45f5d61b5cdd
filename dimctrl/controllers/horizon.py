r"""The horizon residual: track the nominal closed loop over a horizon on the real robot.

Each control step, from the measured observation :math:`s_k`:

1. **Identify** from the last step (:math:`x_{k-1}`, the applied :math:`a_{k-1}`, and
   :math:`x_k`): scales :math:`\theta` of the physical parameters of a private copy of the
   simulator, the predictor :math:`\hat f_\theta` (gears, i.e. the input gains, damping,
   armature, masses, friction; :class:`~dimctrl.controllers.physics_id.PhysicsIdentifier`);
   one scale per quantity by default; optionally a correction :math:`\Theta [x; a; 1]` of
   what they leave
   (:class:`~dimctrl.controllers.correction.TwinCorrection`, off by default).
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
   (:mod:`~dimctrl.controllers.horizon_solvers`: OSQP MPC with the applied actions inside the
   actuator range and an optional slew limit, falling back to the LQR plan unless OSQP
   reports "solved"; or the time-varying Riccati recursion with the range handled by
   clamping); apply :math:`a_k = \mathrm{clip}(\pi(s_k) + u_0)`.

With a known action delay of :math:`d` steps (:meth:`ResidualController.set_action_delay`)
the measured state is first rolled through the :math:`d` actions sent but not yet applied,
and everything above acts on that predicted state. With the robot's sensor noise given
(:meth:`ResidualController.set_sensor_noise`) the measured state is first filtered
(:class:`~dimctrl.controllers.state_filter.StateFilter`, the identified predictor as its
model). With ``ResidualConfig(twin="learned")`` a learned
:class:`~dimctrl.models.state_twin.StateTwin` takes the simulator's place
(:class:`~dimctrl.controllers.learned_simulator.LearnedSimulator`).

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
:class:`~dimctrl.controllers.one_step.OneStepController`, ``error_model="paper"``).
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from dimctrl.config import check_types
from dimctrl.controllers.adaptation import AdaptationConfig, NetworkAdaptation
from dimctrl.controllers.correction import CorrectionConfig, TwinCorrection
from dimctrl.controllers.frozen import FrozenMLP
from dimctrl.controllers.horizon_solvers import HorizonMPC, plan_clamped_lqr
from dimctrl.controllers.learned_simulator import InputGains, LearnedSimulator, gain_parameters
from dimctrl.controllers.limits import check_range, check_slew
from dimctrl.controllers.lqr import ControllerError
from dimctrl.controllers.physics_id import PhysicalModel, PhysicsConfig, PhysicsIdentifier, parameters_of
from dimctrl.controllers.state_filter import StateFilter
from dimctrl.controllers.twin import CONSTANT_SCALE
from dimctrl.envs.wrappers import actuate
from dimctrl.errors import refuse_copy
from dimctrl.observations import check_single_observation
from dimctrl.robot.simulator import BatchSimulator
from dimctrl.scenarios import MAX_DELAY

_PREPARED = frozenset({"scale", "weight", "Q", "R", "physical", "identifier", "_gears", "correction", "filter"})
"""The controller's attributes that :meth:`ResidualController._prepare` builds."""


@dataclass(frozen=True)
class ResidualConfig:
    """Settings of the horizon residual."""

    mode: Literal["lqr", "mpc", "none", "gain"] = "mpc"
    """mpc (OSQP, the actuator range and slew as constraints), lqr (time-varying Riccati, the
    range by clamping), none (the pretrained policy) or gain (the plain gain correction: the
    pretrained action divided by the identified actuator gains, no horizon)."""
    horizon: int = 10
    """Steps of the reference and the prediction."""
    effort: float = 0.01
    """Weight of the residual (per actuator, relative to a normalised tracking error of 1)."""
    linearize: Literal["first", "each"] = "first"
    """State Jacobian at the first predicted point, held over the horizon, or at every point."""
    fd_step: float = 1e-4
    """Finite-difference step of the state Jacobian (observation units)."""
    feedforward: bool = False
    """Predict the real closed loop with the policy's actions divided by the robot's input gain
    (per actuator, its input matrix projected on the nominal one, from the last step's
    linearisation), so the residual corrects what is left. Measured on InvertedDoublePendulum
    (MPC, seeds 0-5, identification kept): with the motor at 2x, where the predicted closed
    loop without it oscillates away within the horizon, the oracle held 3 of 3 episodes with
    it and none without (as with ``linearize="each"``; strides of 3 and 5 did not), the
    identified predictor 3 of 4; with 20x damping, whose input response is not a gain, it
    lost one more episode (4 of 6 held against 5)."""
    slew: float | None = None
    """MPC: largest change of the applied action per step, as a share of the actuator range."""
    time_limit: float = 0.005
    """MPC: seconds per OSQP solve; past it the LQR plan is used. Where it binds, the result
    depends on how busy the machine is: about 1% of Hopper's solves need 2-18 ms, and its
    evaluation cells moved by up to 0.4 between runs of the same code. For reproducible
    evaluation set it high and bound the work by ``max_iter`` instead."""
    max_iter: int = 4000
    """MPC: most OSQP iterations per solve (then the LQR plan), a bound that does not depend on
    the machine's speed."""
    twin: Literal["simulator", "learned"] = "simulator"
    """What the reference and the prediction are rolled through: the nominal MuJoCo simulator
    with its physical parameters identified (default), or a learned
    :class:`~dimctrl.models.state_twin.StateTwin` (for a robot whose simulator is not at hand
    at run time) with its input gains identified; turn on ``correction`` with it, it is what
    models a damping or mass change there."""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    """The physical parameters of the predictor (gears, damping, armature, masses, friction)."""
    correction: CorrectionConfig = field(default_factory=CorrectionConfig)
    """The twin correction linear in [s, a, 1]."""
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    """With ``twin="learned"``: gradient steps of the twin's network on the robot's recent
    transitions (:mod:`~dimctrl.controllers.adaptation`), the alternative to the structured
    identification (turn ``physics`` off with it)."""
    process_std: float = 0.01
    """The Kalman filter's least model error per step, in typical one-step changes (above it the
    error is estimated from the innovations); the filter runs once the robot's sensor noise is
    given (:meth:`ResidualController.set_sensor_noise`). With the error fixed at this value
    (no estimate) InvertedDoublePendulum with sensor noise 0.05 recovered 0.56 at 0.003, 0.60
    at 0.01 and 0.32 at 0.03 (seeds 0-9, the filtered pretrained policy; 0.00 unfiltered), but
    Hopper with noise 0.2 -0.34 at 0.01, 0.20 at 0.1, 0.99 at 0.3: its predicted steps through
    a contact are far less exact."""
    process_forgetting: float = 0.95
    """Memory of the filter's model-error estimate (covariance matching of its innovations),
    ``1 / (1 - process_forgetting)`` steps. Measured over seeds 0-19 (filtered pretrained
    policy): 0.95 gave InvertedDoublePendulum 0.51 and Hopper 0.55, 0.99 0.49 and -0.16."""
    correction_reset: float = 0.05
    """Restart the correction when an identified scale in use moves by more than this share
    (the correction fitted on top of the old parameters would count the change twice)."""
    terminal_value: float = 0.0
    """A task-aware objective beside the tracking: this weight times the pretrained policy's
    value (:class:`~dimctrl.models.value.ValueFunction`, its return on the nominal robot;
    ``dimctrl fit-value``) at the predicted last state is subtracted from the cost, to first
    order (its gradient as a linear term). 0: tracking alone."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.twin not in ("simulator", "learned"):
            raise ValueError(f"config field 'twin' must be simulator or learned, got {self.twin!r}")
        if self.adaptation.enabled and self.twin != "learned":
            raise ValueError("config field 'adaptation' adapts the learned twin's network: it needs twin='learned'")
        if self.mode not in ("lqr", "mpc", "none", "gain"):
            raise ValueError(f"config field 'mode' must be lqr, mpc, none or gain, got {self.mode!r}")
        if self.horizon < 1 or self.max_iter < 1:
            raise ValueError("config fields 'horizon' and 'max_iter' must be >= 1")
        if not (np.isfinite(self.terminal_value) and self.terminal_value >= 0):
            raise ValueError(f"config field 'terminal_value' must be >= 0, got {self.terminal_value}")
        if self.effort <= 0 or self.fd_step <= 0 or self.time_limit <= 0 or self.process_std <= 0:
            raise ValueError("config fields 'effort', 'fd_step', 'time_limit' and 'process_std' must be positive")
        if self.linearize not in ("first", "each"):
            raise ValueError(f"config field 'linearize' must be first or each, got {self.linearize!r}")
        if self.slew is not None and not 0 < self.slew <= 2:
            raise ValueError("config field 'slew' must be in (0, 2] (share of the actuator range)")
        if not 0 < self.process_forgetting < 1:
            raise ValueError(f"config field 'process_forgetting' must be in (0, 1), got {self.process_forgetting}")
        if self.correction_reset < 0:
            raise ValueError(f"config field 'correction_reset' must be >= 0, got {self.correction_reset}")


@dataclass
class ResidualState:
    """What one control step hands to the next (everything else is recomputed)."""

    last_state: np.ndarray | None = None
    """The simulator state of the last observation."""
    last_action: np.ndarray | None = None
    """The latest action sent (absolute): the one the robot applies just before the next."""
    applied: np.ndarray | None = None
    """The action the robot applied during the last step (with a delay, one sent earlier)."""
    pending: list[np.ndarray] = field(default_factory=list)
    """Actions sent but not yet applied (as many as the robot's action delay), oldest first."""
    open_loop_jacobian: np.ndarray | None = None
    """The predictor's state Jacobian at the last step, without the policy's feedback (the
    Kalman filter's)."""
    expected: np.ndarray | None = None
    """The nominal closed loop's next state planned at the last step (the reference's first)."""
    input_gain: np.ndarray | None = None
    """``feedforward``: the robot's input gain per actuator from the last step's linearisation
    (None before one: 1)."""
    policy_output: np.ndarray | None = None
    """An incremental policy's last output, its previous action at this step (None: its rest)."""
    predicted_last: bool = False
    """``last_state`` is the prediction put in the place of a measurement the innovation gate
    refused (nothing learns from the step out of it)."""
    steps: int = 0


@dataclass(frozen=True)
class ResidualDiagnostics:
    """The last ``compute()`` call."""

    residual: np.ndarray
    """The residual applied, ``clip(pi + u_0) - pi``."""
    gain: np.ndarray
    """The identified actuator gains."""
    tracking_error: float
    """How far the robot's last step went from the nominal closed loop's: the RMS, in typical
    one-step changes, of the measured state minus the reference's first step planned at the
    last call (0 at an episode's first step and with an action delay). The horizon residual departs from that step
    where doing so brings the horizon back onto the reference, so this is not what it
    minimises; it compares with the one-step controller's tracking error."""
    solver: str
    status: str
    fallback: bool
    """True when the MPC did not report solved and the LQR solution was used."""
    clipped: bool
    """True when the actuator range cut the residual."""
    timings_us: dict[str, float]
    """Microseconds spent in identification, rollouts (reference and prediction), jacobians,
    solve, and in total."""
    gated: bool = False
    """True when the identification's innovation gate refused the measurement (a sensor
    glitch, :attr:`PhysicsConfig.gate`): the controller acted on the state predicted from the
    last step instead, and nothing learned from it."""


class ResidualController:
    """Pretrained policy + horizon residual on the real robot; ``reset``/``compute``.

    The reference, the prediction and the residual's tracking problem live in the simulator
    state ``x = [qpos, qvel]`` (angles as angles, velocities unclipped); the policy sees the
    observation of each state.

    Parameters
    ----------
    robot : Robot, environment or str
        The robot (:class:`~dimctrl.robot.Robot`), a MuJoCo environment it is read from
        (:meth:`Robot.from_env`), or an environment id.
    policy : callable, Policy, Stable-Baselines3 model or str
        The pretrained policy (:func:`~dimctrl.policies.as_policy`).
    config : ResidualConfig
        Horizon, solver, identification.
    seed : int
        Seed of the short nominal run that sets the tracking weights (run once per robot and
        policy, at the first ``reset``, and kept).
    state_twin : StateTwin, optional
        The learned twin, required with ``config.twin == "learned"``.
    value : ValueFunction, optional
        The policy's value on the nominal robot, required with ``config.terminal_value > 0``.
    true_model : mujoco.MjModel, optional
        The ceiling: predict with this model (the real robot's, e.g. a perturbed copy of the
        nominal one) instead of identifying one; see :meth:`set_true_model`.
    """

    def __init__(
        self, robot: Any, policy: Any, config: ResidualConfig | None = None, *, seed: int = 0,
        state_twin: Any = None, value: Any = None, true_model: Any = None,
    ) -> None:  # fmt: skip
        from dimctrl.policies import as_policy
        from dimctrl.robot import Robot

        self.config = cfg = config or ResidualConfig()
        if isinstance(robot, str):
            robot = Robot.from_env_id(robot)
        elif not isinstance(robot, Robot):
            robot = Robot.from_env(robot)
        self.robot, self.env_id, self.seed = robot, robot.name, seed
        self.policy = as_policy(policy, robot)
        self.nominal: BatchSimulator | LearnedSimulator
        self.predictor: BatchSimulator | LearnedSimulator
        if cfg.twin == "learned":
            if state_twin is None or state_twin.env_id != robot.name:
                raise ControllerError(f"twin='learned' needs a state twin fitted for {robot.name} (dimctrl fit-twin)")
            if true_model is not None:
                raise ControllerError("the ceiling predicts with the true robot's simulator: it needs twin='simulator'")
            self.nominal, self.predictor = LearnedSimulator(state_twin), LearnedSimulator(state_twin)
        else:
            self.nominal, self.predictor = BatchSimulator(robot), BatchSimulator(robot, model=true_model)
        self.n, self.m, self.nx = robot.obs_dim, robot.action_dim, robot.state_dim
        self.value: FrozenMLP | None = None
        if cfg.terminal_value > 0:
            if value is None or value.env_id != robot.name:
                raise ControllerError(f"terminal_value needs the policy's value for {robot.name} (dimctrl fit-value)")
            self.value = FrozenMLP(value.folded(), np.float64)
        # The policy's range must lie within the robot's (an artifact's bounds checked against the task's).
        spec = getattr(self.policy, "_low", robot.low), getattr(self.policy, "_high", robot.high)
        self.low, self.high = check_range(*spec, self.m, (robot.low, robot.high), "policy's action range")
        self.policy_low, self.policy_high = self.low.copy(), self.high.copy()
        self.incremental = bool(getattr(self.policy, "incremental", False))
        if self.incremental and self.value is not None:
            raise ControllerError("terminal_value needs an absolute policy (the value takes no previous action)")
        self._exact = true_model is not None  # the predictor is the true robot: nothing to identify
        self.adaptation = NetworkAdaptation(state_twin, cfg.adaptation, seed) if cfg.adaptation.enabled else None
        self.slew = None if cfg.slew is None else cfg.slew * (self.high - self.low)
        self.mpc = self._make_mpc()
        self.delay = 0
        self._sensor_var: np.ndarray | None = None
        self._ready = False  # the tracking weights and what depends on them: at the first reset
        self.state = ResidualState()
        self.diagnostics: ResidualDiagnostics | None = None

    def _prepare(self) -> None:
        """The tracking weights (a short nominal run, once per robot and policy: cached on the
        robot) and the identification built on them."""
        cfg = self.config
        key = ("state_scale", _policy_key(self.policy), self.seed, type(self.nominal).__name__)
        if key not in self.robot.cache:
            self.robot.cache[key] = state_scale(self.nominal, self.policy, self.seed)
        self.scale, self.weight, contacts = self.robot.cache[key]
        # The closed loop's state: x, and for an incremental policy the previous action (not tracked).
        self.Q = np.diag(np.concatenate([self.weight**2, np.zeros(self.m if self.incremental else 0)]))
        self.R = cfg.effort * np.eye(self.m)
        # Friction is identifiable only where something touches (Hopper's foot), not in free swinging.
        quantities = tuple(q for q in cfg.physics.quantities if contacts or q != "geom_friction")
        self.physical: PhysicalModel | InputGains
        identify = cfg.physics.enabled and not self._exact
        if isinstance(self.predictor, LearnedSimulator):  # its one physical structure: the input gains
            params = gain_parameters(self.m) if identify and "actuator_gear" in quantities else []
            self.physical = InputGains(self.predictor, params)
        else:
            params = parameters_of(self.predictor.model, quantities, cfg.physics.grouped) if identify else []
            self.physical = PhysicalModel(self.predictor.model, params)
        self.identifier = PhysicsIdentifier(params, cfg.physics)
        self._gears = [i for i, p in enumerate(params) if p.quantity == "actuator_gear"]
        correction = cfg.correction if not self._exact else replace(cfg.correction, enabled=False)
        self.correction = TwinCorrection(self.nx, self.m, self.scale, correction)
        self.correction.reset(basis=self.identifier.used_scales)  # what it is fitted on top of
        self.filter = StateFilter(self.scale, cfg.process_std, cfg.process_forgetting)
        self._ready = True

    def __getattr__(self, name: str) -> Any:
        """The parts built on the tracking weights, prepared on first use (:meth:`_prepare`)."""
        if name in _PREPARED and not self.__dict__.get("_ready", True):
            self._prepare()
            return getattr(self, name)
        raise AttributeError(f"'ResidualController' object has no attribute {name!r}")

    @classmethod
    def from_env(cls, env: Any, policy: Any, config: ResidualConfig | None = None, **kwargs: Any) -> ResidualController:
        """The controller for the robot behind a MuJoCo environment (:meth:`Robot.from_env`:
        its nominal model and its own observation code) and any policy."""
        return cls(env, policy, config, **kwargs)

    @classmethod
    def from_artifact(
        cls, path: Any, mode: str | None = None, env_id: str | None = None, config: ResidualConfig | None = None,
    ) -> ResidualController:  # fmt: skip
        """Build from a dimctrl policy artifact.

        Parameters
        ----------
        path : path or str
            The artifact, a run folder, or a shipped policy's name.
        mode : str, optional
            lqr, mpc or none; overrides ``config.mode``.
        env_id : str, optional
            The environment it will run on; must match the artifact's.
        config : ResidualConfig, optional
            Everything else.

        With ``config.twin == "learned"`` the artifact must carry a state twin
        (``dimctrl fit-twin``), with ``config.terminal_value > 0`` the policy's value
        (``dimctrl fit-value``).
        """
        from dimctrl.artifacts import load_policy, load_state_twin, load_value

        policy = load_policy(path, env_id=env_id)
        cfg = config or ResidualConfig()
        if mode is not None:
            cfg = replace(cfg, mode=mode)  # type: ignore[arg-type]
        state_twin = load_state_twin(path, policy.env_id) if cfg.twin == "learned" else None
        value = load_value(path, policy.env_id) if cfg.terminal_value > 0 else None
        return cls(policy.env_id, policy, cfg, state_twin=state_twin, value=value)

    def set_true_model(self, model: Any) -> None:
        """The ceiling's robot for the episodes from now on: the predictor steps a copy of
        ``model`` (the true robot's parameters; in a simulation, the environment's own model,
        ``dimctrl.mujoco_handles(env)[0]``). Only for a controller built with ``true_model``.

        Raises
        ------
        ControllerError
            For a controller that identifies its predictor, or a model of other sizes.
        """
        if not self._exact or not isinstance(self.predictor, BatchSimulator):
            raise ControllerError("set_true_model is for the ceiling: build the controller with true_model=...")
        self.predictor = BatchSimulator(self.robot, model=model)
        if self._ready:
            self.physical = PhysicalModel(self.predictor.model, [])

    def use_oracle(self, scenario: Any, seed: int = 0) -> None:
        """Evaluation only: predict with the nominal model perturbed by ``scenario`` (its ranges
        drawn once with ``seed``; :meth:`set_oracle_values` sets each episode's draw), no
        identification: the ceiling of the control structure (delay and sensor noise are not
        in the model). The same as building the controller with ``true_model``."""
        from dimctrl.scenarios import get_scenario

        if not isinstance(self.nominal, BatchSimulator):
            raise ControllerError("the oracle predicts with the perturbed simulator: it needs twin='simulator'")
        spec = get_scenario(scenario)
        self._oracle_scenario = spec
        self._exact = True
        self.predictor = BatchSimulator(self.robot)  # the nominal model, then perturbed
        self._ready = False
        self.set_oracle_values(spec.sample(np.random.default_rng(seed)))

    def set_oracle_values(self, values: Mapping[str, float]) -> None:
        """Evaluation only, after :meth:`use_oracle`: the scenario's values in force this episode
        (a randomised scenario draws new ones at every reset; the environment reports them as
        ``info["scenario"]``), so the oracle predicts with the robot of this episode."""
        from dimctrl.scenarios import ModelPerturber

        spec = getattr(self, "_oracle_scenario", None)
        if spec is None:
            raise ControllerError("set_oracle_values needs use_oracle first")
        true = BatchSimulator(self.robot)
        ModelPerturber(true.model, true._data, spec, self.env_id).apply(values)
        self.set_true_model(true.model)

    def set_actuator_limits(self, low: Any, high: Any, slew: Any = None) -> None:
        """The real robot's actuator range and slew per step (its datasheet), if narrower than the
        simulator's: the prediction, the MPC's constraints and the output respect them.

        Raises
        ------
        ControllerError
            If a bound is not finite, of the wrong length, crossed (low >= high) or outside the
            policy's range, or the slew is not positive; the limits in force stay as they were.
        """
        within = (self.policy_low, self.policy_high)
        low, high = check_range(low, high, self.m, within, "actuator limits")
        slew = check_slew(slew, self.m)
        self.low, self.high, self.slew = low, high, slew
        self.mpc = self._make_mpc()

    def _actuate(self, commands: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """What the robot's actuators make of a sequence of commands ``(k, m)``: range, then slew."""
        out = np.empty_like(commands)
        for j, command in enumerate(commands):
            out[j] = previous = actuate(command, self.low, self.high, self.slew, previous)
        return out

    # -- the protocol ----------------------------------------------------------------------

    def reset(self, obs: Any, state: Any = None, keep_identification: bool = True) -> None:
        """Start an episode at ``obs`` (and the robot's measured ``state``, where it gives one:
        see :meth:`compute`); the identification is kept unless asked otherwise."""
        check_single_observation(obs, self.n, "ResidualController")
        if state is not None:
            self.robot.as_state(state)
        if not self._ready:
            self._prepare()
        elif not keep_identification:
            self.identifier.reset()
            self.correction.reset(basis=self.identifier.used_scales)
            self.physical.apply(self.identifier.used_scales)
            if self.adaptation is not None:
                self.adaptation.reset()
                self._adapted()
        self.state = ResidualState(pending=[np.clip(np.zeros(self.m), self.low, self.high)] * self.delay)
        self.mpc.reset()
        self.filter.reset()

    def set_action_delay(self, steps: int) -> None:
        """The robot applies each action ``steps`` control steps after it is sent (known from its
        datasheet or measured). The actions sent but not yet applied become part of the state:
        each step the identified predictor rolls the measured state through them, and the
        policy and the residual act on that predicted state. Takes effect at the next ``reset``.

        Raises
        ------
        ControllerError
            Unless ``steps`` is a whole number in [0, :data:`MAX_DELAY`].
        """
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or not 0 <= steps <= MAX_DELAY:
            raise ControllerError(
                f"the action delay must be a whole number of steps in [0, {MAX_DELAY}], got {steps!r}"
            )
        self.delay = int(steps)

    def set_sensor_noise(self, std: float | np.ndarray) -> None:
        """The robot's sensor noise: the standard deviation of each observation coordinate (one
        number for all; 0 for none). With noise, every measured state is filtered
        (:class:`~dimctrl.controllers.state_filter.StateFilter`, the identified predictor as
        the model) before the identification, the policy and the residual see it.

        Raises
        ------
        ControllerError
            Unless ``std`` is one number or ``obs_dim`` numbers, each finite and >= 0.
        """
        try:
            sd = np.broadcast_to(np.asarray(std, float), (self.n,))
        except (TypeError, ValueError) as exc:
            raise ControllerError(f"the sensor noise must be one number or {self.n}, got {std!r}") from exc
        if not (np.all(np.isfinite(sd)) and np.all(sd >= 0)):
            raise ControllerError(f"the sensor noise must be finite standard deviations >= 0, got {std!r}")
        var = sd**2
        if np.any(var > 0) and not self.nominal.has_layout:
            raise ControllerError(
                f"{self.env_id}: the state filter needs an observation that determines the state (a layout); "
                "give the filtered state with compute(obs, state=...)"
            )
        self._sensor_var = var.copy() if np.any(var > 0) else None

    def identification_state(self) -> dict[str, Any]:
        """What the controller has learned about the robot (the physical scales' recursive
        estimate and the twin correction's), to keep between sessions or episodes;
        :meth:`load_identification` restores it."""
        return {
            "parameters": [p.name for p in self.identifier.parameters],
            **self.identifier.state_dict(),
            "correction": self.correction.state_dict(),
            "adaptation": None if self.adaptation is None else self.adaptation.state_dict(),
        }

    def load_identification(self, state: dict[str, Any]) -> None:
        """Restore an :meth:`identification_state` (of a controller for the same robot model).

        Raises
        ------
        ControllerError
            If it names other parameters.
        """
        if not isinstance(state, Mapping):
            raise ControllerError(f"an identification state is a dict (identification_state()), got {type(state)}")
        names = [p.name for p in self.identifier.parameters]
        if list(state.get("parameters", [])) != names:
            raise ControllerError(
                f"identification state for parameters {state.get('parameters')}; this one has {names}"
            )
        parts = ("parameters", "correction", "adaptation")
        try:
            self.identifier.load_state_dict({k: v for k, v in state.items() if k not in parts})
        except (KeyError, TypeError, ValueError) as exc:
            raise ControllerError(f"identification state refused: {exc}") from exc
        if self.adaptation is not None:
            if state.get("adaptation") is not None:
                self.adaptation.load_state_dict(state["adaptation"])
            else:
                self.adaptation.reset()
            self._adapted()
        if state.get("correction") is not None:
            self.correction.load_state_dict(state["correction"])
        else:  # a state without one: the correction had learned nothing
            self.correction.reset(basis=self.identifier.used_scales)
        self.physical.apply(self.identifier.used_scales)

    def compute(self, obs: Any, state: Any = None) -> np.ndarray:
        """The action for observation ``obs``: the pretrained one plus the horizon residual.

        Parameters
        ----------
        obs : array_like
            What the policy sees.
        state : array_like, MjData or (model, data), optional
            The robot's measured state ``[qpos, qvel, act]`` (its encoders; in a simulation,
            ``dimctrl.mujoco_handles(env)``). Needed where the observation does not determine
            the state (every robot but the four with a layout); where it does, the state is
            read from ``obs`` unless given.

        Raises
        ------
        ControllerError
            Where the state is needed and not given, or is malformed.
        """
        s = check_single_observation(obs, self.n, "ResidualController")
        if not self._ready:
            self._prepare()
        start = time.perf_counter()
        st = self.state
        if state is not None:
            measured = self.robot.as_state(state)
        else:
            measured = self.nominal.state_of(s)[0]
            if st.last_state is not None:
                measured = self.nominal.unwrap(measured, st.last_state)
        if self._sensor_var is not None and state is None:
            measured = self._filtered(measured, s)
            s = self.nominal.obs_of(measured)[0]
        gated = self._identify(measured, s)
        st.predicted_last = False
        if gated and st.last_state is not None and st.applied is not None:
            # A glitch: act on (and continue from) the predicted state instead of the measurement.
            measured = self.predictor.step_one(st.last_state, st.applied) + self.correction(st.last_state, st.applied)
            s = self.nominal.obs_of(measured)[0]
            st.predicted_last = True
        x = measured
        for a in st.pending:  # where the robot will be when this action reaches it
            x = self.predictor.step_one(x, a) + self.correction(x, a)
        if st.pending:
            s = self.nominal.obs_of(x)[0]
        t_id = time.perf_counter()
        if self.config.mode == "gain":
            return self._gain_corrected(s, measured, gated, start, t_id)
        ref, xb, actions, outputs, ref_outputs = self._rollouts(x, s)
        t_roll = time.perf_counter()
        A, B, F = self._linearize(xb, actions, outputs)
        if self._sensor_var is not None:  # the filter's model for the next step
            st.open_loop_jacobian = (A[0] - B[0] @ F[0])[: self.nx, : self.nx]
        g = self._terminal_gradient(xb[-1])  # the value's gradient, if the objective has one
        t_jac = time.perf_counter()
        d = [xb[j + 1] - ref[j + 1] for j in range(self.config.horizon)]
        if self.incremental:  # and the deviation of the policy's own previous action
            d = [np.concatenate([dj, outputs[j] - ref_outputs[j]]) for j, dj in enumerate(d)]
            st.policy_output = outputs[0]
        u0, status, fallback = np.zeros(self.m), "non-finite", True  # the pretrained action
        try:
            distinct = {id(M): M for M in (*A, *B, *F)}.values()  # held matrices repeat over the horizon
            finite = g is None or np.isfinite(g).all()
            if finite and np.isfinite(d).all() and all(np.isfinite(M).all() for M in distinct):
                u0, status, fallback = self._solve(A, B, d, F, actions, g)
        except np.linalg.LinAlgError:  # a predictor gone stiff
            status = "singular"
        t_solve = time.perf_counter()
        action = self._actuate((actions[0] + u0)[None], st.last_action)[0]
        clipped = bool(np.any(np.abs(action - actions[0] - u0) > 1e-12))
        if not np.all(np.isfinite(action)):  # never emit NaN: the pretrained action, else the last one sent
            action, status, fallback = self._safe_action(actions[0]), "non-finite", True
        err = 0.0 if st.expected is None else float(np.sqrt(np.mean((self.weight * (measured - st.expected)) ** 2)))
        st.pending.append(action)
        st.applied = st.pending.pop(0)
        st.last_state, st.last_action = measured, action
        st.expected = ref[1] if len(st.pending) == 0 else None
        st.steps += 1
        timings = {"identification": t_id - start, "rollouts": t_roll - t_id, "jacobians": t_jac - t_roll,
                   "solve": t_solve - t_jac, "total": time.perf_counter() - start}  # fmt: skip
        self.diagnostics = ResidualDiagnostics(
            action - actions[0],
            self.gain,
            err,
            self.config.mode,
            status,
            fallback,
            clipped,
            {k: v * 1e6 for k, v in timings.items()},
            gated,
        )
        return action

    act = compute

    def _gain_corrected(
        self, s: np.ndarray, measured: np.ndarray, gated: bool, start: float, t_id: float
    ) -> np.ndarray:
        """``mode="gain"``: the pretrained action divided by the identified actuator gains."""
        st = self.state
        prev = self._previous()[None] if self.incremental else None
        pretrained = self._policy(s[None], prev)[0]
        st.policy_output = pretrained if self.incremental else None
        action = self._actuate((pretrained / self.gain)[None], st.last_action)[0]
        if not np.all(np.isfinite(action)):
            action = self._safe_action(pretrained)
        st.pending.append(action)
        st.applied = st.pending.pop(0)
        st.last_state, st.last_action, st.expected = measured, action, None
        st.steps += 1
        total = time.perf_counter() - start
        self.diagnostics = ResidualDiagnostics(
            action - pretrained, self.gain, 0.0, "gain", "gain", False, bool(np.any(action != pretrained / self.gain)),
            {"identification": (t_id - start) * 1e6, "rollouts": 0.0, "jacobians": 0.0, "solve": 0.0,
             "total": total * 1e6}, gated,
        )  # fmt: skip
        return action

    @property
    def wants_state(self) -> bool:
        """Whether the robot must give its measured state with each observation (no layout
        reads it from the observation): ``compute(obs, state=...)``."""
        return not self.nominal.has_layout

    def _safe_action(self, pretrained: np.ndarray) -> np.ndarray:
        """A finite action inside the limits in force where the computed one is not: the
        pretrained action where that is finite, else the last action sent, else (an episode's
        first step) the range's centre; each within the range and slew."""
        last = self.state.last_action
        for candidate in (pretrained, last, 0.5 * (self.low + self.high)):
            if candidate is not None and np.all(np.isfinite(candidate)):
                return self._actuate(np.asarray(candidate, float)[None], last)[0]
        raise AssertionError("the range's centre is finite")  # pragma: no cover - limits are checked finite

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise refuse_copy(
            "ResidualController",
            "keep what it identified with identification_state() and give it to a new one's load_identification()",
        )

    # -- the parts -------------------------------------------------------------------------

    def _make_mpc(self) -> HorizonMPC:
        """The MPC for the actuator range and slew in force."""
        cfg = self.config
        return HorizonMPC(cfg.horizon, self.m, self.low, self.high, self.slew, cfg.time_limit, max_iter=cfg.max_iter)

    def _adapted(self) -> None:
        """The predictor steps with the adaptation's network from now on."""
        if self.adaptation is not None and isinstance(self.predictor, LearnedSimulator):
            self.predictor.set_network(self.adaptation.twin.net)

    def _input_gain(self) -> np.ndarray:
        gain = self.state.input_gain
        return np.ones(self.m) if gain is None else gain

    @property
    def gain(self) -> np.ndarray:
        """The actuator gains the predictor uses (the identified gear scales, or 1)."""
        used = self.identifier.used_scales
        gains = np.ones(self.m)
        for k, i in enumerate(self._gears):
            gains[k] = used[i]
        return gains

    def _identify(self, x: np.ndarray, s: np.ndarray) -> bool:
        """Learn from the last step, ending at the measured state ``x``; returns whether the
        innovation gate refused ``x`` (a glitch: nothing learns from it)."""
        st = self.state
        if st.last_state is None or st.applied is None:
            return False
        x_last, applied = st.last_state, st.applied
        if self.identifier.p:
            nominal_next = self.nominal.step_one(x_last, applied)
            learn = not st.predicted_last  # from a state put in a glitch's place: the gate only
            self.identifier.observe(self.predictor, self.physical, x_last, applied, x, self.weight, nominal_next, learn)
            if self.identifier.last_rejected or not learn:
                return self.identifier.last_rejected
            used = self.identifier.used_scales
            basis = self.correction.basis if self.correction.basis is not None else np.ones_like(used)
            if np.max(np.abs(used / basis - 1.0)) > self.config.correction_reset:
                # The correction was fitted on top of other parameters: start it again from the prior.
                self.correction.reset(basis=used)
        if self.config.correction.enabled:
            predicted = self.predictor.step_one(x_last, applied)
            self.correction.update(x_last, applied, x - predicted)
        if self.adaptation is not None and isinstance(self.predictor, LearnedSimulator):
            gained = applied * self.predictor.gain  # the network sees the action after the input gains
            if self.adaptation.observe(x_last, gained, x):
                self._adapted()
        return False

    def _filtered(self, measured: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The Kalman filter's state from a noisy measurement (observation ``s``)."""
        st = self.state
        J = self.nominal.state_jacobian(s)
        R = (J * self._sensor_var) @ J.T + 1e-12 * np.eye(self.nx)
        prior = None
        if st.last_state is not None and st.applied is not None:
            prior = self.predictor.step_one(st.last_state, st.applied) + self.correction(st.last_state, st.applied)
        return self.filter.update(measured, R, prior, st.open_loop_jacobian)

    def _previous(self) -> np.ndarray:
        """An incremental policy's previous action: its own last output (its rest before the first)."""
        last = self.state.policy_output
        return last if last is not None else np.asarray(self.policy.rest, float)

    def _policy(self, obs: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        """The pretrained actions for observations ``(B, n)`` (previous actions ``(B, m)``, used
        by an incremental policy only)."""
        return np.asarray(self.policy(obs, prev) if self.incremental else self.policy(obs))

    def _rollouts(
        self, x: np.ndarray, s: np.ndarray
    ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """The nominal closed loop (reference) and the predicted real one, H steps from ``x``:
        their states, the predicted applied actions, and the policy's outputs along the
        prediction and along the reference."""
        H = self.config.horizon
        ref, xb = [x], [x]
        actions = np.empty((H, self.m))
        prev = self._previous() if self.incremental else np.zeros(self.m)  # unused by an absolute policy
        limited = self.slew is not None or np.any(self.low > self.policy_low) or np.any(self.high < self.policy_high)
        if (
            not limited
            and not self._exact
            and np.all(self.identifier.used_scales == 1.0)
            and not self.correction.trusted
            and (self.adaptation is None or self.adaptation.rounds == 0)
        ):
            for j in range(H):  # the predictor is the nominal robot: one rollout serves both
                seen = (s if j == 0 else self.nominal.obs_of(ref[j])[0])[None]
                actions[j] = prev = self._policy(seen, prev[None])[0]
                ref.append(self.nominal.step_one(ref[j], actions[j]))
            return ref, list(ref), actions, actions, actions
        previous = self.state.last_action
        outputs = np.empty((2, H, self.m))  # the policy's, along the reference and the prediction
        prevs = np.array([prev, prev])
        for j in range(H):
            seen = np.array([s, s]) if j == 0 else self.nominal.obs_of(np.array([ref[j], xb[j]]))
            both = prevs = outputs[:, j] = self._policy(seen, prevs)
            command = both[1] / self._input_gain() if self.config.feedforward else both[1]
            actions[j] = previous = self._actuate(command[None], previous)[0]  # the robot's actuators
            ref.append(self.nominal.step_one(ref[j], both[0]))
            xb.append(self.predictor.step_one(xb[j], actions[j]) + self.correction(xb[j], actions[j]))
        return ref, xb, actions, outputs[1], outputs[0]

    def _jacobians(
        self, x: np.ndarray, x_next: np.ndarray, a: np.ndarray, prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At ``(x, a)``, by forward differences in one batch: the closed-loop Jacobian
        ``d/dx [f(x, pi(obs(x))) + c(x, pi(obs(x)))]`` (policy feedback included), the input
        matrix ``d f / d a`` and the policy's Jacobian ``F = d pi(obs(x)) / d x`` (from the same
        probes); ``x_next`` is the unperturbed prediction. For an incremental policy (``prev``
        its previous output) ``A`` and ``F`` are of the state ``(x, prev)``: ``A`` also holds
        ``d/dprev`` and the rows of the policy's next output, ``F`` is ``(m, nx + m)``; ``B``
        is the state's rows only."""
        h, hu = self.config.fd_step, self.config.fd_step * (self.high - self.low)
        nx, m = self.nx, self.m
        probes = x[None] + h * np.eye(nx)
        obs = self.nominal.obs_of(np.concatenate([x[None], probes]))
        prevs = None
        if self.incremental:  # and the previous action's probes, at x
            obs = np.concatenate([obs, np.repeat(obs[:1], m, 0)])
            prevs = np.concatenate([np.repeat(prev[None], nx + 1, 0), prev[None] + np.diag(hu)])
        seen = self._policy(obs, prevs)
        if self.config.feedforward:
            seen = seen / self._input_gain()[None]
        pi, a_probes, p_probes = seen[0], seen[1 : nx + 1], seen[nx + 1 :]
        states = np.concatenate([probes, np.repeat(x[None], m + len(p_probes), 0)])
        nxt = self.predictor.step(states, np.concatenate([a_probes, a[None] + np.diag(hu), p_probes]))
        uncorrected = x_next - self.correction(x[None], a[None])[0]
        A = (nxt[:nx] + self.correction(probes, a_probes) - x_next[None]).T / h
        B = (nxt[nx : nx + m] - uncorrected[None]).T / hu[None, :] + self.correction.action_jacobian
        if self.config.feedforward:  # the robot's input gain: its input matrix against the nominal one
            pushed = self.nominal.step(
                np.repeat(x[None], self.m + 1, 0), a[None] + np.vstack([np.zeros(self.m), np.diag(hu)])
            )
            B_nominal = (pushed[1:] - pushed[:1]).T / hu[None, :]
            gain = np.sum(B * B_nominal, 0) / np.maximum(np.sum(B_nominal * B_nominal, 0), 1e-30)
            self.state.input_gain = np.clip(gain, 0.1, 10.0)
        F = (a_probes - pi[None]).T / h
        if not self.incremental:
            return A, B, F
        at_x = np.repeat(x[None], m, 0)
        A_prev = (nxt[nx + m :] + self.correction(at_x, p_probes) - x_next[None]).T / hu[None, :]
        F = np.hstack([F, (p_probes - pi[None]).T / hu[None, :]])
        # The policy's next output is its action before the feedforward's division.
        output = F * self._input_gain()[:, None] if self.config.feedforward else F
        return np.block([[A, A_prev], [output]]), B, F

    def _linearize(
        self, xb: list[np.ndarray], actions: np.ndarray, outputs: np.ndarray
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """Closed-loop Jacobians, input matrices and policy Jacobians along the prediction
        (``outputs``: an incremental policy's along it)."""
        cfg, H = self.config, self.config.horizon
        last = self.state.last_action if self.state.last_action is not None else actions[0]
        Acl: list[np.ndarray] = []
        Bs: list[np.ndarray] = []
        Fs: list[np.ndarray] = []
        stride = 1 if cfg.linearize == "each" else H
        for j in range(H):
            if j % stride == 0:
                a_prev = last if j == 0 else actions[j - 1]
                own = (self._previous() if j == 0 else outputs[j - 1]) if self.incremental else a_prev
                A, B, F = self._jacobians(xb[j], xb[j + 1], actions[j], own)
                if self.incremental:  # the residual does not reach the policy's own previous action
                    B = np.vstack([B, np.zeros((self.m, self.m))])
                Acl.append(A)
                Bs.append(B)
                Fs.append(F)
            else:
                Acl.append(Acl[-1])
                Bs.append(Bs[-1])
                Fs.append(Fs[-1])
        return Acl, Bs, Fs

    def _terminal_gradient(self, x_last: np.ndarray) -> np.ndarray | None:
        """``-terminal_value * dV/dx`` at the predicted last state (None without a value)."""
        if self.value is None:
            return None
        _, dv = self.value.with_jacobian(self.nominal.obs_of(x_last)[0], slice(0, self.n), slice(0, 1))
        return -self.config.terminal_value * (dv @ self.nominal.obs_jacobian(x_last))[0]

    def _solve(
        self, A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], F: list[np.ndarray], actions: np.ndarray,
        g: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str, bool]:  # fmt: skip
        cfg = self.config
        if cfg.mode in ("none", "gain"):
            return np.zeros(self.m), "off", False
        status = "lqr"
        if cfg.mode == "mpc":
            previous = self.state.last_action if self.state.last_action is not None else actions[0]
            result = self.mpc.solve(A, B, d, self.Q, self.R, F, actions, previous, terminal_gradient=g)
            if result.solved:
                return result.u[0], result.status, False
            status = result.status  # fall back to the LQR plan
        # The plan keeps the applied actions inside the actuator range (control-limited DDP's
        # clamping). Started from no actuator held: warm-started from the last step's held set
        # (shifted) the passes cycled on 12% of Hopper's solves and returned plans costing up to
        # 1000x the box-constrained optimum (the cold start: none 10% above it, and fewer passes).
        u, _, _ = plan_clamped_lqr(A, B, d, self.Q, self.R, F, actions, self.low, self.high, terminal_gradient=g)
        return u[0], status, cfg.mode == "mpc"


def state_scale(
    sim: BatchSimulator | LearnedSimulator, policy: Any, seed: int, steps: int = 1000
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Typical one-step change of each state coordinate under the policy on the nominal robot,
    its inverse as the tracking weight, and whether any contact occurred.

    The weight is 0 for coordinates that never change (Reacher's target) and for those the
    observation does not see (the x position of Hopper, Walker2d, HalfCheetah: progress, not a
    deviation the task corrects). Measured on a seeded run of ``steps`` steps with small action
    noise, on a fresh environment of the nominal robot where it has one (restarted where the
    task ends), else on the nominal simulator from the model's reference state (restarted every
    200 steps or where the state stops being finite)."""
    mapper = sim if isinstance(sim, BatchSimulator) else sim._map  # observations <-> states
    robot = mapper.robot
    rng = np.random.default_rng(seed)
    incremental = bool(getattr(policy, "incremental", False))
    m = robot.action_dim

    def act(obs: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        pi = policy(obs[None], prev[None]) if prev is not None else policy(obs[None])
        return np.asarray(pi[0], float)

    changes, contacts = [], False
    start = robot.reference_state()
    if robot.make_env is not None:
        env = robot.make_env()
        obs, _ = env.reset(seed=seed)

        def measure() -> np.ndarray:
            return mapper.state_of(obs)[0] if mapper.has_layout else robot.state_of_data(env.unwrapped.data)

        prev = np.asarray(policy.rest) if incremental else None
        for _ in range(steps):
            x = measure()
            pi = act(obs, prev)
            a = np.clip(pi + 0.05 * rng.normal(size=m), -1e9, 1e9)
            obs, _, terminated, truncated, _ = env.step(a.astype(np.float32))
            changes.append(measure() - x)
            contacts = contacts or int(env.unwrapped.data.ncon) > 0
            if prev is not None:
                prev = pi  # the policy's own output, as the controller feeds it
            if terminated or truncated:
                obs, _ = env.reset()
                prev = np.asarray(policy.rest) if incremental else None
        start = measure()
        env.close()
    else:
        x, prev = start.copy(), (np.asarray(policy.rest) if incremental else None)
        for k in range(steps):
            pi = act(mapper.obs_of(x)[0], prev)
            nxt = mapper.step_one(x, np.clip(pi + 0.05 * rng.normal(size=m), robot.low, robot.high))
            contacts = contacts or int(mapper._data.ncon) > 0
            if np.all(np.isfinite(nxt)):
                changes.append(nxt - x)
            prev = pi if prev is not None else None
            x = nxt if (k + 1) % 200 and np.all(np.isfinite(nxt)) else start.copy()
            if not (k + 1) % 200 and prev is not None:
                prev = np.asarray(policy.rest)
    raw = np.std(np.array(changes), 0) if changes else np.ones(robot.state_dim)
    constant = raw <= CONSTANT_SCALE * raw.max()
    constant |= ~np.any(np.abs(mapper.obs_jacobian(start)) > 1e-9, axis=0)  # coordinates the observation does not see
    scale = np.where(constant, 1.0, np.maximum(raw, 1e-12))
    return scale, np.where(constant, 0.0, 1.0 / scale), contacts


def _policy_key(policy: Any) -> Any:
    """What identifies a policy's actions for the cache of tracking weights: a digest of a
    dimctrl policy's weights; the identity of any other policy object."""
    net = getattr(policy, "_net", None)
    if net is not None and hasattr(net, "weights"):
        import hashlib

        digest = hashlib.sha256()
        for w in (*net.weights, *net.biases):
            digest.update(np.ascontiguousarray(w).tobytes())
        return ("weights", digest.hexdigest(), getattr(policy, "increment_limit", None))
    return ("object", id(getattr(policy, "_act", policy)))
