r"""The residual's tracking problem along the predicted closed loop: :class:`ClosedLoop`.

The reference (the nominal closed loop rolled :math:`H` steps from the state), the prediction
(the real robot's closed loop without residual, through :class:`~dimctrl.controllers.model.RobotModel`),
their linearisation (the closed-loop Jacobians with the policy's feedback, the input matrices
and the policy's Jacobians, by forward differences in one batch) and the solve (OSQP MPC,
falling back to the clamped LQR plan or to no residual, ``ResidualConfig.fallback``; or that
plan alone). See
:mod:`dimctrl.controllers.horizon` for the method.
"""

from __future__ import annotations

import functools
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from dimctrl.controllers.config import ResidualConfig
from dimctrl.controllers.diagnostics import ResidualState
from dimctrl.controllers.facts import Actuators
from dimctrl.controllers.model import RobotModel
from dimctrl.controllers.solvers import HorizonMPC, feedback_gains, plan_clamped_lqr
from dimctrl.controllers.tracking import first_push_departs
from dimctrl.frozen import FrozenPolicy
from dimctrl.robot.simulator import BatchSimulator
from dimctrl.threads import helper, resolved, side_by_side

CAUTIOUS_GAIN = 1.5
"""The actuator gain a robot's first action assumes where a strong first push would topple it
(``ResidualConfig.initial_gain=None``): the plain gain correction's cautious prior
(:attr:`~dimctrl.baselines.identification.IdentificationConfig.initial_gain`)."""


@dataclass
class _Plan:
    """A solved plan, for the steps after it (``ResidualConfig.replan``): the residuals, the
    prediction and the reference it was solved along, its linearisation and input gain."""

    u: np.ndarray
    xb: list[np.ndarray]
    ref: list[np.ndarray]
    A: list[np.ndarray]
    B: list[np.ndarray]
    gain: np.ndarray
    age: int = 0
    gains: list[np.ndarray] | Future[list[np.ndarray]] | None = None
    """The LQR feedback gains (``replan_feedback``): made at the first kept step, or on the
    helper thread meanwhile where it is in use."""

    def feedback(self, Q: np.ndarray, R: np.ndarray) -> list[np.ndarray]:
        """The plan's LQR feedback gains (:func:`~dimctrl.controllers.solvers.feedback_gains`)."""
        gains = feedback_gains(self.A, self.B, Q, R) if self.gains is None else resolved(self.gains)
        self.gains = gains
        return gains

    def drop(self) -> None:
        """The plan is done with: gains not yet started on the helper thread are not made."""
        if isinstance(self.gains, Future):
            self.gains.cancel()


class ClosedLoop:
    """The policy in closed loop with the nominal and the predicted robot.

    Parameters
    ----------
    policy : callable
        The policy on batches (:func:`~dimctrl.policies.as_policy`).
    model : RobotModel
        The nominal simulator and the predictor.
    config : ResidualConfig
        Horizon, linearisation, effort, solver.
    value : FrozenMLP, optional
        The policy's value (the objective's terminal term).
    """

    def __init__(self, policy: Any, model: RobotModel, config: ResidualConfig, value: Any = None) -> None:
        self.policy, self.model, self.config, self.value = policy, model, config, value
        self.incremental = bool(getattr(policy, "incremental", False))
        if config.feedforward == "auto":  # the gears wherever a simulator predicts (not a learned twin)
            self.kind = "gears" if isinstance(model.predictor, BatchSimulator) else "none"
        else:
            self.kind = config.feedforward
        self.feedforward = self.kind != "none"
        self.replan = 1 if self.incremental else config.replan
        """Steps a plan is used at most (``ResidualConfig.replan``, resolved)."""
        self.n, self.m, self.nx = model.robot.obs_dim, model.robot.action_dim, model.robot.state_dim
        self._held: tuple[tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]], np.ndarray, int] | None = None
        self._plan: _Plan | None = None  # the last plan solved (replan)
        self.first_gain = 1.0  # the first action's gain, set by prepare
        side, predictor = model.side_thread, model.predictor
        simulators = isinstance(model.nominal, BatchSimulator) and isinstance(predictor, BatchSimulator)
        # The reference on the helper thread: the policy called from two threads (dimctrl's own
        # is plain NumPy; another only where asked), the prediction's observations off MjData.
        safe = side == "on" or (side == "auto" and isinstance(policy, FrozenPolicy))
        self._side_rollouts = simulators and safe and model.nominal.has_layout
        self._side_probes = model.side_physics

    def prepare(self, weight: np.ndarray, seed: int = 0) -> None:
        """The tracking and effort weights (the closed loop's state: x, and for an incremental
        policy the previous action, not tracked), and the first action's gain
        (``initial_gain``; where it is None, :data:`CAUTIOUS_GAIN` with the gears' feed-forward
        where a first push twice too strong sends the nominal closed loop away,
        :func:`~dimctrl.controllers.tracking.first_push_departs`, else 1)."""
        self.Q = np.diag(np.concatenate([weight**2, np.zeros(self.m if self.incremental else 0)]))
        self.R = self.config.effort * np.eye(self.m)
        gain = self.config.initial_gain
        if gain is None:
            nominal, gain = self.model.nominal, 1.0
            if self.kind == "gears" and isinstance(nominal, BatchSimulator) and not self.model.exact:
                gain = CAUTIOUS_GAIN if first_push_departs(nominal, self.policy, weight, seed) else 1.0
        self.first_gain = gain

    def set_actuators(self, act: Actuators) -> None:
        """The MPC for the actuators' range and slew."""
        cfg = self.config
        self._drop_plan()
        self._held = None
        self.mpc = HorizonMPC(
            cfg.horizon,
            self.m,
            act.low,
            act.high,
            act.slew,
            cfg.time_limit,
            max_iter=cfg.max_iter,
            active_set=cfg.qp_solver == "active-set",
        )

    def plan(
        self, st: ResidualState, act: Actuators, x: np.ndarray, s: np.ndarray, filtered: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, bool, list[float]]:
        """One step's plan from the state ``x`` (observation ``s``): the pretrained action, the
        residual ``u_0``, the reference's next state, the solver's status, whether it fell back
        (``ResidualConfig.fallback``, or with anything non-finite to no residual), and the clock after the
        rollouts, the linearisation and the solve. ``filtered``: keep the predictor's open-loop
        Jacobian for the state filter's next step."""
        gain = self.input_gain(st)  # once per plan: the same over the horizon
        ref, xb, actions, outputs, ref_outputs = self.rollouts(st, act, act.limited, x, s, gain)
        t_roll = time.perf_counter()
        A, B, F = self.linearisation(st, act, xb, actions, outputs, gain)
        if filtered:  # the filter's model for the next step
            st.open_loop_jacobian = (A[0] - B[0] @ F[0])[: self.nx, : self.nx]
        g = self.terminal_gradient(xb[-1])  # the value's gradient, if the objective has one
        t_jac = time.perf_counter()
        d = [xb[j + 1] - ref[j + 1] for j in range(self.config.horizon)]
        if self.incremental:  # and the deviation of the policy's own previous action
            d = [np.concatenate([dj, outputs[j] - ref_outputs[j]]) for j, dj in enumerate(d)]
            st.policy_output = outputs[0]
        u, status, fallback = np.zeros((self.config.horizon, self.m)), "non-finite", True  # the pretrained action
        try:
            distinct = {id(M): M for M in (*A, *B, *F)}.values()  # held matrices repeat over the horizon
            finite = g is None or np.isfinite(g).all()
            if finite and np.isfinite(d).all() and all(np.isfinite(M).all() for M in distinct):
                u, status, fallback = self.solve(st, act, A, B, d, F, actions, g)
        except np.linalg.LinAlgError:  # a predictor gone stiff
            status = "singular"
        u0 = u[0]
        self._drop_plan()
        if self.cautious(st):  # nothing learned yet: the gain correction's prior, not the full push
            u0, status, fallback = actions[0] / self.first_gain - actions[0], "cautious", False
        elif self.replan > 1 and not fallback and np.isfinite(u).all():
            self._plan = _Plan(u, xb, ref, A, B, gain)
            if self.config.replan_feedback and (self._side_rollouts or self._side_probes):
                # Made on the helper thread while the robot moves and the next step identifies.
                self._plan.gains = helper().submit(feedback_gains, A, B, self.Q, self.R)
        return actions[0], u0, ref[1], status, fallback, [t_roll, t_jac, time.perf_counter()]

    def plan_step(
        self, st: ResidualState, act: Actuators, x: np.ndarray, s: np.ndarray, filtered: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, bool, list[float]]:
        """:meth:`reuse` where the last plan still holds (status ``reused``, no rollouts, Jacobians
        or solve), else :meth:`plan`; returns as :meth:`plan` does."""
        reused = self.reuse(st, act, x, s) if self.replan > 1 else None
        if reused is None:
            return self.plan(st, act, x, s, filtered)
        now = time.perf_counter()
        return reused[0], reused[1], reused[2], "reused", False, [now, now, now]

    def reuse(self, st: ResidualState, act: Actuators, x: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """The last plan's next residual, where it still holds (``replan``): at most
        ``replan - 1`` steps after it was solved, no action in flight, and the measured state
        ``x`` within ``replan_tolerance`` (root mean square, weighted by the typical one-step
        changes) of where the plan predicted it, the residuals' effect included. Returns the
        pretrained action at ``x`` (observation ``s``; the plan's feed-forward), the residual
        (with ``replan_feedback`` corrected by the plan's LQR gain for the state's distance
        from the prediction) and the reference's next state, or None: plan again."""
        plan, cfg = self._plan, self.config
        if plan is None or st.pending or plan.age + 1 >= min(self.replan, cfg.horizon):
            self._drop_plan()
            return None
        k = plan.age + 1
        delta = np.zeros(self.nx)  # the residuals' effect on the predicted state, to first order
        for j in range(k):
            delta = plan.A[j] @ delta + plan.B[j] @ plan.u[j]
        off = self.model.weight * (x - plan.xb[k] - delta)
        if not float(np.sqrt(np.mean(off * off))) <= cfg.replan_tolerance:
            self._drop_plan()
            return None
        plan.age = k
        u = plan.u[k]
        if cfg.replan_feedback:  # the plan's LQR correction of the measured deviation from it
            u = u - plan.feedback(self.Q, self.R)[k] @ (x - plan.xb[k] - delta)
        command = self.policy_actions(s[None], None)[0]
        pretrained = act.one(command / plan.gain if self.feedforward else command, st.last_action)
        return pretrained, u, plan.ref[k + 1]

    @property
    def fallback(self) -> str:
        """What acts where OSQP does not solve now (``ResidualConfig.fallback`` resolved): with
        ``auto``, ``gain`` while the identification is young where no contact can occur (its
        rival models still compete: the full model's first ``PhysicsConfig.rival_steps``
        updates, and as many after a detected change), else ``lqr``; the ceiling's ``lqr``."""
        if self.config.fallback != "auto":
            return self.config.fallback
        model = self.model
        young = model.contact_free and not model.exact and model.identifier.p > 0 and model.identifier.rivals_compete
        return "gain" if young else "lqr"

    def cautious(self, st: ResidualState) -> bool:
        """Whether this step's action is the pretrained one over the first action's gain (see
        :meth:`prepare`): an episode's first step before the identification's first update,
        not for the ceiling."""
        model = self.model
        return (
            self.first_gain != 1.0 and st.steps == 0 and not model.exact and model.identifier.updates == 0
            and model.identifier.p > 0
        )  # fmt: skip

    def linearisation(
        self, st: ResidualState, act: Actuators, xb: list[np.ndarray], actions: np.ndarray, outputs: np.ndarray,
        gain: np.ndarray,
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:  # fmt: skip
        """:meth:`linearize`, or the last step's linearisation held (``relinearize``: for that
        many steps at most, while the identified parameters in use stay within 1% of those it
        was made with; the MPC then reuses its matrices without a new factorisation)."""
        if self.config.relinearize == 1:  # the default: nothing to hold, nothing to compare
            return self.linearize(st, act, xb, actions, outputs, gain)
        used = np.concatenate([self.model.identifier.used_scales, gain, [float(self.model.correction.trusted)]])
        if self._held is not None:
            (held, made_with, age) = self._held
            if age < self.config.relinearize and bool(np.all(np.abs(used - made_with) <= 0.01 * np.abs(made_with))):
                self._held = (held, made_with, age + 1)
                return held
        fresh = self.linearize(st, act, xb, actions, outputs, gain)
        self._held = (fresh, used, 1)
        return fresh

    def reset(self) -> None:
        """An episode's start: no linearisation held, the MPC without a warm start."""
        self._drop_plan()
        self._held = None
        self.mpc.reset()

    def _drop_plan(self) -> None:
        """No plan kept from now on."""
        if self._plan is not None:
            self._plan.drop()
        self._plan = None

    def input_gain(self, st: ResidualState) -> np.ndarray:
        """``feedforward``: the robot's input gain per actuator (the identified gears, or the last
        linearisation's; 1 before one, and without a feedforward)."""
        if self.kind == "gears":
            return self.model.gain
        return np.ones(self.m) if st.input_gain is None else st.input_gain

    def previous(self, st: ResidualState) -> np.ndarray:
        """An incremental policy's previous action: its own last output (its rest before the first)."""
        last = st.policy_output
        return last if last is not None else np.asarray(self.policy.rest, float)

    def policy_actions(self, obs: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        """The pretrained actions for observations ``(B, n)`` (previous actions ``(B, m)``, used
        by an incremental policy only)."""
        return np.asarray(self.policy(obs, prev) if self.incremental else self.policy(obs))

    def rollouts(
        self, st: ResidualState, act: Actuators, limited: bool, x: np.ndarray, s: np.ndarray,
        gain: np.ndarray | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """The nominal closed loop (reference) and the predicted real one, H steps from ``x``:
        their states, the predicted applied actions, and the policy's outputs along the
        prediction and along the reference. ``gain``: the feed-forward's input gain (default
        :meth:`input_gain`)."""
        prev = self.previous(st) if self.incremental else np.zeros(self.m)  # unused by an absolute policy
        if not limited and self.model.identity:  # the predictor is the nominal robot: one rollout serves both
            ref, ref_outputs = self._reference(x, s, prev)
            return ref, list(ref), ref_outputs, ref_outputs, ref_outputs
        divide = (self.input_gain(st) if gain is None else gain) if self.feedforward else None
        if self._side_rollouts:  # two chains: the reference on the helper thread meanwhile
            first = self.policy_actions(s[None], prev[None])[0]  # where the two start together
            # The nominal copy is free again only once its chain has ended.
            prediction = functools.partial(self._prediction, st, act, x, first, divide)
            reference = functools.partial(self._reference, x, s, prev, first)
            predicted, referenced = side_by_side(helper(), prediction, reference)
            (xb, actions, outputs), (ref, ref_outputs) = predicted, referenced
            return ref, xb, actions, outputs, ref_outputs
        H = self.config.horizon
        ref, xb = [x], [x]
        actions = np.empty((H, self.m))
        previous, nominal, step = st.last_action, self.model.nominal, self.model.step
        both = np.empty((2, H, self.m))  # the policy's outputs, along the reference and the prediction
        prevs = np.array([prev, prev])
        for j in range(H):  # both in one batch of the policy (one state at the start, where they meet)
            if j == 0:
                both[:, 0] = self.policy_actions(s[None], prevs[:1])
                prevs = both[:, 0]
            else:
                prevs = both[:, j] = self.policy_actions(nominal.obs_of(np.array([ref[j], xb[j]])), prevs)
            command = both[1, j] if divide is None else both[1, j] / divide
            actions[j] = previous = act.one(command, previous)  # the robot's actuators
            ref.append(nominal.step_one(ref[j], both[0, j]))
            xb.append(step(xb[j], actions[j]))
        return ref, xb, actions, both[1], both[0]

    def _reference(
        self, x: np.ndarray, s: np.ndarray, prev: np.ndarray, first: np.ndarray | None = None
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """The nominal closed loop from ``x`` (observation ``s``; ``first``: the policy's output
        there, where already known): its states and the policy's outputs."""
        H, nominal = self.config.horizon, self.model.nominal
        ref, outputs = [x], np.empty((H, self.m))
        for j in range(H):
            if j == 0 and first is not None:
                outputs[0] = prev = first
            else:
                seen = (s if j == 0 else nominal.obs_of(ref[j])[0])[None]
                outputs[j] = prev = self.policy_actions(seen, prev[None])[0]
            ref.append(nominal.step_one(ref[j], outputs[j]))
        return ref, outputs

    def _prediction(
        self, st: ResidualState, act: Actuators, x: np.ndarray, first: np.ndarray, divide: np.ndarray | None
    ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """The predicted real closed loop without residual from ``x`` (the policy's output there
        ``first``): its states, the applied actions (``divide``: the feed-forward's input gain)
        and the policy's outputs. Observations by the nominal robot's layout or observer."""
        H, nominal, step = self.config.horizon, self.model.nominal, self.model.step
        xb, actions, outputs = [x], np.empty((H, self.m)), np.empty((H, self.m))
        previous, prev = st.last_action, first
        for j in range(H):
            prev = outputs[j] = first if j == 0 else self.policy_actions(nominal.obs_of(xb[j]), prev[None])[0]
            command = prev if divide is None else prev / divide
            actions[j] = previous = act.one(command, previous)  # the robot's actuators
            xb.append(step(xb[j], actions[j]))
        return xb, actions, outputs

    def jacobians(
        self, st: ResidualState, act: Actuators, x: np.ndarray, x_next: np.ndarray, a: np.ndarray, prev: np.ndarray,
        gain: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """At ``(x, a)``, by forward differences in one batch: the closed-loop Jacobian
        ``d/dx [f(x, pi(obs(x))) + c(x, pi(obs(x)))]`` (policy feedback included), the input
        matrix ``d f / d a`` and the policy's Jacobian ``F = d pi(obs(x)) / d x`` (from the same
        probes); ``x_next`` is the unperturbed prediction. For an incremental policy (``prev``
        its previous output) ``A`` and ``F`` are of the state ``(x, prev)``: ``A`` also holds
        ``d/dprev`` and the rows of the policy's next output, ``F`` is ``(m, nx + m)``; ``B``
        is the state's rows only. ``gain``: the feed-forward's input gain (default
        :meth:`input_gain`)."""
        gain = self.input_gain(st) if gain is None else gain
        h, hu = self.config.fd_step, self.config.fd_step * (act.high - act.low)
        nx, m = self.nx, self.m
        probes = x[None] + h * np.eye(nx)
        obs = self.model.nominal.obs_of(np.concatenate([x[None], probes]))
        prevs = None
        if self.incremental:  # and the previous action's probes, at x
            obs = np.concatenate([obs, np.repeat(obs[:1], m, 0)])
            prevs = np.concatenate([np.repeat(prev[None], nx + 1, 0), prev[None] + np.diag(hu)])
        seen = self.policy_actions(obs, prevs)
        if self.feedforward:
            seen = seen / gain[None]
        pi, a_probes, p_probes = seen[0], seen[1 : nx + 1], seen[nx + 1 :]
        states = np.concatenate([probes, np.repeat(x[None], m + len(p_probes), 0)])
        pushes = np.concatenate([a_probes, a[None] + np.diag(hu), p_probes])
        predictor, at = self.model.predictor, self.model.correction(x[None], a[None])[0]
        if "jacobians" in self.config.fast_probes and isinstance(predictor, BatchSimulator) and predictor.fast_probes:
            # The probes and their base by semi-implicit Euler (Hopper's RK4: 87 -> 25 µs a step).
            stepped = self._probed(np.concatenate([x[None], states]), np.concatenate([a[None], pushes]), True)
            uncorrected, nxt = stepped[0], stepped[1:]
            x_next = uncorrected + at
        else:
            nxt, uncorrected = self._probed(states, pushes, False), x_next - at
        A = (nxt[:nx] + self.model.correction(probes, a_probes) - x_next[None]).T / h
        B = (nxt[nx : nx + m] - uncorrected[None]).T / hu[None, :] + self.model.correction.action_jacobian
        if self.kind == "input-matrix":  # the robot's input gain: its input matrix against the nominal one
            pushed = self.model.nominal.step(
                np.repeat(x[None], self.m + 1, 0), a[None] + np.vstack([np.zeros(self.m), np.diag(hu)])
            )
            B_nominal = (pushed[1:] - pushed[:1]).T / hu[None, :]
            gain = np.sum(B * B_nominal, 0) / np.maximum(np.sum(B_nominal * B_nominal, 0), 1e-30)
            st.input_gain = np.clip(gain, 0.1, 10.0)
        F = (a_probes - pi[None]).T / h
        if not self.incremental:
            return A, B, F
        at_x = np.repeat(x[None], m, 0)
        A_prev = (nxt[nx + m :] + self.model.correction(at_x, p_probes) - x_next[None]).T / hu[None, :]
        F = np.hstack([F, (p_probes - pi[None]).T / hu[None, :]])
        # The policy's next output is its action before the feedforward's division.
        output = F * gain[:, None] if self.feedforward else F
        return np.block([[A, A_prev], [output]]), B, F

    def _probed(self, states: np.ndarray, pushes: np.ndarray, fast: bool) -> np.ndarray:
        """The predictor's step of the probes (half of them on the helper thread, where used)."""
        predictor = self.model.predictor
        if not isinstance(predictor, BatchSimulator):
            return predictor.step(states, pushes)
        if self._side_probes:
            return predictor.step_split(states, pushes, fast, helper())
        return predictor.step(states, pushes, fast=fast)

    def linearize(
        self, st: ResidualState, act: Actuators, xb: list[np.ndarray], actions: np.ndarray, outputs: np.ndarray,
        gain: np.ndarray | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:  # fmt: skip
        """Closed-loop Jacobians, input matrices and policy Jacobians along the prediction
        (``outputs``: an incremental policy's along it; ``gain``: as in :meth:`jacobians`)."""
        cfg, H = self.config, self.config.horizon
        last = st.last_action if st.last_action is not None else actions[0]
        Acl: list[np.ndarray] = []
        Bs: list[np.ndarray] = []
        Fs: list[np.ndarray] = []
        stride = 1 if cfg.linearize == "each" else H
        for j in range(H):
            if j % stride == 0:
                a_prev = last if j == 0 else actions[j - 1]
                own = (self.previous(st) if j == 0 else outputs[j - 1]) if self.incremental else a_prev
                A, B, F = self.jacobians(st, act, xb[j], xb[j + 1], actions[j], own, gain)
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

    def terminal_gradient(self, x_last: np.ndarray) -> np.ndarray | None:
        """``-terminal_value * dV/dx`` at the predicted last state (None without a value)."""
        if self.value is None:
            return None
        _, dv = self.value.with_jacobian(self.model.nominal.obs_of(x_last)[0], slice(0, self.n), slice(0, 1))
        return -self.config.terminal_value * (dv @ self.model.nominal.obs_jacobian(x_last))[0]

    def solve(
        self, st: ResidualState, act: Actuators, A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray],
        F: list[np.ndarray], actions: np.ndarray, g: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str, bool]:  # fmt: skip
        """The residuals ``(H, m)`` over the horizon, the solver's status and whether it fell back."""
        cfg = self.config
        if cfg.mode in ("none", "gain"):
            return np.zeros((cfg.horizon, self.m)), "off", False
        status = "lqr"
        if cfg.mode == "mpc":
            previous = st.last_action if st.last_action is not None else actions[0]
            result = self.mpc.solve(A, B, d, self.Q, self.R, F, actions, previous, terminal_gradient=g)
            if result.solved:
                return result.u, result.status, False
            if self.fallback == "gain":  # no residual: the pretrained action through the feed-forward
                return np.zeros((cfg.horizon, self.m)), result.status, True
            status = result.status  # fall back to the LQR plan
        # The plan keeps the applied actions inside the actuator range (control-limited DDP's
        # clamping). Started from no actuator held: warm-started from the last step's held set
        # (shifted) the passes cycled on 12% of Hopper's solves and returned plans costing up to
        # 1000x the box-constrained optimum (the cold start: none 10% above it, and fewer passes).
        u, _, _ = plan_clamped_lqr(A, B, d, self.Q, self.R, F, actions, act.low, act.high, terminal_gradient=g)
        return u, status, cfg.mode == "mpc"
