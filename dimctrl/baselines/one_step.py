r"""The paper's one-step residual controller, the baseline (seed paper, section 6).

Each step, with the measured observation :math:`s_k` and the action applied last
:math:`a_{k-1}`, the applied action is

.. math::

    a_k = \mathrm{sat}\big(a_{k-1} + \Delta a_{ff,k} + \Delta a_{e,k}\big),

where :math:`a_{ff}` is the pretrained policy's intended action :math:`a_d` corrected for
the identified real input gain (:math:`a_{ff} = L_{id}^{+} L\, a_d`, e.g. :math:`a_d / \gamma`
per actuator) and :math:`\Delta a_e` the residual increment from LQR or MPC. The sum is
integrated from the action actually applied after saturation (anti-windup), so the
residual itself is :math:`\rho_k = a_k - a_{ff,k}`. On the nominal robot (zero error,
identified gain one) the controller applies exactly the pretrained action.

**Reference and error.** The reference :math:`s_{d,k+1}` is the twin's response to the
*intended* action :math:`a_d` (not to the applied one: measured against the applied action
a gain mismatch never vanishes and the loop runs away). The twin is re-synchronised to the
measured state every ``resync_every`` steps (1: a one-step reference from the measured
state), and otherwise rolled forward with the intended actions. The error is
:math:`e_k = s_k - s_{d,k}`.

**Error models** (in coordinates normalised by the twin's typical one-step change and the
actuator half-range):

* ``"paper"``: :math:`e_{k+1} = e_k + B\,\Delta a_e + d` on at most ``m`` chosen error
  coordinates :math:`C e` (the paper's :math:`A = I`, which is stabilisable only there);
* ``"linearized"`` (default): with the identified real model
  :math:`s_{k+1} = f(s_k, a_{k-1}, a_k) + (L_{id} - L) a_k + c`, the error obeys
  :math:`e_{k+1} = A e_k + L_{id} \rho_k + (L_{id} a_{ff} - L a_d) + c + d` on all
  coordinates, where :math:`A` (the model's Jacobian) multiplies the error that survives a
  re-synchronisation. The residual target :math:`\rho_{ss}` is the Q-weighted least-squares
  cancellation of what the inputs can reach. With a one-step reference
  (``resync_every = 1``, the default) no error survives, the cost depends on
  :math:`z = \rho_{k-1} - \rho_{ss}` alone and LQR/MPC run on ``m`` states
  (:math:`x = W z`, :math:`x^+ = x + W \Delta a_e`, :math:`W^T W = B^T Q B + q_\rho I`);
  otherwise on :math:`x = [e; z]` with :math:`x^+ = [[A, B], [0, I]] x + [B; I] \Delta a_e`.

In both, :math:`d` is the one-step-lookback disturbance: the measured error minus what
the error model predicted for it. :math:`B = L_{id}` is the identified input matrix
(:class:`~dimctrl.baselines.identification.GainIdentifier`, on by default).

**Safety.** Increments are bounded (``du_max``), accumulated actions stay in the actuator
range, an MPC status other than solved falls back to the saturated LQR action, a
:class:`~dimctrl.controllers.supervisor.Supervisor` fades the residual out when it makes
things worse, and the output is always finite and inside the actuator range.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dimctrl.baselines.identification import GainIdentifier, IdentificationConfig
from dimctrl.baselines.lqr import GainCache, check_weights, dlqr, moved
from dimctrl.baselines.mpc import IncrementalMPC, MPCConfig
from dimctrl.baselines.twin import LocalModel, ModelTwin, SimulatorTwin, Twin, error_scale
from dimctrl.config import check_types
from dimctrl.controllers.limits import check_range, robot_range
from dimctrl.controllers.supervisor import Supervisor, SupervisorConfig
from dimctrl.errors import ControllerError, refuse_copy
from dimctrl.observations import check_single_observation
from dimctrl.small_linalg import cholesky_upper, solve

MODES = ("lqr", "mpc", "none")


def _clip(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(x, low), high)  # np.clip's dispatch costs more than the work here


def _mean_square(v: np.ndarray, inv_scale: np.ndarray) -> float:
    w = v * inv_scale
    return float(w @ w) / len(w)


ERROR_MODELS = ("paper", "linearized")


@dataclass(frozen=True)
class OneStepConfig:
    """Settings of the residual controller (weights in normalised units)."""

    mode: str = "lqr"
    """lqr, mpc, or none (no error feedback: the pretrained action, gain-corrected if identifying)."""
    error_model: str = "linearized"
    """paper (A = I on at most m coordinates) or linearized (A from the Jacobian, all coordinates)."""
    coords: tuple[int, ...] | None = None
    """Error coordinates regulated by the paper error model (default: chosen from B at reset)."""
    error_weight: tuple[float, ...] | None = None
    """Diagonal of Q per normalised error coordinate (default ones)."""
    input_weight: float = 1.0
    """R = input_weight * I on the normalised residual increment."""
    residual_weight: float = 0.1
    """Weight on rho - rho_ss in the linearized error model's state."""
    du_max: float = 0.1
    """Bound of each residual increment, as a fraction of the actuator range."""
    resync_every: int = 1
    """Re-synchronise the twin to the measured state every N steps (1: one-step reference)."""
    disturbance: bool = False
    """Use the one-step-lookback disturbance estimate d on top of the identified drift offset.
    Off by default: on perturbed InvertedDoublePendulum it chased model error and sensor noise
    (an earlier SAC policy, unfiltered: weak motor 0.5x 6273 with it, 9360 without; sensor
    noise 0.05: 633 vs 3398; the DIM-SAC policy, filter 0.1, motor 0.3x: 4739 vs 5673)."""
    disturbance_filter: float = 1.0
    """Weight of the newest lookback mismatch in d (1: the last step's alone; smaller: an
    exponential average, which does not chase measurement noise and model error)."""
    compensate: bool = True
    """Correct the intended action for the identified input gain (feedforward)."""
    cancel_drift: bool = False
    """Aim the linearized error model's residual at cancelling the identified drift offset too.
    Off by default: on the real tasks the offset is mostly model bias in directions the
    actuators reach only through the rest of the robot, and cancelling it pushed the
    InvertedDoublePendulum cart to the end of its rail (10 episodes each, with it / without:
    motor 0.3x 4318 / 5673, heavy poles 8287 / 9357, motor 2x 8297 / 9357; Hopper and
    Reacher within noise). On a plant where the drift is within the inputs' reach (the linear
    test bed) it removes the drift's tracking error."""
    gain_update: str = "riccati"
    """exact (dlqr every step), cached (dlqr when (A, B) moved by gain_tolerance) or riccati
    (one Riccati step per call from the last solution; see GainCache)."""
    gain_tolerance: float = 0.1
    """Relative change of (A, B) that triggers a new gain (cached) or new MPC matrices (mpc)."""
    gain_max_age: int = 200
    """Steps after which a cached gain is recomputed regardless."""
    mpc: MPCConfig = field(default_factory=MPCConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    def __post_init__(self) -> None:
        check_types(self)
        if self.mode not in MODES:
            raise ValueError(f"config field 'mode' must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.error_model not in ERROR_MODELS:
            raise ValueError(f"config field 'error_model' must be paper or linearized, got {self.error_model!r}")
        if self.gain_update not in ("exact", "cached", "riccati"):
            raise ValueError(f"config field 'gain_update' must be exact, cached or riccati, got {self.gain_update!r}")
        if not 0 < self.du_max <= 1:
            raise ValueError("config field 'du_max' must be in (0, 1]")
        if self.resync_every < 1:
            raise ValueError("config field 'resync_every' must be >= 1")
        if not 0 < self.disturbance_filter <= 1:
            raise ValueError("config field 'disturbance_filter' must be in (0, 1]")
        if self.input_weight <= 0 or self.residual_weight <= 0:
            raise ValueError("input_weight and residual_weight must be positive (R and the residual weight are PD)")


@dataclass(frozen=True)
class OneStepDiagnostics:
    """What happened in the last :meth:`OneStepController.compute` call."""

    step: int
    solver: str
    """lqr, osqp, or none."""
    status: str
    """Solver status ("solved", "lqr", a non-solved OSQP status, "faded out", ...)."""
    iterations: int
    solve_time: float
    """Seconds in the solver (dlqr or OSQP) this step."""
    compute_time: float
    """Seconds for the whole call."""
    fallback: bool
    """Whether the saturated LQR action replaced a non-solved MPC."""
    saturated: bool
    """Whether the residual was clipped (increment bound or actuator range)."""
    gain_recomputed: bool
    weight: float
    """Residual weight set by the supervisor (1 = full, 0 = pretrained action alone)."""
    supervisor_reason: str
    """Why the supervisor faded the residual out (empty while active)."""
    error_rms: float
    """RMS of the normalised error."""
    gain: np.ndarray | None
    """Identified per-actuator gain (identification mode gain)."""
    identification_resets: int
    intended: np.ndarray
    """The pretrained policy's action a_d."""
    residual: np.ndarray
    """rho = applied action - gain-corrected intended action (before the supervisor's weight)."""
    counts: dict[str, int]
    """Totals since construction: steps, fallbacks, saturated, gain recomputes, supervisor trips."""

    @property
    def tracking_error(self) -> float:
        """The field every controller's diagnostics share: here :attr:`error_rms`."""
        return self.error_rms

    @property
    def clipped(self) -> bool:
        """The field every controller's diagnostics share: here :attr:`saturated`."""
        return self.saturated


class OneStepController:
    """A pretrained policy plus a residual on the incremental error model.

    Parameters
    ----------
    policy : callable
        ``obs (n,) -> action (m,)``, the pretrained policy (deterministic).
    twin : Twin
        The nominal robot: :class:`~dimctrl.baselines.twin.ModelTwin`,
        :class:`~dimctrl.baselines.twin.SimulatorTwin` or
        :class:`~dimctrl.baselines.twin.LinearTwin`.
    action_low, action_high : array_like
        The actuator range (MuJoCo ctrlrange); finite.
    config : OneStepConfig
        Mode, error model, weights, bounds, identification, supervisor.
    linearizer : Twin, optional
        Where ``A`` and ``B`` come from when they should not come from ``twin`` (e.g. the
        learned model while the simulator is the reference); default ``twin``.

    Examples
    --------
    >>> ctrl = OneStepController.from_artifact("dim-sac-InvertedDoublePendulum-v5")  # doctest: +SKIP
    >>> obs, _ = env.reset(seed=0); ctrl.reset(obs)                                       # doctest: +SKIP
    >>> obs, *_ = env.step(ctrl.compute(obs))                                             # doctest: +SKIP
    """

    def __init__(
        self,
        policy: Callable[[np.ndarray], np.ndarray],
        twin: Twin,
        action_low: Any,
        action_high: Any,
        config: OneStepConfig | None = None,
        linearizer: Twin | None = None,
    ) -> None:
        self.config = config = config or OneStepConfig()
        self.policy, self.twin = policy, twin
        self.linearizer = linearizer or twin
        self.n, self.m = int(twin.obs_dim), int(twin.action_dim)
        if self.linearizer.obs_dim != self.n or self.linearizer.action_dim != self.m:
            raise ControllerError("the twin and the linearizer have different state or action widths")
        lo, hi = check_range(action_low, action_high, self.m, what="actuator range")
        if config.error_model == "linearized" and config.resync_every > 1 and not self.linearizer.can_linearize_state:
            raise ControllerError(
                "error_model='linearized' needs A = ds'/ds, which this twin cannot give (dependent observation "
                "coordinates); use error_model='paper' or a learned model as the linearizer"
            )
        self.low, self.high = lo, hi
        self._center, self._half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        self._scale, self._inv_scale = error_scale(twin)
        self._constant = self._inv_scale == 0.0  # left out of the error (see error_scale)
        self._eye_m = np.eye(self.m)
        self.identifier = GainIdentifier(self.n, self.m, config.identification)
        self.supervisor = Supervisor(config.supervisor)
        self._counts = {"steps": 0, "fallbacks": 0, "saturated": 0, "gain_recomputes": 0, "supervisor_trips": 0}
        self._gains: GainCache | None = None
        self._mpc: IncrementalMPC | None = None
        self._coords: np.ndarray | None = None
        self._ready = False
        self.diagnostics: OneStepDiagnostics | None = None

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_artifact(
        cls,
        path: Any,
        mode: str | None = None,
        env_id: str | None = None,
        twin: str = "learned",
        config: OneStepConfig | None = None,
        model_path: Any | None = None,
    ) -> OneStepController:
        """Build from a policy artifact that carries a dynamics model (``--algo dim-sac``).

        Parameters
        ----------
        path : path
            The artifact (or a training run folder holding ``policy/``).
        mode : str, optional
            lqr, mpc or none; overrides ``config.mode`` when given (default: the config's, lqr).
        env_id : str, optional
            The environment the controller will run on; must match the artifact's.
        twin : str
            learned (the deep incremental model) or simulator (the nominal MuJoCo simulator as
            the reference; the learned model still gives A where the simulator cannot): the
            vocabulary of ``ResidualConfig.twin``.
        config : OneStepConfig, optional
            Everything else.
        model_path : path, optional
            Take the dynamics model from this artifact instead (``dimctrl fit-model`` output,
            or another DIM-SAC artifact for the same environment), e.g. to pair a plain SAC
            policy with a model fitted offline.
        """
        from dimctrl.artifacts import load_model, load_policy
        from dimctrl.frozen import FrozenPolicy

        policy = load_policy(path, env_id)
        model = load_model(path if model_path is None else model_path, policy.env_id)
        config = config or OneStepConfig()
        if mode is not None:
            config = replace(config, mode=mode)
        model_twin = ModelTwin(model)
        if model_twin.obs_dim != policy.obs_dim or model_twin.action_dim != policy.action_dim:
            raise ControllerError("the artifact's model and policy have different observation or action widths")
        if twin == "learned":
            reference: Twin = model_twin
        elif twin == "simulator":
            reference = SimulatorTwin(policy.env_id, scale=model_twin.scale())
        else:
            raise ControllerError(f"twin must be 'learned' or 'simulator', got {twin!r}")
        linearizer = model_twin if config.error_model == "linearized" else None
        spec = policy.action_spec
        check_range(spec.low, spec.high, policy.action_dim, robot_range(policy.env_id), "policy's action range")
        return cls(FrozenPolicy(policy), reference, spec.low, spec.high, config, linearizer=linearizer)

    # -- the loop ----------------------------------------------------------------------------------

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise refuse_copy("OneStepController")

    def reset(self, obs: Any, state: Any = None, prev_action: Any | None = None) -> None:
        """Start an episode at observation ``obs``.

        ``state`` (the robot's measured state) is accepted for the controllers' common
        protocol and not used: the one-step error model lives in the observation. ``prev_action``
        is the action applied before the episode (default zeros, clipped
        into the actuator range, as MuJoCo's initial ``ctrl``). Checks the configuration
        at this point: weights, and stabilisability of the error model.
        """
        s = self._check(obs)
        a_prev = np.zeros(self.m) if prev_action is None else np.asarray(prev_action, float).reshape(-1)
        if a_prev.shape != (self.m,) or not np.all(np.isfinite(a_prev)):
            raise ControllerError(f"prev_action must be finite with shape ({self.m},)")
        self._a_prev = np.clip(a_prev, self.low, self.high)
        self._rho = np.zeros(self.m)
        self._saturated = False
        self._k = 0
        self._s_prev: np.ndarray | None = None
        self._pred_applied: np.ndarray | None = None  # nominal prediction for the last applied action
        self._L_prev: np.ndarray | None = None
        self._s_ref: np.ndarray | None = None  # reference for this step
        self._ref_a_prev = self._a_prev.copy()
        self._e_model: np.ndarray | None = None  # error model's prediction of this step's error (without d)
        self._e_prev: np.ndarray | None = None
        self._d = np.zeros(self.n)
        self.identifier.reset()
        self.supervisor.reset()
        if self.config.mode != "none":
            self._setup(s)
        self._ready = True

    def _setup(self, s: np.ndarray) -> None:
        cfg, m = self.config, self.m
        loc = self.linearizer.local(s, self._a_prev, with_A=self._needs_A)
        B_n = self._normalise_B(loc.B)
        q_e = self._error_weight()
        self._Qe = q_e
        if cfg.error_model == "paper":
            self._coords = self._choose_coords(B_n)
            Q = np.diag(q_e[self._coords])
            hint = (
                f"the paper error model (A = I) is stabilisable only on at most m = {m} coordinates that the "
                "inputs reach; choose other coords or use error_model='linearized'"
            )
            A0, B0 = np.eye(len(self._coords)), B_n[self._coords]
        elif self._reduced:
            self._coords = None
            Q = np.eye(m)
            hint = "the inputs reach no weighted error coordinate; check error_weight"
            A0, B0 = np.eye(m), self._reduced_B(B_n)
        else:
            self._coords = None
            Q = np.diag(np.concatenate([q_e, np.full(m, cfg.residual_weight)]))
            hint = "the inputs cannot reach an unstable error mode; check the model form (affine) and the weights"
            A0, B0 = self._augment(self._error_A(loc), B_n)
        R = cfg.input_weight * np.eye(m)
        check_weights(Q, R, Q.shape[0], m)
        dlqr(A0, B0, Q, R, hint)  # rejects an unstabilisable configuration with its reason
        self._gains = GainCache(
            Q, R, tolerance=cfg.gain_tolerance, max_age=cfg.gain_max_age, hint=hint, mode=cfg.gain_update
        )
        self._mpc_matrices: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if cfg.mode == "mpc" and cfg.mpc.soft_coords:
            states = len(self._coords) if self._coords is not None else (0 if self._reduced else self.n)
            if self._reduced or max(cfg.mpc.soft_coords) >= states:
                raise ControllerError(
                    "soft state bounds act on error coordinates held as MPC states: with error_model='paper' "
                    "they index the chosen coords, with 'linearized' they need resync_every > 1 (with a one-step "
                    f"reference the MPC state is the residual alone); got soft_coords={cfg.mpc.soft_coords}"
                )
        if cfg.mode == "mpc":
            du = 2.0 * cfg.du_max * np.ones(m)
            if self._mpc is None or self._mpc.n != Q.shape[0]:
                self._mpc = IncrementalMPC(Q.shape[0], m, Q, R, (-du, du), (-np.ones(m), np.ones(m)), cfg.mpc)
            else:
                self._mpc.reset()

    @property
    def _reduced(self) -> bool:
        """Linearized error model with a one-step reference: the error is a function of the residual."""
        return self.config.error_model == "linearized" and self.config.resync_every == 1

    def _reduced_B(self, B_n: np.ndarray, G: np.ndarray | None = None) -> np.ndarray:
        """``W`` with ``W' W = B' Q B + q_rho I``: the reduced model's input matrix (``G = B' Q B``)."""
        if G is None:
            G = B_n.T @ (self._Qe[:, None] * B_n)
        return cholesky_upper(G + self.config.residual_weight * self._eye_m)

    def _error_weight(self) -> np.ndarray:
        w = self.config.error_weight
        if w is None:
            return np.where(self._constant, 0.0, 1.0)
        q = np.asarray(w, float)
        if q.shape != (self.n,) or np.any(q < 0) or not np.all(np.isfinite(q)):
            raise ControllerError(f"error_weight must be {self.n} finite non-negative numbers, got {w}")
        return np.where(self._constant, 0.0, q)

    def _choose_coords(self, B_n: np.ndarray) -> np.ndarray:
        coords = self.config.coords
        if coords is not None:
            idx = np.asarray(coords, int)
            if idx.ndim != 1 or len(idx) == 0 or np.any((idx < 0) | (idx >= self.n)) or len(set(idx)) != len(idx):
                raise ControllerError(f"coords must be distinct indices of the {self.n} error coordinates: {coords}")
            return idx
        chosen: list[int] = []  # greedily the best-reached coordinates that keep C B full row rank
        for i in np.argsort(-np.linalg.norm(B_n, axis=1)):
            if self._constant[i]:
                continue
            trial = [*chosen, int(i)]
            if np.linalg.matrix_rank(B_n[trial], tol=1e-6) == len(trial):
                chosen = trial
            if len(chosen) == self.m:
                break
        return np.asarray(sorted(chosen), int)

    def compute(self, obs: Any, state: Any = None) -> np.ndarray:
        """The action for observation ``obs`` (``state`` is not used); call :meth:`reset` first.

        Returns
        -------
        ndarray
            ``(m,)`` action, finite and inside the actuator range.
        """
        if not self._ready:
            raise ControllerError("call reset(obs) before compute(obs)")
        start = time.perf_counter()
        s = self._check(obs)
        cfg, n, m = self.config, self.n, self.m
        seen = (s, self._a_prev) if getattr(self.policy, "incremental", False) else (s,)  # an incremental policy
        a_d = _clip(np.asarray(self.policy(*seen), float).reshape(-1), self.low, self.high)
        if a_d.shape != (m,) or not np.isfinite(a_d).all():
            raise ControllerError(f"the policy returned {a_d!r}; expected {m} finite numbers")
        loc = self.linearizer.local(s, self._a_prev, with_A=self._needs_A)
        ref_loc = loc if self.linearizer is self.twin else None

        # Identification from the last step: measured minus predicted for the applied action.
        if self._pred_applied is not None and self._L_prev is not None:
            self.identifier.update(s - self._pred_applied, self._L_prev, self._a_prev)
        L = loc.B
        L_id = self.identifier.corrected(L)
        offset = self.identifier.offset

        # Error of this step and the lookback disturbance.
        e = np.zeros(n) if self._s_ref is None else s - self._s_ref
        e_pred_full = None
        if self._e_model is not None:
            e_pred_full = self._e_model + self._d
            if cfg.disturbance:  # lookback, exponentially filtered (filter 1: the raw last-step mismatch)
                self._d = self._d + cfg.disturbance_filter * (e - self._e_model - self._d)
        err_rms = math.sqrt(_mean_square(e, self._inv_scale))
        model_err = naive_err = None
        if e_pred_full is not None and self._e_prev is not None:
            model_err = _mean_square(e - e_pred_full, self._inv_scale)
            naive_err = _mean_square(e - self._e_prev, self._inv_scale)

        # Gain-corrected feedforward.
        a_ff = self._feedforward(a_d, L, L_id)
        weight = self.supervisor.update(err_rms, model_err, naive_err, self._saturated)
        if self.supervisor.reason and weight <= 0.0:
            self._rho = np.zeros(m)  # faded out: fade back in later from no residual
        # a_{k-1} + da_ff while the residual is applied in full; re-saturated against the new
        # feedforward (anti-windup), so "no further residual" is always within the limits.
        base = _clip(a_ff + self._rho, self.low, self.high)
        self._rho = base - a_ff
        resync = self._k % cfg.resync_every == 0
        e_base = np.zeros(n) if resync else e

        solver, status, iters, solve_time, fallback, recomputed = "none", "pretrained", 0, 0.0, False, False
        du_e = np.zeros(m)
        if cfg.mode != "none" and not self.supervisor.reason:
            try:
                du_e, solver, status, iters, solve_time, fallback, recomputed = self._residual(
                    loc, L_id, a_d, a_ff, offset, e, e_base, base
                )
            except (ControllerError, np.linalg.LinAlgError) as exc:  # the linearisation became unusable here
                du_e, status = np.zeros(m), f"skipped: {exc}"
        elif self.supervisor.reason:
            status = "faded out"

        # Apply: integrate the residual from the saturated action (anti-windup), respect the bounds.
        du_bound = 2.0 * cfg.du_max * self._half
        du_e_c = _clip(du_e if np.isfinite(du_e).all() else np.zeros(m), -du_bound, du_bound)
        full = _clip(base + du_e_c, self.low, self.high)
        saturated = bool(
            np.any(np.abs(du_e_c) >= du_bound * (1 - 1e-6)) or np.any(np.abs(full - (base + du_e_c)) > 1e-12)
        )
        self._rho = full - a_ff
        action = _clip(a_d + weight * (full - a_d), self.low, self.high)
        if not np.isfinite(action).all():
            action, status = a_d.copy(), "non-finite action replaced by the pretrained one"

        # Book-keeping for the next step: the error model's prediction, reference, identification.
        if cfg.error_model == "paper":
            assert self._coords is not None
            e_model = e.copy()
            e_model[self._coords] = e[self._coords] + (L_id @ (full - base))[self._coords]
        else:
            A = loc.A if loc.A is not None else np.zeros((n, n))  # e_base = 0 whenever A is not computed
            e_model = A @ e_base + L_id @ action - L @ a_d + offset
        self._e_model, self._e_prev = e_model, e
        self._pred_applied = self._predict(loc, s, action)
        self._L_prev = L
        self._s_ref = self._reference(s, a_d, resync, ref_loc)
        self._ref_a_prev = a_d
        self._a_prev, self._saturated = action, saturated
        self._k += 1
        self._count(fallback, saturated, recomputed, weight)
        self.diagnostics = OneStepDiagnostics(
            step=self._k, solver=solver, status=status, iterations=iters, solve_time=solve_time,
            compute_time=time.perf_counter() - start, fallback=fallback, saturated=saturated,
            gain_recomputed=recomputed, weight=weight, supervisor_reason=self.supervisor.reason or "",
            error_rms=err_rms, gain=self.identifier.gain.copy() if cfg.identification.mode == "gain" else None,
            identification_resets=self.identifier.resets, intended=a_d, residual=self._rho.copy(),
            counts=dict(self._counts),
        )  # fmt: skip
        return action

    act = compute

    # -- pieces ------------------------------------------------------------------------------------

    def _check(self, obs: Any) -> np.ndarray:
        return check_single_observation(obs, self.n, "OneStepController")

    @property
    def _needs_A(self) -> bool:
        """A is needed only where an error survives a step: linearized, re-syncing less than every step."""
        cfg = self.config
        return cfg.mode != "none" and cfg.error_model == "linearized" and cfg.resync_every > 1

    def _error_A(self, loc: LocalModel) -> np.ndarray:
        """Normalised A of the linearized error model (0 when the twin re-syncs every step)."""
        if loc.A is None:
            return np.zeros((self.n, self.n))
        return self._normalise_A(loc.A)

    def _normalise_B(self, B: np.ndarray) -> np.ndarray:
        return B * self._half[None, :] / self._scale[:, None]

    def _normalise_A(self, A: np.ndarray) -> np.ndarray:
        return A * self._scale[None, :] / self._scale[:, None]

    def _augment(self, A_n: np.ndarray, B_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, m = self.n, self.m
        A_aug = np.zeros((n + m, n + m))
        A_aug[:n, :n], A_aug[:n, n:], A_aug[n:, n:] = A_n, B_n, np.eye(m)
        return A_aug, np.vstack([B_n, np.eye(m)])

    def _feedforward(self, a_d: np.ndarray, L: np.ndarray, L_id: np.ndarray) -> np.ndarray:
        cfg = self.config
        if not cfg.compensate or cfg.identification.mode == "off":
            return a_d
        if cfg.identification.mode == "gain":
            a_ff = a_d / self.identifier.gain
        else:
            a_ff = np.linalg.lstsq(L_id, L @ a_d, rcond=None)[0]
        return _clip(a_ff, self.low, self.high)

    def _residual(
        self,
        loc: LocalModel,
        L_id: np.ndarray,
        a_d: np.ndarray,
        a_ff: np.ndarray,
        offset: np.ndarray,
        e: np.ndarray,
        e_base: np.ndarray,
        base: np.ndarray,
    ) -> tuple[np.ndarray, str, str, int, float, bool, bool]:
        """The residual increment (physical units) and what the solver did.

        Three formulations, all ``x+ = A x + B du + d`` in normalised units:

        * paper: ``x = C e``, ``A = I``, ``B = C L_id``;
        * linearized with a one-step reference (``resync_every = 1``): the next error is
          ``e+ = B (rho - rho_ss) + r`` with ``rho_ss`` the Q-weighted least-squares target
          and ``r`` out of the inputs' reach (``B' Q r = 0``), so the cost only depends on
          ``z = rho - rho_ss``: ``x = W z``, ``A = I``, ``B = W``, ``W' W = B' Q B + q_rho I``
          (m states instead of n + m, same optimum);
        * linearized otherwise: ``x = [e; rho - rho_ss]``, ``A = [[A, B], [0, I]]``, ``B = [B; I]``.
        """
        cfg, n, m = self.config, self.n, self.m
        assert self._gains is not None
        B_n = self._normalise_B(L_id)
        d = self._d if cfg.disturbance else np.zeros(n)
        z: np.ndarray | None = None
        if cfg.error_model == "paper":
            assert self._coords is not None
            c = self._coords
            A_x, B_x = np.eye(len(c)), B_n[c]
            x = e[c] / self._scale[c]  # the paper's A = I: the error persists
            d_x = d[c] / self._scale[c]
        else:
            drift = offset if cfg.cancel_drift else 0.0
            drive = (L_id @ a_ff - loc.B @ a_d + drift + d) / self._scale  # pushes the error at rho = 0
            QB = self._Qe[:, None] * B_n
            G = B_n.T @ QB
            ridge = (1e-9 * np.trace(G) + 1e-12) * np.eye(m)  # G may be singular (unweighted reach)
            rho_ss = -solve(G + ridge, QB.T @ drive)
            z = self._rho / self._half - rho_ss
            if self._reduced:
                A_x, B_x = self._eye_m, self._reduced_B(B_n, G)
                x, d_x = B_x @ z, np.zeros(m)
            else:
                A_x, B_x = self._augment(self._error_A(loc), B_n)
                x = np.concatenate([e_base / self._scale, z])
                d_x = np.concatenate([drive + B_n @ rho_ss, np.zeros(m)])
        t0 = time.perf_counter()
        K, S = self._gains.gain(A_x, B_x)
        recomputed = self._gains.fresh
        if z is not None and self._reduced:  # coordinates of the matrices the gain belongs to
            x = self._gains.matrices[1] @ z
        lqr_du = -K @ x
        if cfg.error_model == "paper" and cfg.disturbance:
            lqr_du = lqr_du - np.linalg.lstsq(B_x, d_x, rcond=None)[0]
        solve_time = time.perf_counter() - t0
        if cfg.mode == "lqr":
            return lqr_du * self._half, "lqr", "lqr", 0, solve_time, False, recomputed
        assert self._mpc is not None
        snap = self._mpc_matrices
        update = snap is None or moved(A_x, B_x, snap[0], snap[1], cfg.gain_tolerance)
        if update:
            snap = self._mpc_matrices = (A_x, B_x, S)
        assert snap is not None
        if z is not None and self._reduced:
            x = snap[1] @ z
        base_n = (base - self._center) / self._half
        result = self._mpc.solve(snap[0], snap[1], x, d_x, base_n, snap[2], update_matrices=update)
        du = result.du if result.solved else lqr_du
        status, iters, fell_back = result.status, result.iterations, not result.solved
        return du * self._half, "osqp", status, iters, result.solve_time, fell_back, recomputed or update

    def _predict(self, loc: LocalModel, s: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The linearizer's prediction of the next state under the applied action."""
        if loc.exact:
            return loc.predict(self._a_prev, action)
        return self.linearizer.predict(s, self._a_prev, action)

    def _reference(self, s: np.ndarray, a_d: np.ndarray, resync: bool, loc: LocalModel | None) -> np.ndarray:
        """The twin's response to the intended action (from the measured state when re-syncing)."""
        if resync:
            if loc is not None and loc.exact:
                return loc.predict(self._a_prev, a_d)
            return self.twin.predict(s, self._a_prev, a_d)
        assert self._s_ref is not None
        return self.twin.predict(self._s_ref, self._ref_a_prev, a_d)

    def _count(self, fallback: bool, saturated: bool, recomputed: bool, weight: float) -> None:
        c = self._counts
        c["steps"] += 1
        c["fallbacks"] += int(fallback)
        c["saturated"] += int(saturated)
        c["gain_recomputes"] += int(recomputed)
        c["supervisor_trips"] = self.supervisor.trips
