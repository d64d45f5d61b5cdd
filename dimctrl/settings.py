"""The named controller settings of ``dimctrl finetune`` and ``dimctrl evaluate``: one registry.

Each :class:`Setting` says which controller it builds, with which configuration, and which
artifact parts it needs; nothing else parses a setting's name. :data:`DEFAULTS` are the
settings run when none are named.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

from dimctrl.baselines.identification import IdentificationConfig
from dimctrl.baselines.one_step import OneStepConfig
from dimctrl.controllers.config import ResidualConfig
from dimctrl.controllers.supervisor import SupervisorConfig
from dimctrl.errors import UnknownNameError
from dimctrl.estimators.adaptation import AdaptationConfig
from dimctrl.estimators.correction import CorrectionConfig
from dimctrl.estimators.physics_id import PhysicsConfig

VALUE_WEIGHT = 1.0
"""``ResidualConfig.terminal_value`` of the ``-value`` settings."""


@dataclass(frozen=True)
class Setting:
    """One named controller setting."""

    name: str
    kind: Literal["one-step", "mfac", "horizon"]
    """The paper's one-step controller, MFAC, or the horizon residual (``ResidualController``)."""
    description: str
    one_step: Callable[[OneStepConfig], OneStepConfig] | None = None
    """The one-step configuration from the run's base one (``kind == "one-step"``)."""
    residual: Callable[[], ResidualConfig] | None = None
    """The horizon residual's configuration (``kind == "horizon"``)."""
    ceiling: bool = False
    """Predict with the true robot's model (evaluation only)."""
    parts: tuple[str, ...] = ()
    """Artifact parts it needs beside the policy: ``model``, ``state_twin``, ``value``."""
    default: bool = False
    """Among the settings run when none are named."""

    def residual_config(self) -> ResidualConfig:
        """The horizon residual's configuration (the defaults where the setting has none)."""
        return self.residual() if self.residual is not None else ResidualConfig()


def _one_step(name: str, description: str, change: Callable[[OneStepConfig], OneStepConfig], default: bool) -> Setting:
    # The one-step baselines linearise the deep incremental model; "none" (the policy alone) needs nothing.
    parts = () if name == "none" else ("model",)
    return Setting(name, "one-step", description, one_step=change, parts=parts, default=default)


def _horizon(
    name: str, description: str, residual: Callable[[], ResidualConfig] | None = None, ceiling: bool = False,
    parts: tuple[str, ...] = (), default: bool = False,
) -> Setting:  # fmt: skip
    return Setting(name, "horizon", description, residual=residual, ceiling=ceiling, parts=parts, default=default)


def _learned() -> ResidualConfig:  # the learned twin: its gains and the linear correction identified
    return ResidualConfig(twin="learned", correction=CorrectionConfig(enabled=True))


def _adapted() -> ResidualConfig:  # the learned twin, its network adapted (no structured identification)
    return ResidualConfig(
        twin="learned", physics=PhysicsConfig(enabled=False), adaptation=AdaptationConfig(enabled=True)
    )


def _valued(mode: Any) -> Callable[[], ResidualConfig]:  # the policy's value at the horizon's end in the objective
    return lambda: ResidualConfig(mode=mode, terminal_value=VALUE_WEIGHT)


_ALL = [
    _one_step(
        "none",
        "the pretrained policy alone",
        lambda b: replace(b, mode="none", identification=IdentificationConfig(mode="off")),
        True,
    ),
    _one_step(
        "gain", "the pretrained action corrected by the identified input gain", lambda b: replace(b, mode="none"), True
    ),
    _one_step("lqr", "the paper's one-step LQR residual", lambda b: replace(b, mode="lqr"), False),
    _one_step("mpc", "the paper's one-step MPC residual", lambda b: replace(b, mode="mpc"), False),
    _one_step(
        "lqr-drift",
        "the one-step LQR also cancelling the model's drift",
        lambda b: replace(b, mode="lqr", cancel_drift=True),
        True,
    ),
    Setting("mfac", "mfac", "model-free adaptive control around the pretrained policy", parts=("model",), default=True),
    _horizon("h-lqr", "the horizon residual, Riccati", lambda: ResidualConfig(mode="lqr"), default=True),
    _horizon("h-mpc", "the horizon residual, OSQP MPC", default=True),
    _horizon("h-oracle", "the MPC predicting with the true robot (the ceiling)", ceiling=True, default=True),
    _horizon(
        "h-mpc-ff",
        "h-mpc with the identified gears' feed-forward whatever the twin (by default where a simulator predicts)",
        lambda: ResidualConfig(feedforward="gears"),
    ),
    _horizon(
        "h-oracle-ff",
        "h-oracle with the true gears' feed-forward",
        lambda: ResidualConfig(feedforward="gears"),
        ceiling=True,
    ),
    _horizon(
        "h-mpc-euler",
        "h-mpc on simulator copies integrated by semi-implicit Euler (3x faster than RK4)",
        lambda: ResidualConfig(integrator="euler"),
    ),
    _horizon(
        "h-oracle-euler",
        "h-oracle on a true-robot copy integrated by semi-implicit Euler",
        lambda: ResidualConfig(integrator="euler"),
        ceiling=True,
    ),
    _horizon(
        "h-mpc-exact-identified",
        "h-mpc whose identification, its sensitivities too, steps with the model's own integrator",
        lambda: ResidualConfig(identify_integrator="model"),
    ),
    _horizon(
        "h-mpc-euler-identified",
        "h-mpc whose identification judges the robot's steps against the copies' cheaper integrator",
        lambda: ResidualConfig(identify_integrator="same"),
    ),
    _horizon(
        "h-mpc-no-added-armature",
        "h-mpc identifying no armature where the nominal model has none (the scales of what it has alone)",
        lambda: ResidualConfig(physics=PhysicsConfig(additive=())),
    ),
    _horizon(
        "h-mpc-own-integrator",
        "h-mpc on simulator copies integrated as the robot's model says (RK4 on the shipped tasks)",
        lambda: ResidualConfig(integrator="model"),
    ),
    _horizon(
        "h-oracle-own-integrator",
        "h-oracle integrated as the robot's model says",
        lambda: ResidualConfig(integrator="model"),
        ceiling=True,
    ),
    _horizon(
        "h-mpc-one-thread",
        "h-mpc on one thread (by default the reference and half the probes step on a second core where a step is dear)",
        lambda: ResidualConfig(side_thread="off"),
    ),
    _horizon(
        "h-mpc-long-gears",
        "h-mpc whose simpler models (the gears) keep the full model's memory (0.999 a step) where a contact can occur",
        lambda: ResidualConfig(physics=PhysicsConfig(simpler_forgetting=0.999)),
    ),
    _horizon(
        "h-mpc-osqp",
        "h-mpc whose constrained problems OSQP alone solves (by default DAQP's active-set method first)",
        lambda: ResidualConfig(qp_solver="osqp"),
    ),
    _horizon(
        "h-mpc-inline",
        "h-mpc learning from each step before its action (by default after it where a step is dear: Hopper)",
        lambda: ResidualConfig(deferred_learning="off"),
    ),
    _horizon(
        "h-mpc-deferred",
        "h-mpc learning from each step after its action, on every robot (by default where a step is dear)",
        lambda: ResidualConfig(deferred_learning="on"),
    ),
    _horizon(
        "h-mpc-exact-probes",
        "h-mpc with every finite-difference probe integrated as the predictions are (RK4 on Hopper)",
        lambda: ResidualConfig(fast_probes=()),
    ),
    _horizon(
        "h-mpc-fast-probes",
        "h-mpc with the Jacobians' probes by semi-implicit Euler too (where the predictions use RK4)",
        lambda: ResidualConfig(fast_probes=("identification", "jacobians")),
    ),
    _horizon(
        "h-oracle-fast-probes",
        "h-oracle with the Jacobians' probes by semi-implicit Euler",
        lambda: ResidualConfig(fast_probes=("jacobians",)),
        ceiling=True,
    ),
    _horizon(
        "h-mpc-no-simpler",
        "h-mpc without the gears-only model beside the young full identification",
        lambda: ResidualConfig(physics=PhysicsConfig(simpler=())),
    ),
    _horizon(
        "h-mpc-no-rivals",
        "h-mpc with the gears alone as the simpler model (no damping-only or armature-only rival)",
        lambda: ResidualConfig(physics=PhysicsConfig(rivals=())),
    ),
    _horizon(
        "h-mpc-per-body",
        "h-mpc with one mass scale per body on every robot (the default where a contact can occur)",
        lambda: ResidualConfig(physics=PhysicsConfig(apart=("body_mass",))),
    ),
    _horizon(
        "h-mpc-grouped-masses",
        "h-mpc with one mass scale for all bodies on every robot (the default where nothing touches)",
        lambda: ResidualConfig(physics=PhysicsConfig(apart=())),
    ),
    _horizon(
        "h-mpc-no-ff",
        "h-mpc predicting the policy's actions as they are (no feed-forward of the identified gears)",
        lambda: ResidualConfig(feedforward="none"),
    ),
    _horizon(
        "h-mpc-detect",
        "h-mpc with change detection on whatever the robot (by default off where contacts can occur)",
        lambda: ResidualConfig(physics=PhysicsConfig(change_ratio=10.0)),
    ),
    _horizon(
        "h-mpc-additive",
        "h-mpc identifying damping and armature where the nominal model has none, on every robot",
        lambda: ResidualConfig(physics=PhysicsConfig(additive=("joint_damping", "joint_armature"))),
    ),
    _horizon(
        "h-mpc-retrust",
        "h-mpc whose kept estimate earns trust again each episode on every robot (by default where contacts occur)",
        lambda: ResidualConfig(physics=PhysicsConfig(retrust=True)),
    ),
    _horizon(
        "h-mpc-friction-loss",
        "h-mpc also identifying dry friction (friction loss) in the driven joints that have none",
        lambda: ResidualConfig(physics=PhysicsConfig(additive=("joint_frictionloss",))),
    ),
    _horizon(
        "h-mpc-learn-half",
        "h-mpc learning from every second step once the model is settled (the others judged by the gate alone)",
        lambda: ResidualConfig(physics=PhysicsConfig(learn_every=2)),
    ),
    _horizon(
        "h-mpc-held",
        "h-mpc linearising every third step (the linearisation and the MPC's matrices held between)",
        lambda: ResidualConfig(relinearize=3),
    ),
    _horizon(
        "h-mpc-each-step",
        "h-mpc solving a plan at every step (by default at most every third where nothing touches)",
        lambda: ResidualConfig(replan=1),
    ),
    _horizon(
        "h-mpc-replan3",
        "h-mpc keeping a plan's residuals as solved between plans, without the LQR correction of the deviation",
        lambda: ResidualConfig(replan=3, replan_feedback=False),
    ),
    _horizon(
        "h-mpc-lqr-fallback",
        "h-mpc falling back to the LQR plan where OSQP does not solve (by default no residual while a model is young)",
        lambda: ResidualConfig(fallback="lqr"),
    ),
    _horizon(
        "h-mpc-supervised",
        "h-mpc with the supervisor: faded to the gain correction where it drifts from the reference",
        lambda: ResidualConfig(supervisor=SupervisorConfig()),
    ),
    _horizon(
        "h-lqr-learned",
        "h-lqr on the learned state twin",
        lambda: replace(_learned(), mode="lqr"),
        parts=("state_twin",),
    ),
    _horizon("h-mpc-learned", "h-mpc on the learned state twin", _learned, parts=("state_twin",)),
    _horizon(
        "h-lqr-adapted",
        "h-lqr, the learned twin's network adapted",
        lambda: replace(_adapted(), mode="lqr"),
        parts=("state_twin",),
    ),
    _horizon("h-mpc-adapted", "h-mpc, the learned twin's network adapted", _adapted, parts=("state_twin",)),
    _horizon("h-lqr-value", "h-lqr with the policy's value as the objective", _valued("lqr"), parts=("value",)),
    _horizon("h-mpc-value", "h-mpc with the policy's value as the objective", _valued("mpc"), parts=("value",)),
    _horizon("h-oracle-value", "h-oracle with the policy's value", _valued("mpc"), ceiling=True, parts=("value",)),
]
SETTINGS: dict[str, Setting] = {s.name: s for s in _ALL}
"""Every setting by name."""
DEFAULTS = tuple(s.name for s in _ALL if s.default)
"""The settings run when none are named (not the one-step ``lqr`` and ``mpc``: under their
defaults they return what ``gain`` returns)."""
HORIZON = tuple(s.name for s in _ALL if s.kind == "horizon")
"""The horizon residual's settings."""


def get_setting(name: str) -> Setting:
    """The setting of that name.

    Raises
    ------
    UnknownNameError
        Listing the known ones.
    """
    try:
        return SETTINGS[name]
    except KeyError:
        raise UnknownNameError(f"unknown controller setting {name!r}; one of: {', '.join(SETTINGS)}") from None
