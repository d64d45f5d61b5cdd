"""The horizon residual's settings, built at the CLI's edge (or by the user) and passed down."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dimctrl.config import check_types
from dimctrl.controllers.supervisor import SupervisorConfig
from dimctrl.estimators.adaptation import AdaptationConfig
from dimctrl.estimators.correction import CorrectionConfig
from dimctrl.estimators.delay import DelayConfig
from dimctrl.estimators.physics_id import PhysicsConfig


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
    relinearize: int = 1
    """Linearise at most every this many steps: between, the last linearisation is held (and
    the MPC's matrices with it, no new factorisation) while the identified parameters in use
    stay within 1% of those it was made with. 1 (the default): at every step. A speed knob
    with a measured cost (setting ``h-mpc-held``, 3): median latency, side by side, IDP 2.2 ->
    1.9 ms and Hopper 6.7 -> 5.3 ms (the Jacobians' 0.3 and 1.5 ms, and a third of the solve,
    on two steps of three); Reacher's estimate moves by more than 1% on half its steps, which
    then linearise anyway. On InvertedDoublePendulum (MPC, seeds 0-9, 1000 OSQP iterations;
    recovery kept / fresh, every step / every third) the cells held but where the actuators
    bind: the narrow range 0.50 / 0.25 against 0.50 / 0.00, the slew limit 0.17 / 0.17
    against 0.17 / 0.00, and added armature 0.98 / 0.67 against 0.85 / 0.70; every second
    step lost the same two fresh cells."""
    replan: int = 3
    """Solve a new plan at most every this many steps: between, the last plan's residuals are
    applied on top of the pretrained action at the measured state (whose feedback the plan's
    closed-loop linearisation holds), corrected for the state's distance from the plan's
    prediction (``replan_feedback``), while that distance stays within ``replan_tolerance``,
    the residuals' effect included to first order; an incremental policy plans at every step.
    1: a plan at every step (setting ``h-mpc-each-step``). Measured with 3 before the
    feedback (MPC, seeds 0-9, 1000 OSQP iterations, kept / fresh): InvertedDoublePendulum
    under 20x damping 0.90 / 0.90 -> 1.00 / 1.00, its other cells and InvertedPendulum's
    unchanged, Reacher's within 0.02 by the distance; the median call (``dimctrl bench
    controller-latency``, side by side with every step) Reacher 3498 -> 1893 µs,
    InvertedPendulum 2056 -> 987, InvertedDoublePendulum 2544 -> 2405 (48% of its calls keep
    a plan). On Hopper only with the feedback: without it (setting ``h-mpc-replan3``) the
    stronger motors kept fell 0.04 -> -0.29 at 20 episodes, below the gain correction's 0.43
    by -0.72 +- 0.28; with it see ``replan_feedback``."""
    replan_feedback: bool = True
    """Between plans (``replan``), correct the kept residual for where the robot is: ``u_k -
    K_k e_k``, with ``e_k`` the measured state's distance from the plan's prediction (the
    residuals' effect included, to first order) and ``K_k`` the time-varying LQR gains of the
    plan's own linearisation and weights (:func:`~dimctrl.controllers.solvers.feedback_gains`,
    made at the plan's first kept step); the ancillary feedback of a tube MPC. False: the
    plan's residual as it is, the pretrained policy's own feedback at the measured state alone
    answering the difference (setting ``h-mpc-replan3``). On the nominal robot it answers the
    copies' Euler steps missing the robot's RK4 ones (InvertedDoublePendulum: residuals up to
    4e-4 where there were none). Measured (MPC, 1000 OSQP iterations, recovery kept / fresh;
    ``docs/results/horizon``): Hopper, planning every step before, at 20 episodes (seeds 0-19)
    the stronger motors 0.04 / 0.06 -> -0.08 / 0.47 (without the feedback -0.29 / 0.21), the
    slew limit 0.26 / 0.01 -> 0.21 / 0.23, the randomised robot -0.04 / 0.12 -> 0.10 / 0.01,
    the three changes within an episode within 0.07, the heavy torso -0.07 / -0.05 and the
    weaker motors 0.01 / 0.04 (the gain correction 0.01 and 0.06; the heavy torso passing the
    bar by its interval alone, -0.08 +- 0.03); at 10 episodes the lighter torso 1.31 / 1.44
    -> 1.72 / 1.22, the vertical damper 0.00 / 0.00 -> 0.41 / 0.44, the nominal robot +3.4%;
    and the median call 7134 -> 3107 µs (59% of the calls keep a plan). InvertedDoublePendulum: every
    episode held or fell as before (returns within 1.2, 9 with sensor noise); InvertedPendulum's
    returns to the step; Reacher within 0.01 by the distance but for the exempt stronger motors
    kept (a summed distance of 3.47 -> 4.30, the pretrained policy's 3.77)."""
    replan_tolerance: float = 0.05
    """Largest root-mean-square distance, in typical one-step changes, of the measured state
    from the plan's prediction at which the plan is kept (``replan``). Measured: 0.1 and 0.2
    lost one of three 300-step InvertedDoublePendulum episodes under 20x damping that 0.05
    held; 0.01 kept a third fewer plans."""
    fd_step: float = 1e-4
    """Finite-difference step of the state Jacobian (observation units)."""
    identify_integrator: Literal["judged", "same", "model"] = "judged"
    """What the identification steps with (the parameters' error at the estimate and their
    sensitivities, the nominal prediction it is judged against, the correction; the delay
    bank's candidates always step with the model's own): ``judged`` (the default) the robot's
    steps judged against the model's own integrator, the sensitivities stepped as the copies
    plan (a quarter of the work where they plan in Euler; the estimate is where the exact
    error vanishes, whatever integrates the sensitivities); ``model`` all of it with the
    model's own; ``same`` all of it with the copies' integrator. Judged by the copies' Euler
    steps, the identification reads part of the integrators' difference as a change of the
    robot: InvertedDoublePendulum's motor at 0.5 was read as 0.458 (``same``), 0.508
    (``judged``) and 0.500 (``model``) after 40 steps, InvertedPendulum's as 0.375, 0.535 and
    0.500, and InvertedPendulum's nominal motor as 0.75 by ``same``. Where the copies plan
    with the model's own integrator (Hopper) the three are one. The settings are
    ``h-mpc-euler-identified`` (``same``) and ``h-mpc-exact-identified`` (``model``)."""
    side_thread: Literal["auto", "on", "off"] = "auto"
    """Use a second core (:func:`~dimctrl.threads.helper`, one persistent thread): the
    reference rolls there while this thread rolls the prediction, each a chain of one-row
    policy calls, half the Jacobians' probes step there on a second ``MjData``, and half the
    identification's probes and the delay bank's candidates on a second copy of the predictor
    (its own model, each probe's parameters written there; Hopper's kept calls about 450 µs
    faster, ``docs/controller.md``). ``auto``:
    where the simulator copies plan with RK4 (Hopper: median 6.0 -> 4.9 ms), the reference
    only where the policy is a dimctrl policy (plain NumPy, safe to call from two threads) and
    the observation needs no ``MjData`` (a layout's robot); ``on``: on any simulator copies
    (Euler ones too), the reference with any policy (one that can be called from two threads
    at once) where the observation needs no ``MjData``; ``off``:
    one thread, the reference and the prediction in one two-row batch of the policy per step
    (where a step is cheap, the Euler copies of InvertedDoublePendulum, 15 µs, the threads'
    handing over costs more than they overlap: 3.0 -> 3.2 ms). The threads' timing changes no
    number (each chain and each half of the probes steps on its own ``MjData``); the two ways of
    batching the policy differ in the float32 network's last digits, and through contacts a
    probe stepped on another ``MjData`` differs at the constraint solver's tolerance (its warm
    start is that ``MjData``'s own)."""
    deferred_learning: Literal["auto", "on", "off"] = "auto"
    """Learn from a step after its action is sent: each call judges the measured state by the
    innovation gate (and the delay bank) at once, acts, and leaves the identification's
    sensitivities, its update and the model selection to a worker thread
    (:func:`~dimctrl.threads.worker`) while the robot moves; the next call waits for them
    first (:meth:`ResidualController.settle`), so the numbers do not depend on the threads'
    timing. The plan of step :math:`k` then uses the estimate learned from the steps up to
    :math:`k - 1`'s, one step older, as real-time MPC prepares during the control period what
    it can (the action's latency is what the robot waits for; the work of a period still has
    to fit in it). ``auto``: where the identification steps through contacts with RK4 and the
    helper thread is in use (``side_thread``: Hopper, whose identification is most of a kept
    call); ``on``: wherever physical parameters are identified; ``off``: within the call, as
    before the action."""
    fast_probes: tuple[str, ...] = ()
    """Which finite-difference probes step by semi-implicit Euler where the simulator copies
    integrate by RK4 (with ``integrator="auto"``: the robots where a contact can occur, Hopper),
    a quarter of the work each, against a base stepped alike: ``identification`` (its
    sensitivities to the parameters; its error at the estimate stays the copies' own) and
    ``jacobians`` (the closed loop's). On Hopper they take the identification from about 1.1
    to 0.5 ms and the Jacobians from 1.1 to 0.4 ms, but measured there (MPC, seeds 0-9,
    identification kept, 1000 OSQP iterations; mean return, RK4 probes / Euler) the Euler
    Jacobians cost the oracle 1030 / 906 on the lighter torso and 873 / 674 on the stronger
    motors, and the identification's Euler sensitivities cost the MPC 810 / 659 and 597 / 457
    (the weak motors, damping, heavy torso and nominal robot within 7 either way). Hopper's
    cells move by up to 240 from a change of rounding alone, but four of four lost: off by
    default."""
    integrator: Literal["auto", "model", "euler", "implicitfast"] = "auto"
    """How the simulator copies (the reference's and the predictor's) integrate: with the
    robot model's own integrator, with one of MuJoCo's one-evaluation integrators (3-3.5x
    faster than the RK4 of the shipped tasks), or ``auto``: semi-implicit Euler where no
    contact can occur, the model's own where one can
    (:class:`~dimctrl.robot.simulator.BatchSimulator`). Measured (MPC, seeds 0-9, identification
    kept, 1000 OSQP iterations; mean return, model's RK4 / Euler):
    InvertedDoublePendulum damped 8440 / 8439, motor 0.3x 8431 / 8431, motor 2x 1187 / 8474,
    heavy poles 9357 / 9357; but Hopper's lighter torso 810 / 400 and stronger motors 597 / 425
    (its oracle 1030 / 899 and 873 / 778): through a contact the integrators part. A cost
    where nothing touches too, were the identification to judge the robot's RK4 steps by the
    copy's Euler ones: it takes part of the difference for a parameter change
    (InvertedPendulum with an unannounced two-step delay, nominal motor, fresh controllers,
    seeds 0-9: gear read as 0.89, recovery 0.74 against 1.00 with the model's RK4); it judges
    them by the model's own (``identify_integrator``)."""
    feedforward: Literal["auto", "none", "gears", "input-matrix"] = "auto"
    """Predict the real closed loop with the policy's actions divided by the robot's input gain
    per actuator, so that the plain gain correction is the nominal of the horizon and the
    residual corrects what it leaves. ``gears``: the identified gear scales (the ceiling: the
    true robot's gears over the nominal ones); ``input-matrix``: the input matrix of the last
    step's linearisation projected on the nominal one; ``none``: the policy's actions as they
    are; ``auto`` (the default): ``gears`` where the predictor is a simulator, ``none`` for a
    learned twin. Measured earlier (MPC,
    seeds 0-9, identification kept, 1000 OSQP iterations; mean return, none / input-matrix /
    gears): InvertedDoublePendulum with the motor at 2x 1187 / 8435 / 9357 (the gain
    correction 9357), 20x damping 8440 / 7519 / 8441 (input-matrix divides by the response of
    a damped joint, which is not a gain), motor 0.3x 8431 in all three, heavy poles 9357 /
    8432 / 9357. On Hopper it was off until the model selection went on for as long as the
    identification runs (``PhysicsConfig.simpler_steps``): before, (none / gears) stronger
    motors gave 597 / 449 and the lighter torso 810 / 398, the full model taking a lighter
    torso partly for stronger motors and the feed-forward dividing by gears the robot did not
    have (with the true robot, the ceiling, gears helped there: 873 / 1028 and 1030 / 1030).
    With the selection going on the gears alone are chosen on the stronger motors and the full
    model on the lighter torso, and measured again (MPC, seeds 0-19 where a scenario is run at
    20 episodes, 0-9 elsewhere, 1000 OSQP iterations, recovery kept / fresh, none -> gears):
    the stronger motors -0.23 / 0.39 -> 0.27 / 1.27 at 20 episodes (the gain correction 0.43;
    without the feed-forward the one cell of Hopper's to miss the bar), the load at step 200
    0.16 / 0.27 -> -0.10 / 1.92, the motors weakening at step 200 -0.02 / -0.00 -> -0.05 /
    0.56, the vertical damper -0.08 / 0.05 -> -0.32 / -0.42 (the gain correction -0.69), the
    lighter torso at 10 episodes 1.38 / 1.37 -> 1.08 / 1.24, the low friction 0.07 / 0.04 ->
    0.47 / 0.07; the nominal robot -0.6% -> -1.9% of the pretrained policy's return at 20
    episodes, +1.9% -> -0.7% at 10 (``docs/results/horizon/README.md``)."""
    initial_gain: float | None = None
    """The actuator gain assumed for the first action on a robot nothing has been learned of
    (an episode's first step before the identification's first update; not for the ceiling):
    that action is the pretrained one divided by it, the cautious prior of the plain gain
    correction (:attr:`~dimctrl.baselines.identification.IdentificationConfig.initial_gain`).
    Before any data the prediction is the nominal robot's and the residual is zero, so without
    it the first action is the pretrained one at whatever strength the motor has: on
    InvertedDoublePendulum's 2x motor that push alone loses the start (followed by the exact
    gain correction, 5 of 10 starts fell within 10 steps). None (the default): 1.5 with the
    gears' feed-forward (``feedforward``) where a first push twice too strong sends the
    nominal closed loop away (:func:`~dimctrl.controllers.tracking.push_departs`:
    InvertedDoublePendulum), 1 elsewhere; a number: that gain on every robot (1: the
    pretrained action). Measured on InvertedDoublePendulum (MPC, fresh controllers, seeds
    0-19, 1000 OSQP iterations; episodes held of 20, 1 / 1.5): the 2x motor 14 / 20, narrow
    range 12 / 15, slew limit 12 / 14, added armature 12 / 15, heavy poles 20 / 19 (20 / 20
    with the delay bank's gain bound, ``DelayConfig.max_gain``), 20x damping 16 / 16, the
    unannounced two-step delay 16 / 14; seeds 0-9 of the other eight scenarios alike but the
    0.3x motor (9 / 9, another start lost) and sensor noise (2 / 4).
    On Reacher, where nothing falls, 1.5 cost every fresh episode a little distance (heavy arm
    0.92 -> 0.78 by distance, combined 0.82 -> 0.75), hence not there."""
    slew: float | None = None
    """MPC: largest change of the applied action per step, as a share of the actuator range."""
    qp_solver: Literal["active-set", "osqp"] = "active-set"
    """MPC: what solves the constrained problem where the unconstrained optimum breaks a
    constraint: ``active-set``, DAQP's dual active-set method (exact in a few iterations on
    these small dense problems); where it does not end within its iteration limit, the
    :attr:`fallback` (whose clamped LQR plan solves the box-constrained problem), or OSQP
    first where a slew limit is set; ``osqp``, OSQP alone, then the fallback. Measured on
    Hopper's constrained solves (280, the default controller on three scenarios): DAQP 50 µs
    at the median, 290 at the 99th percentile, against OSQP's 1.4 ms and 20 ms, and the exact
    optimum where OSQP stops at its tolerance."""
    time_limit: float = 0.005
    """MPC: seconds per OSQP solve; past it the fallback acts. Where it binds, the result
    depends on how busy the machine is: about 1% of Hopper's solves need 2-18 ms, and its
    evaluation cells moved by up to 0.4 between runs of the same code. For reproducible
    evaluation set it high and bound the work by ``max_iter`` instead."""
    max_iter: int = 4000
    """MPC: most OSQP iterations per solve (then the fallback), a bound that does not depend on
    the machine's speed."""
    fallback: Literal["auto", "lqr", "gain"] = "auto"
    """MPC: what acts where the problem is not solved (neither exactly nor by the active-set
    method, and OSQP does not report "solved": its iterations or time spent, or its set-up
    failed): ``lqr``, the clamped LQR plan of the same problem; ``gain``, no residual,
    i.e. the pretrained action through the gears' feed-forward (the plain gain correction where
    that feed-forward is on). ``auto`` (the default): ``gain`` while the identification is
    young where no contact can occur (its rival models still compete: the full model's first
    ``PhysicsConfig.rival_steps`` updates, and as many after a detected change), ``lqr``
    otherwise and for the ceiling. A young model's unsolved problem is mostly one whose wrong
    prediction explodes: on InvertedDoublePendulum under 20x damping (a fresh controller, seed
    1100) the first transition was read as added armature (the three-parameter rival fits one
    small step best), the condensed Hessian's diagonal spanned 2e2 to 2e13, OSQP stopped at
    its iteration bound, and the LQR plan's push of +1.15 (the problem's true optimum: OSQP
    reached it in 118625 iterations) sent the poles over, where the pretrained action let the
    next step show the damping. A right model's can be the robot's own: the ceiling on one of
    IDP's randomised robots (seed 8) met 40 unsolved problems as ill-conditioned (diagonals
    spanning 1e9-1e12) and held with the LQR plan, but fell at step 59 with ``gain``
    everywhere. Measured with ``auto`` (MPC, fresh controllers, 1000 OSQP iterations): IDP 20x
    damping, seeds 1100-1109, 8 -> 9 of 10 held (seed 1109 is lost by the ceiling too)."""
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
    transitions (:mod:`~dimctrl.estimators.adaptation`), the alternative to the structured
    identification (turn ``physics`` off with it)."""
    process_std: float = 0.01
    """The Kalman filter's least model error per step, in typical one-step changes (above it the
    error is estimated from the innovations); the filter runs once the robot's sensor noise is
    given (:class:`~dimctrl.controllers.facts.RobotFacts`). With the error fixed at this value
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
    delay: DelayConfig = field(default_factory=DelayConfig)
    """The action delay identified online from a bank of one-step predictors
    (:mod:`~dimctrl.estimators.delay`); the delay in the robot's facts is where it starts."""
    supervisor: SupervisorConfig = field(default_factory=lambda: SupervisorConfig(enabled=False))
    """Fade the residual out, to the plain gain correction, where the robot's distance from the
    nominal closed loop grows while it acts or it stays clipped
    (:class:`~dimctrl.controllers.supervisor.Supervisor`; its prediction monitor is the
    identification's own trust test here). Off by default: measured with its defaults on
    InvertedDoublePendulum (MPC, seeds 0-9, 1000 OSQP iterations, mean return), it took the
    stronger motor from 1188 to 4343 (the gain correction 9357; it switches to the gain
    correction while the MPC's loop oscillates and back after the cooldown) but the damped
    robot from 8440 to 5909 (it trips in the first tens of steps, while the identification
    is still converging, and the gain correction does nothing against damping); the weak
    motor 8431 and Hopper's stronger motors 597/599 were unchanged."""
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
        if self.horizon < 1 or self.max_iter < 1 or self.relinearize < 1 or self.replan < 1:
            raise ValueError("config fields 'horizon', 'max_iter', 'relinearize' and 'replan' must be >= 1")
        if not self.replan_tolerance >= 0:
            raise ValueError(f"config field 'replan_tolerance' must be >= 0, got {self.replan_tolerance}")
        if self.initial_gain is not None and not (np.isfinite(self.initial_gain) and self.initial_gain > 0):
            raise ValueError(f"config field 'initial_gain' must be positive or None, got {self.initial_gain}")
        if not (np.isfinite(self.terminal_value) and self.terminal_value >= 0):
            raise ValueError(f"config field 'terminal_value' must be >= 0, got {self.terminal_value}")
        if self.effort <= 0 or self.fd_step <= 0 or self.time_limit <= 0 or self.process_std <= 0:
            raise ValueError("config fields 'effort', 'fd_step', 'time_limit' and 'process_std' must be positive")
        if self.qp_solver not in ("active-set", "osqp"):
            raise ValueError(f"config field 'qp_solver' must be active-set or osqp, got {self.qp_solver!r}")
        if self.fallback not in ("auto", "lqr", "gain"):
            raise ValueError(f"config field 'fallback' must be auto, lqr or gain, got {self.fallback!r}")
        if self.feedforward not in ("auto", "gears", "input-matrix", "none"):
            raise ValueError(
                f"config field 'feedforward' must be auto, gears, input-matrix or none, got {self.feedforward!r}"
            )
        if self.integrator not in ("auto", "model", "euler", "implicitfast"):
            raise ValueError(
                f"config field 'integrator' must be auto, model, euler or implicitfast, got {self.integrator!r}"
            )
        if self.deferred_learning not in ("auto", "on", "off"):
            raise ValueError(
                f"config field 'deferred_learning' must be auto, on or off, got {self.deferred_learning!r}"
            )
        if self.side_thread not in ("auto", "on", "off"):
            raise ValueError(f"config field 'side_thread' must be auto, on or off, got {self.side_thread!r}")
        if self.identify_integrator not in ("judged", "model", "same"):
            raise ValueError(
                f"config field 'identify_integrator' must be judged, same or model, got {self.identify_integrator!r}"
            )
        if set(self.fast_probes) - {"identification", "jacobians"}:
            raise ValueError(f"config field 'fast_probes' takes identification and jacobians, got {self.fast_probes}")
        if self.linearize not in ("first", "each"):
            raise ValueError(f"config field 'linearize' must be first or each, got {self.linearize!r}")
        if self.slew is not None and not 0 < self.slew <= 2:
            raise ValueError("config field 'slew' must be in (0, 2] (share of the actuator range)")
        if not 0 < self.process_forgetting < 1:
            raise ValueError(f"config field 'process_forgetting' must be in (0, 1), got {self.process_forgetting}")
        if self.correction_reset < 0:
            raise ValueError(f"config field 'correction_reset' must be >= 0, got {self.correction_reset}")
