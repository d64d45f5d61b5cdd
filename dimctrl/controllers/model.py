"""What the horizon residual knows of the real robot: :class:`RobotModel`.

The nominal simulator (the reference's) and the predictor (a private copy whose physical
parameters are identified online, or a learned twin with its input gains, or, for the ceiling,
the true robot's model), the correction linear in ``[x; a; 1]`` of what the parameters leave,
the learned twin's network adaptation and the state filter. It learns from each step
(:meth:`RobotModel.learn`), predicts the next state (:meth:`RobotModel.step`) and keeps or
restores what it learned as one state (:meth:`RobotModel.state_dict`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np

from dimctrl.controllers.config import ResidualConfig
from dimctrl.controllers.diagnostics import ResidualState
from dimctrl.errors import ControllerError
from dimctrl.estimators.adaptation import NetworkAdaptation
from dimctrl.estimators.correction import TwinCorrection
from dimctrl.estimators.delay import DelayEstimator
from dimctrl.estimators.model_selection import SelectedIdentifier
from dimctrl.estimators.physics_id import ProbeTwin
from dimctrl.estimators.state_filter import StateFilter
from dimctrl.robot.learned_simulator import InputGains, LearnedSimulator, gain_parameters
from dimctrl.robot.physics import PhysicalModel, drives_hinges, parameters_of
from dimctrl.robot.simulator import BatchSimulator
from dimctrl.threads import resolved, side_by_side, worker

RK4 = int(mujoco.mjtIntegrator.mjINT_RK4)
"""``side_thread="auto"`` uses the helper thread where the copies plan with RK4 (four
evaluations of the dynamics a physics step). Measured side by side (MPC, 600 calls, median,
one thread / the reference and half the probes on the helper): Hopper (RK4 through contacts,
about 60 µs a control step) 6418 / 5007 µs; InvertedDoublePendulum (Euler copies, about
15 µs) 3004 / 3235 µs, where the interpreter's work between the steps outweighs the physics
the threads overlap."""


@dataclass
class _Step:
    """One transition to learn from: the last state, the action applied, the state it reached,
    the raw measurement (noisy sensors), whether to learn or only judge it; where learning is
    deferred, the nominal robot's step and the full model's step at its estimate, judged."""

    x_last: np.ndarray
    applied: np.ndarray
    x: np.ndarray
    measured: np.ndarray | None
    learn: bool
    nominal_next: np.ndarray | None = None
    judged: np.ndarray | None = None


class RobotModel:
    """The nominal simulator, the identified predictor and their estimators.

    Parameters
    ----------
    robot : Robot
        The robot.
    config : ResidualConfig
        The twin, the identification, the correction, the adaptation and the filter's settings.
    seed : int
        Seed of the adaptation's minibatches.
    state_twin : StateTwin, optional
        The learned twin (``config.twin == "learned"``).
    true_model : mujoco.MjModel, optional
        The ceiling's predictor: the true robot's model, nothing identified.
    """

    def __init__(
        self, robot: Any, config: ResidualConfig, seed: int = 0, state_twin: Any = None, true_model: Any = None
    ) -> None:
        self.robot, self.config = robot, config
        self.nominal: BatchSimulator | LearnedSimulator
        self.predictor: BatchSimulator | LearnedSimulator
        if config.twin == "learned":
            if state_twin is None or state_twin.env_id != robot.name:
                raise ControllerError(f"twin='learned' needs a state twin fitted for {robot.name} (dimctrl fit-twin)")
            if true_model is not None:
                raise ControllerError("the ceiling predicts with the true robot's simulator: it needs twin='simulator'")
            self.nominal, self.predictor = LearnedSimulator(state_twin), LearnedSimulator(state_twin)
        else:
            integrator = config.integrator
            self.nominal = BatchSimulator(robot, integrator=integrator)
            self.predictor = BatchSimulator(robot, model=true_model, integrator=integrator)
        self.exact = true_model is not None
        self.m, self.nx = robot.action_dim, robot.state_dim
        side, predictor = config.side_thread, self.predictor
        if side == "auto":  # where the physics outweighs the threads' handing over (not a timing: the
            # numbers differ in their last digits with and without, and must not depend on the machine)
            simulators = isinstance(self.nominal, BatchSimulator) and isinstance(predictor, BatchSimulator)
            rk4 = isinstance(predictor, BatchSimulator) and predictor.planned_integrator == RK4
            side = "auto" if simulators and rk4 else "off"
        self.side_thread = side
        """``ResidualConfig.side_thread`` with ``auto`` resolved: ``off`` where it means one thread."""
        self.side_physics = side != "off" and isinstance(predictor, BatchSimulator)
        """Whether half of each batch of probes (the Jacobians', the identification's) steps on
        the helper thread (:func:`~dimctrl.threads.helper`)."""
        self._twin: ProbeTwin | None = None  # the identification's second copy, where side_physics
        self.adaptation = NetworkAdaptation(state_twin, config.adaptation, seed) if config.adaptation.enabled else None
        self.delays = DelayEstimator(config.delay)
        self.deferred = False
        """Whether the identification learns from a step after its action
        (``ResidualConfig.deferred_learning`` resolved, at :meth:`prepare`)."""
        self._later: _Step | None = None  # the step the deferred learning is to learn from
        self._learning: Future[float] | None = None  # that learning, in flight
        self.deferred_us: float | None = None
        """How long the last deferred learning took, in µs."""
        self.ready = False

    def prepare(self, scale: np.ndarray, weight: np.ndarray, contacts: bool) -> None:
        """The identification, correction and filter on the tracking weights' scales."""
        cfg = self.config
        self.scale, self.weight = scale, weight
        # Friction is identifiable only where something touches (Hopper's foot), not in free swinging.
        quantities = tuple(q for q in cfg.physics.quantities if contacts or q != "geom_friction")
        self.physical: PhysicalModel | InputGains
        identify = cfg.physics.enabled and not self.exact
        if isinstance(self.predictor, LearnedSimulator):  # its one physical structure: the input gains
            params = gain_parameters(self.m) if identify and "actuator_gear" in quantities else []
            self.physical = InputGains(self.predictor, params)
        else:
            additive = cfg.physics.additive
            if additive is None:  # where nothing touches: added armature (IDP's), and dry friction
                # where the motors turn hinges (Reacher's; on IDP's cart it cost a randomised robot)
                friction = ("joint_frictionloss",) if drives_hinges(self.predictor.model) else ()
                additive = ("joint_armature", *friction) if self.contact_free else ()
            grouped, apart = cfg.physics.grouped, cfg.physics.apart
            if apart is None:  # one mass per body where a contact can occur (Hopper's lighter torso)
                apart = ("joint_armature+",) if self.contact_free else ("body_mass",)
            params = parameters_of(self.predictor.model, quantities, grouped, additive, apart) if identify else []
            self.physical = PhysicalModel(self.predictor.model, params)
            if params and self.side_physics:  # a second nominal copy for half the sensitivities' probes
                twin = BatchSimulator(self.robot, integrator=cfg.integrator)
                self._twin = ProbeTwin(twin, PhysicalModel(twin.model, params))
        physics = cfg.physics
        if physics.change_ratio is None:  # change detection where nothing touches (Hopper's contacts trip it)
            physics = replace(physics, change_ratio=10.0 if self.contact_free else 0.0)
        if physics.rivals is None:  # damped joints told from a weak motor at the first step, where nothing touches
            rivals = ("joint_damping", "joint_armature", "joint_frictionloss")  # each where identified
            physics = replace(physics, rivals=rivals if self.contact_free else ())
        if physics.trust_cap is None:  # measured where nothing touches
            physics = replace(physics, trust_cap=3.0 if self.contact_free else 0.0)
        if physics.retrust is None:  # trust earned again each episode where that detection is off
            physics = replace(physics, retrust=not self.contact_free)
        if physics.simpler_forgetting is None:  # a shorter memory for the gears where a contact can occur
            short = physics.forgetting if self.contact_free else min(physics.forgetting, 0.99)
            physics = replace(physics, simpler_forgetting=short)
        # Judged in the model's own integrator, the sensitivities stepped as the copies plan.
        predictor = self.predictor
        judged = cfg.identify_integrator == "judged" and isinstance(predictor, BatchSimulator) and predictor.cheaper
        fast = "identification" in cfg.fast_probes or judged
        self.identifier = SelectedIdentifier(params, physics, fast_probes=fast)
        self._gears = [i for i, p in enumerate(params) if p.quantity == "actuator_gear"]
        deferred = cfg.deferred_learning  # "auto": where the identification's RK4 probes use the twin (Hopper)
        self.deferred = bool(params) and (deferred == "on" or (deferred == "auto" and self._twin is not None))
        correction = cfg.correction if not self.exact else replace(cfg.correction, enabled=False)
        self.correction = TwinCorrection(self.nx, self.m, scale, correction)
        self.correction.reset(basis=self.identifier.used_scales)  # what it is fitted on top of
        self.filter = StateFilter(scale, cfg.process_std, cfg.process_forgetting)
        self.ready = True

    # -- predicting and learning ----------------------------------------------------------

    def step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The predicted next state: the predictor's step plus the correction (while trusted)."""
        nxt = self.predictor.step_one(x, a)
        return nxt + self.correction(x, a) if self.correction.trusted else nxt

    @property
    def contact_free(self) -> bool:
        """Whether the predictor is a simulator on which no contact can occur (the ``auto``
        settings' test: change detection and the rivals there, not on Hopper)."""
        return isinstance(self.predictor, BatchSimulator) and not self.predictor.contacts_possible

    @property
    def identity(self) -> bool:
        """Whether the predictor is the nominal robot (then one rollout serves both)."""
        return (
            not self.exact
            and bool((self.identifier.used_scales == 1.0).all())
            and not self.correction.trusted
            and (self.adaptation is None or self.adaptation.rounds == 0)
        )

    @property
    def gain(self) -> np.ndarray:
        """The actuator gains the predictor uses: the identified gear scales (1 where none is
        identified); for the ceiling, the true robot's gears over the nominal ones."""
        if self.exact and isinstance(self.predictor, BatchSimulator) and isinstance(self.nominal, BatchSimulator):
            true, nominal = self.predictor.model.actuator_gear[:, 0], self.nominal.model.actuator_gear[:, 0]
            return np.where(nominal != 0, true / np.where(nominal != 0, nominal, 1.0), 1.0)
        used = self.identifier.used_scales
        gains = np.ones(self.m)
        for k, i in enumerate(self._gears):
            gains[k] = used[i]
        return gains

    def tracking_error(self, measured: np.ndarray, expected: np.ndarray | None) -> float:
        """The RMS, in typical one-step changes, of the ``measured`` state minus the ``expected``
        one (the reference's first step planned at the last call; 0 where there is none)."""
        return 0.0 if expected is None else float(np.sqrt(np.mean((self.weight * (measured - expected)) ** 2)))

    def observe(
        self, st: ResidualState, x: np.ndarray, rest: np.ndarray, noisy: bool = False,
        measured: np.ndarray | None = None, censored: bool = False,
    ) -> tuple[np.ndarray, bool]:  # fmt: skip
        """Everything learns from the last step, ending at the measured ``x``: the delay first
        (:meth:`identify_delay`; not where the sensors are ``noisy``: on Hopper with noise 0.2
        the bank took a filtered robot for a delayed one, and there the gears-only model is
        retired too), then the physics (:meth:`learn`); nothing where ``x`` is partly
        ``censored`` (see :meth:`measure`), nor from the step after it.
        Returns the state to act on (``x`` itself, or where the innovation gate refused it, a
        glitch, the state predicted from the last step) and whether the gate refused it."""
        self.settle()
        if censored:  # neither this step nor the next, which starts from it, is known
            st.predicted_last = True
            return x, False
        with self._identifying():
            if not noisy:
                self.identify_delay(st, x, rest)
            elif self.identifier.simpler is not None:
                self.identifier.retire_simpler()
            gated = self.learn(st, x, measured)
        st.predicted_last = False
        if gated and st.last_state is not None and st.applied is not None:
            st.predicted_last = True  # act on (and continue from) the prediction instead
            return self.step(st.last_state, st.applied), True
        return x, gated

    def measure(
        self, st: ResidualState, s: np.ndarray, state: Any, rest: np.ndarray, sensor_var: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """This step's state from observation ``s`` (or the robot's measured ``state``), with
        noisy sensors (``sensor_var``) filtered, after everything learned from the step ending
        there (:meth:`observe`; ``rest``: what the robot applies before the first action): the
        state to act on (measured, filtered, or predicted in a glitch's place), its observation,
        and whether the innovation gate refused the measurement."""
        self.settle()  # the filter's prior is the predictor: as the last step's learning left it
        raw, censored = None, None  # with noisy sensors, the raw measurement beside the filtered state
        if state is not None:
            measured = self.robot.as_state(state)
        else:
            measured = self.nominal.state_of(s)[0]
            if st.last_state is not None:
                measured = self.nominal.unwrap(measured, st.last_state)
            if sensor_var is not None:
                raw, measured = measured, self.filtered(st, measured, s, sensor_var)
                s = self.nominal.obs_of(measured)[0]
            elif (censored := self.nominal.censored(s)) is not None:
                measured = self.past_the_clip(st, measured, censored)
        acted, gated = self.observe(st, measured, rest, sensor_var is not None, raw, censored is not None)
        return acted, (s if acted is measured else self.nominal.obs_of(acted)[0]), gated

    def past_the_clip(self, st: ResidualState, x: np.ndarray, censored: np.ndarray) -> np.ndarray:
        """``x`` read from an observation that clips some velocities at the clip (``censored``,
        :meth:`~dimctrl.robot.simulator.BatchSimulator.censored`): there the truth lies at or
        past the clip, so those coordinates are the last step's prediction where it lies past
        the clip on the same side, else the clip. Read as they are, Hopper's foot at -15 rad/s
        seen at -10 on the stronger motors (1.5x) took the gears model from 1.50 to 1.28 within
        eight steps, while the true model predicted those steps exactly."""
        if st.last_state is None or st.applied is None:
            return x
        predicted = self.step(st.last_state, st.applied)
        out = x.copy()
        side = np.sign(x[censored])
        out[censored] = side * np.maximum(np.abs(x[censored]), side * predicted[censored])
        return out

    def _identifying(self) -> contextlib.AbstractContextManager[Any]:
        """The simulator copies stepping with the model's own integrator, where
        ``identify_integrator`` asks for it (the copies may plan with a cheaper one)."""
        if self.config.identify_integrator == "same":
            return contextlib.nullcontext()
        stack = contextlib.ExitStack()
        for sim in (self.nominal, self.predictor):
            if isinstance(sim, BatchSimulator):
                stack.enter_context(sim.exactly())
        return stack

    def identify_delay(self, st: ResidualState, x: np.ndarray, rest: np.ndarray) -> bool:
        """Judge the candidate action delays on the last step, ending at the measured ``x``
        (before anything learns from it); where the delay in use moves, the actions in flight
        and the one applied are retimed, and the simpler model starts again (it is placed by
        one transition). The full physical identification is kept: what it learned
        under a wrong delay is outweighed within its window, and resetting it on a move was
        measured worse (InvertedDoublePendulum, motor 0.3x, fresh controllers, seeds 700-709:
        6 of 10 held with the reset, 7 of 10 without, as without the bank). Returns whether it
        moved.

        The bank steps with the model's own integrator where the copies plan with a cheaper
        one: the integrators' difference is no evidence about the delay (measured on
        InvertedDoublePendulum with an unannounced two-step delay, fresh controllers, seeds
        0-9, with the rule below: 7 of 10 held, 6 judged in Euler). Where the bank leaves open that the action in
        use had not reached the robot yet (:attr:`DelayEstimator.unsettled`), the physics
        does not learn from the step (:meth:`learn`)."""
        self.delays.unsettled = False
        if st.last_state is None or st.predicted_last or not st.sent or not self.delays.due(st.steps):
            return False
        # The predictor's own warm start untouched (on Hopper half the candidates on the twin).
        apart = getattr(self.predictor, "step_apart", self.predictor.step)
        step = self._step_apart if self._twin is not None else apart
        exactly = self.predictor.exactly() if isinstance(self.predictor, BatchSimulator) else contextlib.nullcontext()
        with exactly:  # the candidates judged by the model's own physics, its integrator's error no evidence
            moved = self.delays.observe(st.last_state, x, st.sent, rest, step, self.weight)
        if not moved:
            return False
        st.retime(self.delays.delay, rest)
        self.identifier.restart_simpler()
        return True

    def _step_apart(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The delay bank's candidates stepped with the parameters in use, leaving the
        predictor's own warm start untouched: the first half on its side ``MjData``
        (:meth:`BatchSimulator.step_apart`), the second on the identification's twin
        meanwhile (set to the same parameters, stepping with the predictor's integrator now)."""
        twin, predictor = self._twin, self.predictor
        assert twin is not None and isinstance(predictor, BatchSimulator)
        half, integrator = (len(states) + 1) // 2, int(predictor.model.opt.integrator)

        def second() -> np.ndarray:
            twin.physical.apply(self.identifier.used_scales)
            with twin.sim.integrating(integrator):
                return twin.sim.step(states[half:], actions[half:])

        first, rest = side_by_side(twin.pool, lambda: predictor.step_apart(states[:half], actions[:half]), second)
        return np.concatenate([first, rest])

    def learn(self, st: ResidualState, x: np.ndarray, measured: np.ndarray | None = None) -> bool:
        """Learn from the last step, ending at the measured state ``x`` (with noisy sensors the
        filtered one, ``measured`` the raw measurement the identification's trust is judged
        by); returns whether the innovation gate refused ``x`` (a glitch: nothing learns from
        it). Where learning is :attr:`deferred`, only the gate judges ``x`` here and the rest
        waits for :meth:`start_learning`."""
        if st.last_state is None or st.applied is None:
            return False
        # From a state put in a glitch's place, or a step the delay bank says the action may
        # not have reached yet: the gate only.
        learn = not st.predicted_last and not self.delays.unsettled and self._learns(st.steps)
        step = _Step(st.last_state, st.applied, x, measured, learn)
        if not self.deferred:
            return self._learn(step)
        with self._nominal_next(step) as nominal_next:
            step.nominal_next = resolved(nominal_next)
            step.judged = self.identifier.judge(
                self.predictor, self.physical, step.x_last, step.applied, x, self.weight, step.nominal_next
            )  # fmt: skip
        self._later = step
        return self.identifier.last_rejected

    @contextlib.contextmanager
    def _nominal_next(self, step: _Step) -> Iterator[np.ndarray | Future[np.ndarray]]:
        """The nominal robot's step from the last state (for the trust test), on the helper
        thread where the twin is in use (ahead of the twin's half of the probes); the nominal
        copy is free again only once it has ended."""
        nominal_next: np.ndarray | Future[np.ndarray]
        if self._twin is not None:
            nominal_next = self._twin.pool.submit(self.nominal.step_one, step.x_last, step.applied)
        else:
            nominal_next = self.nominal.step_one(step.x_last, step.applied)
        try:
            yield nominal_next
        finally:
            resolved(nominal_next)

    def start_learning(self) -> None:
        """The deferred part of the last :meth:`learn` (the sensitivities, the update, the model
        selection, the correction), started on the worker thread; :meth:`settle` waits for it."""
        step, self._later = self._later, None
        if step is None:
            return

        def work() -> float:
            # Not inside the one-BLAS-thread block (its products are small): entered from this
            # thread as well, the next call's linearisation ran with two BLAS threads now and
            # then and Hopper's actions varied from run to run (measured at the 7th-29th step).
            start = time.perf_counter()
            with self._identifying():
                self._learn(step)
            return (time.perf_counter() - start) * 1e6

        self._learning = worker().submit(work)

    def settle(self) -> float | None:
        """Wait for the deferred learning in flight, if any (its error, if it raised, is raised
        here); returns how long it took, in µs (None: none was in flight)."""
        learning, self._learning = self._learning, None
        if learning is None:
            return None
        self.deferred_us = learning.result()
        return self.deferred_us

    def _learn(self, step: _Step) -> bool:
        """:meth:`learn` on one step; with ``step.judged``, its gate passed already."""
        x_last, applied, x, measured, learn = step.x_last, step.applied, step.x, step.measured, step.learn
        if self.identifier.p:
            judged = step.nominal_next is not None and step.judged is not None
            with contextlib.nullcontext(step.nominal_next) if judged else self._nominal_next(step) as nominal_next:
                assert nominal_next is not None
                self.identifier.observe(
                    self.predictor, self.physical, x_last, applied, x, self.weight, nominal_next, learn, measured,
                    self._twin, step.judged,
                )  # fmt: skip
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

    def _learns(self, step: int) -> bool:
        """Whether the identification learns from the step ending at the episode's step ``step``
        (:attr:`PhysicsConfig.learn_every`), not only judges it."""
        physics = self.identifier.config
        every = physics.learn_every or 1
        if every == 1 or step <= physics.learn_settle:
            return True
        return self.identifier.rivals_compete or step % every == 0

    def filtered(self, st: ResidualState, measured: np.ndarray, s: np.ndarray, sensor_var: np.ndarray) -> np.ndarray:
        """The Kalman filter's state from a noisy measurement (observation ``s``)."""
        J = self.nominal.state_jacobian(s)
        R = (J * sensor_var) @ J.T + 1e-12 * np.eye(self.nx)
        prior = None
        if st.last_state is not None and st.applied is not None:
            prior = self.step(st.last_state, st.applied)
        return self.filter.update(measured, R, prior, st.open_loop_jacobian)

    def _adapted(self) -> None:
        """The predictor steps with the adaptation's network from now on."""
        if self.adaptation is not None and isinstance(self.predictor, LearnedSimulator):
            self.predictor.set_network(self.adaptation.twin.net)

    # -- the ceiling ----------------------------------------------------------------------

    def set_true_model(self, model: Any) -> None:
        """Predict with a copy of ``model`` from now on (the ceiling only)."""
        self.settle()
        if not self.exact or not isinstance(self.predictor, BatchSimulator):
            raise ControllerError("set_true_model is for the ceiling: build the controller with true_model=...")
        self.predictor.load_model(model)

    # -- what it learned, as one state ----------------------------------------------------

    def reset(self, keep_identification: bool = True) -> None:
        """Start an episode: the filter anew, the identification kept unless asked otherwise
        (where it detected a change in the last episode, as it stood before that:
        :attr:`PhysicsConfig.revert_changes`)."""
        self.settle()
        self._later = None
        if keep_identification and self.ready:
            if self.identifier.begin_episode():
                self.correction.reset(basis=self.identifier.used_scales)
            self.physical.apply(self.identifier.used_scales)  # the estimate, or with retrust nominal
        if not keep_identification:
            self._forget()
            if self.adaptation is not None:
                self.adaptation.reset()
                self._adapted()
        self.delays.reset(keep=keep_identification)
        self.filter.reset()

    def _forget(self) -> None:
        """The physical scales and the correction back to the nominal robot's."""
        self.identifier.reset()
        self.correction.reset(basis=self.identifier.used_scales)
        self.physical.apply(self.identifier.used_scales)

    def state_dict(self) -> dict[str, Any]:
        """The physical scales' recursive estimate, the correction's and the adaptation's."""
        self.settle()
        return {
            "parameters": [p.name for p in self.identifier.parameters],
            **self.identifier.state_dict(),
            "correction": self.correction.state_dict(),
            "adaptation": None if self.adaptation is None else self.adaptation.state_dict(),
            "filter": self.filter.state_dict(),
            **self.delays.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` (of a model of the same robot).

        Raises
        ------
        ControllerError
            If it is not a dict or names other parameters.
        """
        self.settle()
        if not isinstance(state, Mapping):
            raise ControllerError(f"an identification state is a dict (identification_state()), got {type(state)}")
        names = [p.name for p in self.identifier.parameters]
        if list(state.get("parameters", [])) != names:
            raise ControllerError(
                f"identification state for parameters {state.get('parameters')}; this one has {names}"
            )
        parts = ("parameters", "correction", "adaptation", "filter", "pending", "last_action", "delay")
        delay = state.get("delay", self.delays.delay)
        if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= self.delays.config.max_delay:
            raise ControllerError(
                f"identification state refused: delay {delay!r} is not a whole number in [0, "
                f"{self.delays.config.max_delay}]"
            )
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
        if state.get("filter") is not None:
            try:
                self.filter.load_state_dict(state["filter"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ControllerError(f"identification state refused: {exc}") from exc
        self.delays.delay = delay
