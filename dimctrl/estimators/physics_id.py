r"""Online identification of the real robot's physical parameters in the simulator twin.

The predictor of the real robot is a private copy of the nominal simulator whose physical
parameters are scaled: each actuator's gear, each joint's damping and armature, each
body's mass (inertia follows), and the contacts' sliding friction (one scale for all
geoms). These are the quantities a motor, a load, wear or a floor change; a robot whose
mismatch lies among them is predicted exactly once they are identified, and so are the
Jacobians the horizon residual plans with (a correction linear in ``[x; a; 1]`` matches one
step's prediction but not the sensitivities, measured: with the perturbed simulator's own
Jacobians the horizon residual held InvertedDoublePendulum under 20x damping from 9 of 10
starts, with the learned input matrix 4 of 10).

Identification is recursive Gauss-Newton in the logarithms :math:`\phi = \log \theta` of
the scales: one control step's weighted error :math:`W (x_{k+1} - f_\theta(x_k, a_k))` is
linearised by a forward difference per parameter, and exponentially weighted normal
equations, pulled towards :math:`\phi = 0` (the nominal robot) by ``prior_weight`` and kept
within ``bounds``, give the estimate. It is used only while it predicts better than the
nominal parameters over a window of steps (each judged before learning from it). A step that
neither the estimate nor the nominal parameters come near (``gate``, a sensor glitch) is left
out, unless such steps persist.
"""

from __future__ import annotations

import contextlib
import statistics
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from dimctrl.config import check_types
from dimctrl.robot.physics import JOINT_QUANTITIES, QUANTITIES, Parameter
from dimctrl.small_linalg import solve
from dimctrl.threads import alongside, helper, resolved


@dataclass(frozen=True)
class ProbeTwin:
    """A second simulator copy for half of an identification's probes: its own model (each
    probe writes its own parameters there), its physical model and the thread it steps on."""

    sim: Any
    """A :class:`~dimctrl.robot.simulator.BatchSimulator` of the same robot, nominal at first."""
    physical: Any
    """The :class:`~dimctrl.robot.physics.PhysicalModel` on ``sim``'s model (or a subset of it)."""
    executor: Executor | None = None
    """The thread the twin's half steps on; None: the process's helper thread, looked up at
    each use (:func:`~dimctrl.threads.helper`, which a forked child starts anew)."""

    @property
    def pool(self) -> Executor:
        """The thread the twin's half steps on now."""
        return self.executor if self.executor is not None else helper()

    def subset(self, wrap: Callable[[Any], Any]) -> ProbeTwin:
        """The same twin, its physical model wrapped (a simpler model's subset of the parameters)."""
        return ProbeTwin(self.sim, wrap(self.physical), self.executor)


def stepped_at(
    sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, scales: list[np.ndarray], twin: ProbeTwin | None = None
) -> np.ndarray:
    """One step of ``(x, a)`` under each parameter vector of ``scales``: ``(len(scales), nx)``.

    In order on ``sim`` (``physical`` writing each vector into its model), or with a ``twin``
    the second half on the twin's copy, on its thread meanwhile (MuJoCo's step releases the
    interpreter lock), with the integrator ``sim`` steps with now. Each half steps on its own
    ``MjData``, so the numbers do not depend on the threads' timing. Measured on Hopper, where
    a probe's RK4 step through the contacts takes 150-180 µs: see ``docs/controller.md``.
    """
    if twin is None or not splits(scales):
        out = np.empty((len(scales), len(x)))
        _stepped_in_order(sim, physical, x, a, scales, out)
        return out
    return _stepped_with_half(sim, physical, x, a, scales, twin_half(sim, x, a, scales, twin))


def twin_half(sim: Any, x: np.ndarray, a: np.ndarray, scales: list[np.ndarray], twin: ProbeTwin) -> Future[np.ndarray]:
    """The twin's half of :func:`stepped_at`'s batch, started on its thread now (with the
    integrator ``sim`` steps with now): where several identifications learn from one step in
    turn, the twin steps the next one's half while this thread still works on the one before
    (the same steps on each ``MjData``, in the same order). Only where the batch splits:
    :func:`splits`."""
    half, integrator = (len(scales) + 1) // 2, int(sim.model.opt.integrator)
    out = np.empty((len(scales) - half, len(x)))

    def step() -> np.ndarray:
        _stepped_in_order(twin.sim, twin.physical, x, a, scales[half:], out, integrator)
        return out

    return twin.pool.submit(step)


def splits(scales: list[np.ndarray]) -> bool:
    """Whether :func:`stepped_at` gives a twin a half of ``scales``."""
    return (len(scales) + 1) // 2 != len(scales)


def _stepped_with_half(
    sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, scales: list[np.ndarray], there: Future[np.ndarray]
) -> np.ndarray:
    """:func:`stepped_at` whose twin half was started already (:func:`twin_half`)."""
    out = np.empty((len(scales), len(x)))
    half = (len(scales) + 1) // 2
    _, out[half:] = alongside(there, lambda: _stepped_in_order(sim, physical, x, a, scales[:half], out[:half]))
    return out


def _stepped_in_order(
    sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, scales: list[np.ndarray], out: np.ndarray,
    integrator: int | None = None,
) -> None:  # fmt: skip
    """Each vector of ``scales`` written and ``(x, a)`` stepped under it, into the rows of ``out``
    (``integrator``: as another copy steps now)."""
    with sim.integrating(integrator) if integrator is not None else contextlib.nullcontext():
        for i, scale in enumerate(scales):
            physical.apply(scale)
            out[i] = sim.step_one(x, a)


@dataclass(frozen=True)
class PhysicsConfig:
    """Settings of the physical-parameter identification."""

    enabled: bool = True
    """Identify (False: the nominal simulator predicts the robot)."""
    quantities: tuple[str, ...] = QUANTITIES
    """Which scales are identified (those a model does not have are skipped)."""
    additive: tuple[str, ...] | None = None
    """Quantities (``joint_damping``, ``joint_armature``, ``joint_frictionloss``) also identified
    where the nominal model has none of them, as an amount added (:func:`~dimctrl.robot.physics.parameters_of`).
    None (the default): in a :class:`~dimctrl.controllers.horizon.ResidualController` whose
    simulator no contact can touch ``("joint_armature",)``, and ``joint_frictionloss`` too
    where every motor turns a hinge (:func:`~dimctrl.robot.physics.drives_hinges`: Reacher,
    not a cart's slide joint); ``()`` elsewhere. The dry friction, measured on Reacher with 20
    N m in both joints (MPC, seeds 0-9, 1000 OSQP iterations, recovery by the distance, kept /
    fresh; with its rival, :attr:`rivals`): 0.95 / 0.71 -> 0.88 / 0.92 (the oracle 0.90),
    Reacher's other cells within 0.05 (the damped arm 0.97 / 0.97 -> 0.92 / 0.96); its return,
    which charges the squared command, falls as the motors push through the friction. On
    InvertedDoublePendulum's cart as well it lost one episode of ten on the randomised robot
    (kept, seed 4, at step 21: 1.00 -> 0.51), every other IDP cell unchanged; hence hinges
    only. Measured on InvertedDoublePendulum before the feed-forward (MPC,
    seeds 0-9, identification kept, 1000 OSQP iterations; mean return without / with damping
    and armature): armature 0.05 added to the pole joints (``idp-added-armature``) 3889 / 8430
    (the oracle 9357), 20x damping 8440 / 8441, the motor at 0.3x 8431 / 8431, at 2x 1187 /
    1484; Hopper (its root joints' damping and armature added) light torso 810 / 711 (std 385 /
    276), weak motors 477 / 474, damped 576 / 580, hence not where contacts occur. Without the
    added armature and judged in Euler (before ``identify_integrator="judged"``) the added
    armature was met by reading the motor as weaker, helped by the integrators' bias; judged
    in the model's own physics that bias is gone, and without the armature fresh controllers
    held 2 of 20 starts there (setting ``h-mpc-no-added-armature``; with it, per joint, 18)."""
    forgetting: float = 0.999
    """Exponential forgetting of the normal equations per step. Measured on
    InvertedDoublePendulum (seeds 1000-1009, identification kept over the episodes, the
    clipped LQR): with 0.98 a balanced robot's uninformative data drag the estimate off
    between episodes (motor 0.3x 0.60, 20x damping 0.80), with 0.999 they do not (0.70 / 0.90).
    Forgetting faster while the estimate still moves (0.98 above a change of 0.01 per step)
    was measured worse (with the clamped LQR: 0.80 / 0.80 against 1.00 / 0.90)."""
    prior_weight: float = 1.0
    """Pull of each parameter towards nominal, in units of one step's information about it
    (per parameter: a scale the data say little about per step, such as a joint's damping
    beside the motor's gear, is not pinned by the others' information). One step's
    information is the average over the steps the normal equations hold, forgetting applied,
    so the prior weighs as much after the first step as after the thousandth."""
    bounds: tuple[float, float] = (0.05, 20.0)
    """Bounds of each scale factor."""
    window: int = 25
    """Steps over which identified and nominal predictions are compared."""
    trust_ratio: float = 0.7
    """Identified parameters are used while their windowed error is below this multiple of the
    nominal parameters' (a mismatch they cannot explain must not move the predictor)."""
    trust_cap: float | None = None
    """In the trust test, each step's error at the estimate counts at most this multiple of
    the nominal parameters' error on it (0: as it is; None, the default: 3 in a
    :class:`~dimctrl.controllers.horizon.ResidualController` whose simulator no contact can
    touch, 0 where one can and for an identifier used alone), so that one wild early estimate
    does not keep a good one untrusted for the whole window. Measured on
    InvertedDoublePendulum under 20x damping (MPC, fresh controllers, seeds 0-19, 1000 OSQP
    iterations, the joints' armature identified apart): uncapped, an estimate from two
    transitions (damping 2.9 where it is 20) erred 280 times the nominal parameters on the
    next step, the better estimates after it stayed untrusted for 17 steps, and 14 of 20
    starts held; capped at 3, 16 of 20 (at 10, 14), the added armature and the two-step delay
    unchanged (18 and 17). Not measured where contacts occur."""
    fd_step: float = 1e-3
    """Forward-difference step in log-scale."""
    grouped: bool = True
    """One scale per quantity (all joints' damping together, all bodies' masses together;
    gears per actuator) instead of one per element. Measured on InvertedDoublePendulum, MPC,
    six episodes (seeds 0-5) with the identification kept: per element (7 scales) the first
    transient fixed an estimate at the bounds (damping 20 on one joint and 0.05 on another)
    that predicted transients 0.1-0.5 typical steps off, and the motor at 0.3x lost 2 of 6
    episodes after the first; grouped (3 scales) the prediction error fell to 0.02 and only
    the first episode was lost, on the motor and under 20x damping alike. A mismatch of one
    body or joint alone (heavier poles, a heavier torso) is then met by the group's scale."""
    apart: tuple[str, ...] | None = None
    """With ``grouped``, the quantities identified per element all the same (``("body_mass",)``:
    one scale per body), for a robot where one body's change matters and a group's scale
    cannot represent it. None (the default): ``("body_mass",)`` in a
    :class:`~dimctrl.controllers.horizon.ResidualController` whose simulator a contact can
    touch, ``("joint_armature+",)`` (the added armature per joint, a ``+`` naming a
    quantity's additive parameters) where none can, ``()`` for an identifier used alone.
    Measured on Hopper (MPC, seeds 0-9, 1000 OSQP iterations,
    identification kept / fresh; setting ``h-mpc-per-body`` against the grouped masses): the
    lighter torso 1.17 / 1.11 against 0.58 / 1.09 (the oracle 1.05 / 0.95), the heavy torso
    0.04 / -0.02 against -0.07 / -0.04, the slew limit 0.17 / 0.21 against 0.13 / 0.15, the
    stronger motors 0.15 / 0.48 against 0.19 / 0.18, the motor weakening at step 200 -0.52 /
    0.02 against -0.11 / 0.02: the cells that miss the bar 13 -> 8. Grouped, the lighter torso
    was read as every body at 0.4-0.6x with the gears and damping moved to make up the rest.
    It costs Hopper's identification three more probes (about 0.3 ms a step). Measured on
    InvertedDoublePendulum (MPC, 1000 OSQP iterations, no ``trust_cap``; starts held, armature
    grouped against per joint): identification kept over seeds 0-9, the added armature 8 / 10
    against 10 / 10 (one amount for the cart and the poles alike, scaled by each joint's own
    inertia, cannot add armature to the poles alone), the 0.3x motor 8 / 10 against 10 / 10,
    20x damping 8 / 10 and randomised poles and motor 10 / 10 either way; fresh controllers
    over seeds 0-19, the added armature 17 / 20 against 18 / 20, the unannounced two-step
    delay 17 / 20 either way, 20x damping 16 / 20 against 14 / 20 (16 / 20 with the cap)."""

    gate: float = 20.0
    """Innovation gate: a step whose one-step error exceeds this many typical one-step changes
    in some state coordinate, with the estimate and with the nominal parameters alike, is not
    learned from (nor counted by the trust test): a sensor glitch, not the robot. Measured on
    clean runs (the shipped policies on 15 scenarios of the four tasks without sensor noise,
    3 episodes each) the smaller of those two errors stayed below 8.2 (idp-strong-actuator's
    first steps); one observation of 1e3 on InvertedDoublePendulum gives 1e4 and more, a cart
    velocity 10 m/s off 34."""
    gate_spread: float = 10.0
    """The gate is at least this multiple of the median error of the last ``window`` learned
    steps (with Hopper's sensor noise of 0.2, filtered, that median was 8.4 and the largest
    error 55)."""
    gate_run: int = 2
    """At most this many steps in a row are refused by the gate (a glitch spoils two
    transitions: into the bad measurement and out of it); an error that persists is the robot,
    and is learned from."""

    change_ratio: float | None = None
    """Change detection (0: off; None, the default: 10 in a
    :class:`~dimctrl.controllers.horizon.ResidualController` whose simulator no contact can
    touch, off where one can and for an identifier used alone): where the estimate's mean error over the last
    ``change_steps`` steps exceeds ``change_floor`` and this multiple of its median over the
    ``window`` steps before, or this multiple of the nominal parameters' error over the same
    steps, the robot has changed: the normal equations are scaled down to
    ``change_keep`` (the estimate kept, new data weighing in at once), the trust test's window
    starts again and the nominal parameters are used until the new estimate earns trust.
    Measured with 10 (MPC, identification kept, seeds 0-5, 1000 OSQP iterations): on
    InvertedDoublePendulum whose motor drops to 0.3x at step 300 of each episode it held 6 of
    6 episodes against 4 of 6 (without it the estimate moves too slowly at the change, and the
    next episode starts from the weak motor's estimate on a robot that is nominal again);
    20x damping from step 300: 6 of 6 either way; the constant scenarios unchanged. Off by
    default because on Hopper its contacts trip it again and again (light torso: 36 detections
    in 3 episodes, mean return 1057 -> 789; weak motors 482 -> 466; against the window's largest
    error instead of its median, 17 detections and 805, and IDP's first episode lost), hence
    on only where nothing touches. Measured with the other defaults of this commit (seeds
    0-9, kept / fresh): InvertedDoublePendulum's motor dropping to 0.3x at step 300 0.54 /
    1.00 with it (docs/results/horizon), 0.30 / 0.31 without it (before the trust test's
    first-step change); 20x damping from step 300 1.00 either way. It costs robots that do not
    change: without it the 0.3x motor recovered 0.90 kept (0.70 with), 20x damping 0.90 (0.80)."""
    simpler: tuple[str, ...] = ("actuator_gear",)
    """A simpler model identified beside the full one while the full one is young: these
    quantities alone (``("actuator_gear",)``, the default: the gears, in linear scale), the
    others nominal; the predictor uses a trusted model over an untrusted one, and between two
    trusted ones the simpler unless the full model's errors over the trust window are below
    ``simpler_ratio`` times its own
    (:class:`~dimctrl.estimators.model_selection.SelectedIdentifier`). Empty: the full model
    alone. Measured (MPC, seeds 0-9, 1000 OSQP iterations, InvertedDoublePendulum, the gears'
    feed-forward on; recovery without / with): a fresh controller per episode on the 0.3x
    motor 0.40 / 0.90, the weak motor with 20x damping 0.90 / 1.00 (kept and fresh alike); an
    unannounced one-step delay, fresh, 1.00 / 0.90 (the copies' Euler steps against the
    robot's RK4 read the nominal motor as 0.89x, which one transition turns into a trusted
    gear). It was off while the prior was mended: with the identification kept, 20x damping
    recovered 0.90 / 0.00 under the old prior (a thousandth of a step's information in the
    first steps), 0.90 / 0.90 now."""
    rivals: tuple[str, ...] | None = None
    """Further simpler models beside :attr:`simpler`'s, one quantity each (its parameters alone,
    the additive ones included, in linear scale, the others nominal; only where
    :attr:`simpler` is not empty). While the full model is young, the simpler model that competes with it is the
    trusted one whose errors over its trust window, its first step at its fit, are the
    smallest, the first (:attr:`simpler`'s) where none is trusted. One transition tells a
    weak motor from damped joints where each model fits it with its one quantity, so the first
    steps of a fresh controller act on the right one. None (the default):
    ``("joint_damping", "joint_armature", "joint_frictionloss")`` in a
    :class:`~dimctrl.controllers.horizon.ResidualController` whose simulator no contact can
    touch (each where the full model has it: the friction alone on Reacher), ``()`` where one
    can and for an identifier used alone. A stuck joint, held by dry friction, reads to the
    gears alone as a motor of 0.07x (then, sliding, of 9x); the friction alone places it
    within a fresh episode's 50 steps (see :attr:`additive`). Each rival costs its step at
    the estimate and its probes while the rivals compete: Reacher's friction rival about 400
    µs on those steps (``reacher-weak-actuators``, the planning calls' identification 1605 ->
    2033 µs, median, side by side)."""
    rival_steps: int = 25
    """The rivals compete over the full model's first this many updates (and as many after a
    detected change); then only the simpler model that leads goes on (each model costs a
    step at its estimate and one per scale)."""
    simpler_prior: float = 0.01
    """The simpler model's pull towards nominal, in units of one step's information (its
    ``prior_weight``): one transition places a gear, so the prior need barely hold it."""
    simpler_forgetting: float | None = None
    """The simpler models' forgetting per step (their ``forgetting``); None (the default): 0.99
    in a :class:`~dimctrl.controllers.horizon.ResidualController` whose simulator a contact can
    touch (Hopper), else the full model's (and the full model's for an identifier used alone).
    One transition places a gear, so a short memory costs the simpler model little. Measured on
    Hopper (MPC, 1000 OSQP iterations, kept / fresh, 0.99 against 0.999, the latter the setting
    ``h-mpc-long-gears``; velocities at the observation's clip handled, see
    :meth:`~dimctrl.controllers.model.RobotModel.past_the_clip`): seeds 0-9, the stronger
    motors 1.07 / 1.12 against 1.05 / 0.82, the low friction 0.23 / 0.18 against 0.06 / 0.03,
    the randomised robot -0.01 / 0.36 against -0.03 / 0.21, the slew limit 0.41 / 0.02 against
    0.23 / 0.28, the nominal robot -0.6% against -1.0%; seeds 0-19, the stronger motors 1.07 /
    1.43 against 1.02 / 1.11, the slew limit 0.42 / 0.10 against 0.30 / 0.28, the randomised
    robot -0.09 / 0.18 against 0.08 / 0.09 (``docs/results/horizon/README.md``). The
    contact-free tasks keep the full model's: there the simpler models include the rivals
    (damping, armature, friction), not measured with a shorter memory."""
    simpler_ratio: float = 0.8
    """How much better (in windowed squared error) the full model must predict to be used."""
    simpler_steps: int | None = None
    """The selection runs over the full model's first this many updates (and as many after a
    detected change), then the full model is used alone; None, the default: for as long as the
    identification runs, the leading simpler model (after :attr:`rival_steps`) learning beside
    the full one at every step and used wherever the full one does not predict better by
    :attr:`simpler_ratio`. A full model can explain a change by parameters that did not
    change: kept over Hopper's episodes it read motors at 1.5x as 1.24-1.33x with the leg at
    0.7x and the torso at 0.8x of their masses, and with the selection ended after 100 updates
    that estimate predicted; going on, the gears alone are chosen there (10 of 10 episodes)
    and the full model on the lighter torso (9 of 10). Measured (MPC, 1000 OSQP iterations,
    both protocols, all four tasks; 100 -> None): at 20 episodes Hopper's stronger motors kept
    -0.06 -> 0.09 (the gain correction 0.43; the bar met by its interval only with None), the
    load at step 200 -0.06 -> 0.23, the other cells within their spread, IDP, IP and Reacher
    within 0.02 (``docs/results/horizon/README.md``). Its cost: the leading simpler model's
    step at its estimate and one per scale at every call (Hopper's median call 1262 -> 1616
    µs side by side, IDP's 1272 -> 1441)."""
    change_steps: int = 1
    """Steps of the recent error the change test averages."""
    change_history: int = 3
    """Fewest steps before the recent ones whose median the change test compares with (one
    above ``window`` counts as ``window``): the test runs from then on, not only once the window is full, so a change in
    a fresh robot's first steps, while the estimate is still the nominal one and both errors
    are equal, is detected too. Measured on Reacher whose joints take 20x damping at step 5
    of its 50 (``reacher-damped-at-5``, MPC, seeds 0-9, recovery by distance): with the full
    window (26 steps) the change went undetected, the estimate fitted the nominal steps and
    the damped ones together (damping 7x, armature 0.6x, the gears 0.9x and 1.1x) and a fresh
    controller recovered 0.55; with 3 it is detected within two steps, the damping read as 16x
    at step 8 and 19x at step 13, 0.83 both protocols (the oracle 0.96). Both protocols' other cells:
    Reacher's within 0.02, InvertedDoublePendulum's recoveries the same (returns within 0.6),
    InvertedPendulum's returns the same."""
    change_floor: float = 0.01
    """Least mean squared weighted error (typical one-step changes squared, summed over the
    state) that counts as a change."""
    change_keep: float = 0.01
    """Share of the normal equations kept at a detected change."""
    revert_changes: bool = True
    """A change detected within an episode is taken for one of that episode (a payload picked
    up, a motor that weakens under load): the next episode starts from the estimate as it
    stood before the episode's first detection, and the change test finds the change again
    where it stayed. Without it, measured on InvertedDoublePendulum whose motor drops to 0.3x
    at step 300 of each episode (the robot nominal again at the next start), the next
    episode's first action was the weak motor's, three times too strong, and 2 of 10 episodes
    were lost (MPC, identification kept, seeds 0-9, 1000 OSQP iterations); with it 10 of 10
    held, and the constant scenarios of IDP were unchanged."""

    learn_every: int | None = None
    """Once a model is settled, learn from one step in this many; the others are judged by the
    innovation gate alone (no sensitivities, no update: ``observe(..., learn=False)``). Every
    step is learned from in an episode's first :attr:`learn_settle` steps and while the model
    is young (its rivals still compete: on a fresh robot and after a detected change). None
    (the default): every step. A speed knob with a measured cost: the sensitivities and the
    update are about half of an identification step (320 of 640 µs on InvertedDoublePendulum),
    and with 2 IDP's median call fell 2270 -> 1700-1930 µs (side by side, on a busy machine)
    with every IDP cell of both protocols unchanged (seeds 0-9; Reacher's 50-step episodes
    never pass the settling steps); but on InvertedPendulum's weaker motor (a fresh
    controller, seed 0) the estimate settled on another point of its ridge of gear, damping
    and mass (gear 0.28 against 0.34), whose feed-forward set the loop oscillating: the
    tracking error 0.013 -> 0.20, the nominal model's one-step error there 0.04 -> 2.5, and
    no plan kept after step 200 (61% before), so the calls were slower, not faster. Learning
    from a random half of the steps did the same. On Hopper (2, setting ``h-mpc-learn-half``,
    seeds 0-9, kept / fresh) most cells moved within their spread, but the stronger motors
    kept fell 0.25 -> 0.03 (the gain correction 0.41), the heavy torso -0.05 -> -0.09 and the
    low friction 0.07 -> -0.04 (``docs/results/horizon/learn_half_Hopper-v5.md``)."""
    learn_settle: int = 50
    """Steps of each episode in which every step is learned from (see :attr:`learn_every`)."""
    retrust: bool | None = None
    """An estimate carried over from earlier episodes earns trust again on the new episode's
    own steps: at an episode's start the trust test's window starts empty and the nominal
    parameters predict until the estimate beats them there (from the first step on, as the
    window then holds that one). None, the default: on where a contact can occur, where change
    detection is off (:attr:`change_ratio`) and nothing else tells a robot that changed within
    the last episode from one that changed for good; off elsewhere and for an identifier used
    alone. Measured on Hopper whose motors weaken to 0.6x at step 200 of each episode (MPC,
    identification kept, seeds 0-19, 1000 OSQP iterations): without it each episode started
    from the weak motors' estimate on motors that were nominal again, 8 of 20 episodes lost
    200-500 of the pretrained policy's return and the recovery was -0.63 (the gain correction
    +0.29); with it +0.02, each episode within a few points of the pretrained policy's. Hopper's
    other cells moved within their intervals (``docs/results/horizon``). On everywhere (setting
    ``h-mpc-retrust``), measured where nothing touches (kept, seeds 0-9, recovery):
    InvertedDoublePendulum's weak motor 0.70 -> 0.90, damping 0.80 -> 0.90, added armature
    0.98 -> 1.00, but the combined robot 1.00 -> 0.90 (below its gain correction's 1.00);
    Reacher's 50-step episodes lost by the distance (combined 0.95 -> 0.81, heavy arm 1.03 ->
    0.78, weak motors 1.00 -> 0.88). Hence not there."""

    def __post_init__(self) -> None:
        check_types(self)
        if (self.learn_every is not None and self.learn_every < 1) or self.learn_settle < 0:
            raise ValueError("config fields need learn_every >= 1 (or None) and learn_settle >= 0")
        if self.trust_cap is not None and not (self.trust_cap == 0 or self.trust_cap >= 1):
            raise ValueError(f"config field 'trust_cap' must be 0 (off), at least 1 or None, got {self.trust_cap}")
        if not (self.gate > 0 and self.gate_spread > 0) or self.gate_run < 0:
            raise ValueError("config fields need gate > 0, gate_spread > 0 and gate_run >= 0")
        if set(self.additive or ()) - set(JOINT_QUANTITIES):
            raise ValueError(f"config field 'additive' takes {', '.join(JOINT_QUANTITIES)}, got {self.additive}")
        unknown = set(self.quantities) - set(QUANTITIES)
        if unknown:
            raise ValueError(f"config field 'quantities': unknown {sorted(unknown)}; known: {', '.join(QUANTITIES)}")
        if (
            (self.change_ratio is not None and self.change_ratio < 0)
            or self.change_steps < 1
            or self.change_history < 1
            or self.change_floor < 0
            or not 0 < self.change_keep <= 1
        ):
            raise ValueError(
                "config fields need change_ratio >= 0, change_steps >= 1, change_history >= 1, change_floor >= 0,"
                " change_keep in (0, 1]"
            )
        known = {*QUANTITIES, *(f"{q}+" for q in JOINT_QUANTITIES)}
        if self.apart is not None and set(self.apart) - known:
            raise ValueError(f"config field 'apart': unknown {sorted(set(self.apart) - known)}")
        if self.rival_steps < 0:
            raise ValueError(f"config field 'rival_steps' must be >= 0, got {self.rival_steps}")
        if set(self.rivals or ()) - set(QUANTITIES):
            raise ValueError(f"config field 'rivals': unknown {sorted(set(self.rivals or ()) - set(QUANTITIES))}")
        if set(self.simpler) - set(QUANTITIES) or not 0 < self.simpler_ratio <= 1 or (self.simpler_steps or 0) < 0:
            raise ValueError(
                "config fields need simpler among the quantities, simpler_ratio in (0, 1], simpler_steps >= 0"
            )
        simpler = self.forgetting if self.simpler_forgetting is None else self.simpler_forgetting
        if not 0.0 < self.forgetting <= 1.0 or not 0.0 < simpler <= 1.0:
            raise ValueError("config fields 'forgetting' and 'simpler_forgetting' must be in (0, 1]")
        if not 0.0 < self.bounds[0] < 1.0 < self.bounds[1]:
            raise ValueError("config field 'bounds' must satisfy 0 < low < 1 < high")
        if min(self.prior_weight, self.simpler_prior) < 0 or self.window < 1 or self.fd_step <= 0:
            raise ValueError("config fields need prior_weight >= 0, simpler_prior >= 0, window >= 1, fd_step > 0")
        if not 0.0 < self.trust_ratio <= 1.0:
            raise ValueError(f"config field 'trust_ratio' must be in (0, 1], got {self.trust_ratio}")


class PhysicsIdentifier:
    r"""Recursive Gauss-Newton estimate of the physical scales (see the module docstring).

    Parameters
    ----------
    parameters : list of Parameter
        What is identified.
    config : PhysicsConfig
        Forgetting, prior, bounds, trust rule.
    fast_probes : bool
        Step the sensitivities' probes by semi-implicit Euler where the simulator integrates by
        RK4 (``BatchSimulator.step(..., fast=True)``); the error at the estimate stays exact.
    """

    def __init__(
        self, parameters: list[Parameter], config: PhysicsConfig, fast_probes: bool = False, linear: bool = False
    ) -> None:
        self.parameters, self.config, self.fast_probes, self.linear = parameters, config, fast_probes, linear
        self.p = len(parameters)
        bounds = np.asarray(config.bounds, float)
        self._bounds = bounds if linear else np.log(bounds)  # of the coordinates theta
        self.reset()

    def reset(self) -> None:
        """Back to the nominal robot; no data."""
        self.theta = np.ones(self.p) if self.linear else np.zeros(self.p)
        """The estimate's coordinates: the log-scales (``linear``: the scales themselves)."""
        self._info = np.zeros((self.p, self.p))
        self._moment = np.zeros(self.p)
        self._energy = np.zeros(self.p)
        self._steps = 0.0  # the normal equations' effective number of steps (forgetting applied)
        self._window: deque[tuple[float, float]] = deque(maxlen=self.config.window)
        self._first_fit = 0.0  # a linear model's first step in the trust test: its error before less after its fit
        self.updates = 0
        self.trusted = False
        self.rejected = 0
        """Steps the innovation gate (or a non-finite error) kept out of the estimate."""
        self.last_rejected = False
        """Whether the last step was kept out."""
        self._run = 0  # consecutive steps beyond the gate
        self._worst = 0.0  # the last step's error the gate judged
        self._recent: deque[float] = deque(maxlen=self.config.window)  # the learned steps' errors
        self._history: deque[tuple[float, float]] = deque(maxlen=self.config.window + self.config.change_steps)
        self.changes = 0
        """Changes of the robot detected (``change_ratio``)."""
        self._before: dict[str, Any] | None = None  # the estimate before this episode's first change

    @property
    def scales(self) -> np.ndarray:
        """The estimate's scale factors."""
        return self.theta.copy() if self.linear else np.exp(self.theta)

    @property
    def log_scale(self) -> np.ndarray:
        """The estimate's log-scales."""
        return np.log(self.theta) if self.linear else self.theta

    def _at(self, theta: np.ndarray) -> np.ndarray:
        """The scales at coordinates ``theta``."""
        return theta if self.linear else np.exp(theta)

    @property
    def window(self) -> list[tuple[float, float]]:
        """The trust test's window: per step, the squared weighted error at the estimate and
        with the nominal parameters, each judged before learning from the step."""
        return list(self._window)

    @property
    def trust_error(self) -> float:
        """The trust test's error of the estimate over its window: each step's error judged
        before learning from it (at most ``trust_cap`` times the nominal parameters'), a linear
        model's first step at its fitted error."""
        cap = self.config.trust_cap or np.inf
        first_fit = self._first_fit if self.updates < self.config.window else 0.0
        return sum(min(e, cap * n) for e, n in self._window) - first_fit

    @property
    def used_scales(self) -> np.ndarray:
        """What the predictor uses: the estimate while trusted, else the nominal 1."""
        return self.scales if self.trusted else np.ones(self.p)

    def observe(
        self, sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, x_next: np.ndarray,
        weight: np.ndarray, nominal_next: np.ndarray | Future[np.ndarray], learn: bool = True,
        measured: np.ndarray | None = None, twin: ProbeTwin | None = None,
        ahead: Future[np.ndarray] | None = None, judged: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        """Learn from one real transition ``(x, a) -> x_next``.

        ``sim`` steps states with ``physical``'s model (a
        :class:`~dimctrl.robot.simulator.BatchSimulator`); ``nominal_next`` is the nominal
        robot's prediction (for the trust test; or its future, where it steps on another
        thread meanwhile); ``weight`` scales each state coordinate. ``learn=False``: only the
        innovation gate judges ``x_next`` (:attr:`last_rejected`), for a transition from a
        state that was not measured. ``measured``: with noisy sensors, the
        raw measurement whose filtered state ``x_next`` is; the trust and change tests judge
        the predictions against it (see :meth:`update`). ``twin``: half the sensitivities'
        probes step there meanwhile (:func:`stepped_at`); ``ahead``: that half started already
        (:meth:`start_twin_half`), waited for here. ``judged``: the step at the estimate that
        :meth:`judge` made, its gate passed already (not judged again). Leaves ``physical`` set
        to :attr:`used_scales`.
        """
        if self.p:
            h = self.config.fd_step
            physical.apply(self.scales)
            at_estimate = sim.step_one(x, a) if judged is None else judged
            J = np.zeros((len(x), self.p))
            if learn:  # the sensitivities: one step up per parameter, from a base stepped alike
                fast = self.fast_probes and getattr(sim, "fast_probes", False)
                stepped = np.empty((self.p + 1, len(x)))
                probes = self.probes()
                with sim.probing() if fast else contextlib.nullcontext():
                    stepped[0] = sim.step_one(x, a) if fast else at_estimate
                    if ahead is not None:  # its twin half started already
                        stepped[1:] = _stepped_with_half(sim, physical, x, a, probes, ahead)
                    else:
                        stepped[1:] = stepped_at(sim, physical, x, a, probes, twin)
                J = weight[:, None] * (stepped[1:] - stepped[:1]).T / h
            nominal_next = resolved(nominal_next)
            against = None  # with noisy sensors: the predictions against the raw measurement
            if measured is not None:
                against = (weight * (measured - at_estimate), weight * (measured - nominal_next))
            residuals = weight * (x_next - at_estimate), weight * (x_next - nominal_next)
            self.update(residuals[0], J, residuals[1], learn, against, gated=judged is not None)
        physical.apply(self.used_scales)

    def judge(
        self, sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, x_next: np.ndarray, weight: np.ndarray,
        nominal_next: np.ndarray, restore: bool = True,
    ) -> np.ndarray:  # fmt: skip
        """The innovation gate alone on one real transition, ahead of learning from it: whether
        ``x_next`` is a glitch (:attr:`last_rejected`) is known before the sensitivities' probes
        and the update, which :meth:`observe` given the returned step at the estimate
        (``judged``) then makes, later and perhaps on another thread. Leaves ``physical`` set to
        :attr:`used_scales` (``restore=False``: at the estimate, for a caller that sets it)."""
        physical.apply(self.scales)
        at_estimate = sim.step_one(x, a)
        if self.p:
            self.gate(weight * (x_next - at_estimate), weight * (x_next - nominal_next))
        if restore:
            physical.apply(self.used_scales)
        return at_estimate

    def probes(self) -> list[np.ndarray]:
        """The scales of the sensitivities' probes at the estimate: one coordinate up each."""
        return list(self._at(self.theta[None] + self.config.fd_step * np.eye(self.p)))

    def start_twin_half(
        self, sim: Any, x: np.ndarray, a: np.ndarray, twin: ProbeTwin | None, learn: bool = True
    ) -> Future[np.ndarray] | None:
        """The twin's half of the next :meth:`observe`'s probes of ``(x, a)``, started on its
        thread now (:func:`twin_half`), or None where that observe would not split them (no
        twin, nothing to learn, too few parameters, or probes stepped by Euler)."""
        fast = self.fast_probes and getattr(sim, "fast_probes", False)
        if twin is None or not learn or not self.p or fast:
            return None
        probes = self.probes()
        return twin_half(sim, x, a, probes, twin) if splits(probes) else None

    def update(
        self, residual: np.ndarray, jacobian: np.ndarray, nominal_residual: np.ndarray, learn: bool = True,
        judged: tuple[np.ndarray, np.ndarray] | None = None, gated: bool = False,
    ) -> None:  # fmt: skip
        """One step of data, all weighted: the error at the estimate ``(n,)``, its Jacobian in the
        log-scales ``(n, p)``, and the error with the nominal parameters ``(n,)``.

        ``judged``: the two errors the trust test, its first-step fit and the change test weigh
        instead (default: ``residual`` and ``nominal_residual``). With noisy sensors these are
        against the raw measurement: the filtered state leans on the prediction of the
        predictor the estimate sets, so judged by filtered states an estimate partly confirms
        itself (InvertedPendulum with sensor noise 0.05 on a nominal robot: estimates fitted to
        the noise, the motor at 1.21x and damping at 2.9x, were trusted on 34% of an episode's
        steps).

        The innovation gate first: where neither error comes within the gate (``gate`` typical
        one-step changes, or ``gate_spread`` times the recent errors' median where that is
        larger, as with sensor noise), the step is refused (:attr:`last_rejected`), unless
        ``gate_run`` steps in a row were refused already (a persistent error is the robot). A
        refused or a non-finite step, or one with ``learn=False``, changes no estimate.
        ``gated``: :meth:`gate` judged this step already.
        """
        if self.p == 0:
            return
        cfg = self.config
        if not gated and self.gate(residual, nominal_residual, jacobian if learn else None):
            return
        if self.last_rejected or not learn:
            return
        if gated and not np.isfinite(jacobian).all():  # judged before its sensitivities were made
            self.last_rejected, self.rejected = True, self.rejected + 1
            return
        self._recent.append(self._worst)
        error, nominal_error = judged if judged is not None else (residual, nominal_residual)
        self._detect_change(float(error @ error), float(nominal_error @ nominal_error))
        J = jacobian
        self._window.append((float(error @ error), float(nominal_error @ nominal_error)))
        nominal = sum(e for _, e in self._window)
        self.trusted = self.updates > 0 and self.trust_error < cfg.trust_ratio * nominal
        lam = cfg.forgetting
        target = residual + J @ self.theta  # the data's coordinates, linearised
        self._info = lam * self._info + J.T @ J
        self._moment = lam * self._moment + J.T @ target
        self._energy = lam * self._energy + (J * J).sum(axis=0)
        self._steps = lam * self._steps + 1.0
        self.updates += 1
        # One step's information per parameter: the energy over the steps it sums (after k steps
        # that is (1 - lam^k) / (1 - lam), not the forgetting's full memory 1 / (1 - lam)).
        average = self._energy / self._steps
        reg = cfg.prior_weight * np.diag(np.maximum(average, 1e-12))
        # The prior: the nominal robot (log-scale 0, or scale 1 where linear).
        estimate = solve(self._info + reg, self._moment + reg @ np.ones(self.p) if self.linear else self._moment)
        before, self.theta = self.theta, np.minimum(np.maximum(estimate, self._bounds[0]), self._bounds[1])
        if self.linear and self.updates == 1:
            # A fast start for a model linear in its coordinates (the gears): trusted after its
            # first step where what it now predicts for that step (to first order, which is
            # exact for a gear) beats the nominal parameters by the trust ratio; from the next
            # step on the window decides, counting this step at that fitted error (at the
            # estimate before it, the nominal one, this step would distrust the next one's);
            # the window itself keeps the error before the fit, as the model selection compares.
            fitted = error - J @ (self.theta - before)
            self._first_fit = float(error @ error) - float(fitted @ fitted)
            self.trusted = float(fitted @ fitted) < cfg.trust_ratio * float(nominal_error @ nominal_error)

    def gate(self, residual: np.ndarray, nominal_residual: np.ndarray, jacobian: np.ndarray | None = None) -> bool:
        """The innovation gate of :meth:`update` on one step's weighted errors (and, where
        given, the finiteness of its Jacobian); returns whether the step is refused
        (:attr:`last_rejected`)."""
        cfg = self.config
        checked = (residual, nominal_residual) if jacobian is None else (residual, nominal_residual, jacobian)
        finite = all(np.isfinite(a).all() for a in checked)
        worst = min(np.abs(residual).max(), np.abs(nominal_residual).max()) if finite else np.inf
        level = max(cfg.gate, cfg.gate_spread * statistics.median(self._recent)) if self._recent else cfg.gate
        beyond = worst > level
        self._run = self._run + 1 if beyond else 0
        self._worst = float(worst)
        self.last_rejected = not finite or (beyond and self._run <= cfg.gate_run)
        if self.last_rejected:  # a glitch: neither the estimate nor the nominal robot explains it
            self.rejected += 1
        return self.last_rejected

    def _detect_change(self, identified: float, nominal: float) -> None:
        """The change test (``change_ratio``) on this step's errors with the estimate and with
        the nominal parameters."""
        cfg = self.config
        if not cfg.change_ratio:  # 0 or None (unresolved: off)
            return
        self._history.append((identified, nominal))
        k = cfg.change_steps
        if len(self._history) <= k:
            return
        recent = [e for e, _ in list(self._history)[-k:]]
        now = sum(recent) / k
        before = statistics.median(e for e, _ in list(self._history)[:-k])
        near = sum(e for _, e in list(self._history)[-k:]) / k
        grew = len(self._history) >= k + min(cfg.change_history, cfg.window) and now > cfg.change_ratio * before
        if now > cfg.change_floor and (grew or now > cfg.change_ratio * near):
            if self._before is None and cfg.revert_changes:
                self._before = self.state_dict()
            keep = cfg.change_keep
            self._info *= keep
            self._moment *= keep
            self._energy *= keep
            self._steps *= keep
            self._window.clear()
            self._first_fit = 0.0
            self._history.clear()
            self.trusted = False
            self.changes += 1

    def begin_episode(self) -> bool:
        """A new episode of the same robot: where a change was detected in the last one (and
        ``revert_changes``), back to the estimate from before its first detection; with
        ``retrust``, the trust test's window empty and the estimate untrusted until it beats
        the nominal parameters on this episode's steps. Returns whether it went back."""
        before, self._before = self._before, None
        if before is not None:
            self.load_state_dict(before)
        if self.config.retrust:
            self._window.clear()
            self.trusted = False
        return before is not None

    def state_dict(self) -> dict[str, Any]:
        """The identification state, to keep or save."""
        return {"log_scale": self.log_scale.copy(), "info": self._info.copy(), "moment": self._moment.copy(),
                "energy": self._energy.copy(), "steps": self._steps, "first_fit": self._first_fit,
                "updates": self.updates, "trusted": self.trusted,
                "window": [list(pair) for pair in self._window]}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (a state without the trust test's window starts it empty).

        Raises
        ------
        ValueError
            If an entry has the wrong shape, is not finite, or a log-scale lies outside ``bounds``;
            nothing is changed then.
        """
        p = self.p

        def array(key: str, shape: tuple[int, ...]) -> np.ndarray:
            value = np.array(state[key], dtype=float)
            if value.shape != shape:
                raise ValueError(f"'{key}' has shape {value.shape}; this robot's {p} parameters need {shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"'{key}' holds NaN or inf: {value}")
            return value

        log_scale = array("log_scale", (p,))
        low, high = np.log(np.asarray(self.config.bounds, float))
        if np.any(log_scale < low - 1e-9) or np.any(log_scale > high + 1e-9):
            raise ValueError(f"'log_scale' {log_scale} leaves the bounds of the scales {self.config.bounds} (in log)")
        info, moment, energy = array("info", (p, p)), array("moment", (p,)), array("energy", (p,))
        updates = state["updates"]
        if isinstance(updates, bool) or not isinstance(updates, int | np.integer) or updates < 0:
            raise ValueError(f"'updates' must be a count >= 0, got {updates!r}")
        window = np.array(state.get("window", []), dtype=float).reshape(-1, 2)
        if not (np.all(np.isfinite(window)) and np.all(window >= 0)):
            raise ValueError("'window' must hold pairs of finite errors >= 0")
        lam = self.config.forgetting  # a state saved before "steps" was kept: no change detected since
        steps = _finite_at_least_zero(state, "steps", float((1 - lam**updates) / (1 - lam) if lam < 1 else updates))
        first_fit = _finite_at_least_zero(state, "first_fit", 0.0)
        self.theta = np.exp(log_scale) if self.linear else log_scale
        self._steps, self._first_fit = steps, first_fit
        self._info, self._moment, self._energy = info, moment, energy
        self.updates, self.trusted = int(updates), bool(state["trusted"])
        self._window.clear()
        self._window.extend((float(e), float(n)) for e, n in window)


def _finite_at_least_zero(state: dict[str, Any], key: str, default: float) -> float:
    """A saved state's entry ``key`` (``default`` where it predates it), checked."""
    value = state.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not 0 <= value < np.inf:
        raise ValueError(f"'{key}' must be finite and >= 0, got {value!r}")
    return float(value)
