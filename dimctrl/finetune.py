"""Run a pretrained policy on a perturbed robot with and without the residual controller.

``dimctrl finetune`` in library form: for each controller setting and episode, one run of
the pretrained policy (plus, for the residual settings, the
:class:`~dimctrl.baselines.one_step.OneStepController`) on the scenario, recording the
return, the tracking error against the twin's nominal response, the share of steps whose
residual was clipped, and the time per ``compute()`` call.

Controller settings:

=============  ===========================================================================
``none``       the pretrained policy alone (the controller still measures the tracking error)
``gain``       the pretrained action corrected by the identified input gain, no error feedback
``lqr``        gain correction plus the LQR residual
``mpc``        gain correction plus the OSQP MPC residual
``lqr-drift``  the LQR residual also aimed at the identified drift offset (``cancel_drift``):
               feedback on the measured one-step error, which the defaults leave to the policy
``mfac``       the classical anchor: a model-free adaptive (MFAC) incremental residual,
               pseudo-Jacobian by normalised LMS (:mod:`dimctrl.baselines.mfac`)
``h-lqr``      the horizon residual (:mod:`dimctrl.controllers.horizon`): the nominal
               closed loop as the reference, the identified real robot as the predictor,
               time-varying LQR over 10 steps; identification kept across the episodes
``h-mpc``      the same with the OSQP MPC (actuator range as constraints)
``h-oracle``   evaluation only: ``h-mpc`` predicting with the perturbed simulator itself (no
               identification), the ceiling of the control structure
``h-lqr-learned``, ``h-mpc-learned``
               ``h-lqr`` / ``h-mpc`` with the artifact's learned state twin instead of the
               simulator (``dimctrl fit-twin``): input gains and the linear correction identified
``h-lqr-adapted``, ``h-mpc-adapted``
               the learned twin with its network adapted online instead
               (:mod:`dimctrl.estimators.adaptation`: gradient steps on the recent real steps)
``h-lqr-value``, ``h-mpc-value``, ``h-oracle-value``
               ``h-lqr`` / ``h-mpc`` / ``h-oracle`` with the policy's value at the horizon's
               end in the objective (``ResidualConfig.terminal_value``; ``dimctrl fit-value``)
=============  ===========================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl import rollout
from dimctrl.baselines.one_step import OneStepConfig, OneStepController
from dimctrl.config import check_types
from dimctrl.envs import make_env, mujoco_handles
from dimctrl.resources import shown_path
from dimctrl.scenarios import get_scenario
from dimctrl.settings import DEFAULTS, HORIZON, SETTINGS, get_setting

CONTROLLERS = DEFAULTS
"""The settings run when none are named (:mod:`dimctrl.settings` holds them all)."""
# The embedded default: the shipped DIM-SAC InvertedDoublePendulum policy (return 9357) and its
# deep incremental model, on the weakened cart motor (where the policy falls on its own).
DEFAULT_POLICY = "dim-sac-InvertedDoublePendulum-v5"
DEFAULT_SCENARIO = "idp-weak-actuator"


@dataclass(frozen=True)
class FinetuneConfig:
    """What ``dimctrl finetune`` runs."""

    policy: str = DEFAULT_POLICY
    """Policy artifact or shipped policy name (with a dynamics model, or see model)."""
    scenario: str | None = DEFAULT_SCENARIO
    """Scenario name or TOML path (None: the nominal robot)."""
    controllers: tuple[str, ...] = CONTROLLERS
    episodes: int = 10
    """Episodes per controller setting (and per cell of evaluate's matrix)."""
    max_steps: int = 1000
    """Step limit per episode (the environment's own limit applies too)."""
    seed: int = 0
    """Episode i is reset with seed + i (the same starts for every controller)."""
    model: str | None = None
    """Take the one-step baselines' dynamics model from this artifact (None: the policy's own)."""
    twin: str = "learned"
    """What the one-step baselines' reference comes from: learned (the deep incremental model)
    or simulator; the horizon settings name theirs (``h-mpc`` the simulator, ``h-mpc-learned``
    the learned state twin)."""
    horizon: int = 10
    """Steps of the horizon residual's reference and prediction (the ``h-*`` settings); on the
    command line also the one-step MPC's horizon."""
    residual: OneStepConfig = field(default_factory=OneStepConfig)
    """Settings of the one-step controller (its mode is set per controller)."""
    warmup_steps: int | None = None
    """None: the horizon controllers keep their identification from one measured episode to
    the next (a robot running many). A number: they first run this many real steps on the
    robot (their own episodes, seeds from 10000 on) and every measured episode starts from the
    identification those steps left, so each is measured after exactly that experience."""
    fresh: bool = False
    """A new horizon controller for every episode, nothing identified before it (a robot's
    first run), instead of one controller kept over the episodes (a robot running many)."""
    solve_iterations: int | None = None
    """None: the horizon MPC stops each OSQP solve at its time limit (5 ms; the real-time
    default, whose results depend on how busy the machine is). A number: no time limit, at most
    this many OSQP iterations per solve, so a run repeats exactly on any machine (1000 is about
    what fits in 5 ms on a quiet 2-core machine)."""

    def __post_init__(self) -> None:
        check_types(self)
        known = tuple(SETTINGS)
        unknown = [c for c in self.controllers if c not in known]
        if unknown or not self.controllers:
            raise ValueError(f"controllers must be among {', '.join(known)}, got {self.controllers}")
        if self.twin not in ("learned", "simulator"):
            raise ValueError(f"twin must be learned or simulator, got {self.twin!r}")
        if self.episodes < 1 or self.max_steps < 1 or self.horizon < 1:
            raise ValueError("episodes, max_steps and horizon must be >= 1")
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.fresh and self.warmup_steps is not None:
            raise ValueError("fresh (a new controller each episode) and warm-up steps exclude each other")
        if self.solve_iterations is not None and self.solve_iterations < 1:
            raise ValueError(f"solve_iterations must be >= 1, got {self.solve_iterations}")
        if not 0 <= self.seed < 2**32 - self.episodes:
            raise ValueError(f"seed must be a non-negative integer (seeds {self.seed}.. are used), got {self.seed}")


def controller_config(name: str, base: OneStepConfig) -> OneStepConfig:
    """The one-step configuration behind a one-step setting's name (:mod:`dimctrl.settings`)."""
    change = get_setting(name).one_step
    if change is None:
        raise ValueError(f"{name!r} is not a one-step setting")
    return change(base)


@dataclass
class Episode:
    """One episode's record."""

    ret: float
    steps: int
    tracking_rms: float
    """RMS over the episode of the normalised tracking error (1 = a typical one-step change)."""
    saturated_share: float
    """Share of steps whose residual was clipped (increment bound or actuator range)."""
    at_limit_share: float
    """Share of steps with some actuator at the end of its range (every setting, the pretrained one too)."""
    latency_us: list[float]
    errors: list[float]
    gain: list[float] | None
    distance_return: float | None = None
    """Where the task reports it (Reacher's ``reward_dist``): the episode's sum of the negative
    distance to the target, the task's purpose without the reward's charge for the command."""


def make_controller(cfg: FinetuneConfig, name: str) -> tuple[Any, Callable[[], tuple[float, bool, Any]]]:
    """The controller for a setting's name, and a reader of (error_rms, saturated, gain) after a step."""
    if get_setting(name).kind == "mfac":
        from dimctrl.artifacts import load_model, load_policy
        from dimctrl.baselines.mfac import MFACController
        from dimctrl.baselines.twin import ModelTwin, SimulatorTwin
        from dimctrl.frozen import FrozenPolicy

        policy = load_policy(cfg.policy)
        model_twin = ModelTwin(load_model(cfg.model or cfg.policy, policy.env_id))
        twin = model_twin if cfg.twin == "learned" else SimulatorTwin(policy.env_id, scale=model_twin.scale())
        spec = policy.action_spec
        mfac = MFACController(FrozenPolicy(policy), twin, spec.low, spec.high)
        return mfac, reader(mfac)
    ctrl = OneStepController.from_artifact(
        cfg.policy, twin=cfg.twin, config=controller_config(name, cfg.residual), model_path=cfg.model
    )
    return ctrl, reader(ctrl)


def reader(ctrl: Any) -> Callable[[], tuple[float, bool, Any]]:
    """(tracking error, clipped, gain) of a controller's last step: the fields every
    controller's ``diagnostics`` shares."""

    def read() -> tuple[float, bool, Any]:
        d = ctrl.diagnostics
        assert d is not None
        return float(d.tracking_error), bool(d.clipped), None if d.gain is None else [float(g) for g in d.gain]

    return read


_PARTS = {
    "model": "a dynamics model (train with --algo dim-sac, or pass --model a fit-model output)",
    "state_twin": "a learned state twin (dimctrl fit-twin --policy POLICY --out NEW)",
    "value": "the policy's value (dimctrl fit-value --policy POLICY --out NEW)",
}


def required_parts(name: str) -> tuple[str, ...]:
    """The artifact parts controller setting ``name`` builds on beside the policy."""
    return get_setting(name).parts


def check_parts(cfg: FinetuneConfig) -> None:
    """Refuse, before any episode runs, controller settings whose artifact parts are missing.

    Raises
    ------
    ArtifactError
        Naming the setting, the part it needs and how to add it.
    """
    from dimctrl.artifacts import artifact_dir, read_metadata
    from dimctrl.errors import ArtifactError

    policy = read_metadata(artifact_dir(cfg.policy))
    model = policy if cfg.model is None else read_metadata(artifact_dir(cfg.model))
    for name in cfg.controllers:
        for part in required_parts(name):
            if part not in (model if part == "model" else policy):
                where = cfg.model if part == "model" and cfg.model is not None else cfg.policy
                raise ArtifactError(f"controller setting {name!r} needs {_PARTS[part]}; {where} has none")


def horizon_controller(cfg: FinetuneConfig, name: str) -> tuple[Any, Callable[[], tuple[float, bool, Any]]]:
    """The horizon residual controller for ``h-lqr`` / ``h-mpc``, and its reader."""
    from dimctrl.controllers.horizon import ResidualController

    setting = get_setting(name)
    config = replace(setting.residual_config(), horizon=cfg.horizon)
    if cfg.solve_iterations is not None:  # the MPC's work bounded by iterations, not by the clock
        config = replace(config, time_limit=3600.0, max_iter=cfg.solve_iterations)
    # The ceiling predicts with the true robot's model: each episode's own (run_episode gives it).
    ceiling = setting.ceiling and cfg.scenario is not None
    ctrl = ResidualController.from_artifact(cfg.policy, config=config, ceiling=ceiling)
    if cfg.scenario is not None:  # the robot's delay, actuator limits and sensor noise are known (its datasheet)
        from dimctrl.controllers.facts import RobotFacts

        ctrl.set_facts(RobotFacts.of_scenario(cfg.scenario, ctrl.policy_low, ctrl.policy_high, setting.ceiling))

    return ctrl, reader(ctrl)


def run_episode(cfg: FinetuneConfig, name: str, index: int, made: Any = None) -> Episode:
    """One episode of controller setting ``name`` with seed ``cfg.seed + index``.

    ``made`` is a ``(controller, reader)`` pair to reuse (the horizon controllers keep their
    identification from one episode to the next, as on a real robot); None makes a new one.
    """
    seed = cfg.seed + index
    ctrl, read = made if made is not None else make_controller(cfg, name)
    env = make_env(ctrl_env_id(cfg), scenario=cfg.scenario, seed=seed)
    low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
    margin = 1e-3 * (high - low)  # "at the limit": within 0.1% of the range (solver tolerances)
    errors: list[float] = []
    counts = {"saturated": 0, "at_limit": 0}
    gain: Any = None

    changes_at = get_scenario(cfg.scenario).at_step if cfg.scenario is not None else 0

    def record(step: int, obs: np.ndarray, action: np.ndarray, seconds: float) -> None:
        nonlocal gain
        if changes_at and step == changes_at and get_setting(name).ceiling:  # the robot has just changed
            ctrl.set_true_model(mujoco_handles(env)[0])
        error, clipped, gain = read()
        errors.append(error)
        counts["saturated"] += int(clipped)
        counts["at_limit"] += int(bool(np.any((action <= low + margin) | (action >= high - margin))))

    try:

        def robot(obs: np.ndarray, info: dict[str, Any]) -> None:
            if get_setting(name).ceiling and cfg.scenario is not None:  # the ceiling: this episode's robot
                ctrl.set_true_model(mujoco_handles(env)[0])

        episode = rollout.run_episode(env, ctrl, seed, cfg.max_steps, record, robot)
    finally:
        env.close()
    steps = episode.steps
    rms = float(np.sqrt(np.mean(np.square(errors[1:])))) if len(errors) > 1 else 0.0
    return Episode(
        episode.ret, steps, rms, counts["saturated"] / max(steps, 1), counts["at_limit"] / max(steps, 1),
        episode.latency_us, errors, gain, episode.distance_return,
    )  # fmt: skip


def warm_up(cfg: FinetuneConfig, name: str, made: Any, steps: int) -> dict[str, Any]:
    """Run the controller ``steps`` real steps on the robot (episodes from seed 10000 on, the
    last one cut at the budget); returns the identification state they leave."""
    ctrl = made[0]
    left, index = steps, 0
    while left > 0:
        episode = run_episode(replace(cfg, seed=10_000, max_steps=min(cfg.max_steps, left)), name, index, made)
        left -= episode.steps
        index += 1
    return dict(ctrl.identification_state())


def ctrl_env_id(cfg: FinetuneConfig) -> str:
    """The environment of the policy artifact."""
    from dimctrl.artifacts import artifact_dir, read_metadata

    return str(read_metadata(artifact_dir(cfg.policy))["env_id"])


def run(cfg: FinetuneConfig, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every controller setting for ``cfg.episodes`` episodes; returns the JSON-ready result."""
    say = progress or (lambda _msg: None)
    env_id = ctrl_env_id(cfg)
    check_parts(cfg)
    rows: dict[str, Any] = {}
    traces: dict[str, list[list[float]]] = {}
    for name in cfg.controllers:
        episodes = []
        kept = horizon_controller(cfg, name) if name in HORIZON and not cfg.fresh else None
        learned = None
        if kept is not None and cfg.warmup_steps is not None:
            say(f"{name}: {cfg.warmup_steps} warm-up steps")
            learned = warm_up(cfg, name, kept, cfg.warmup_steps)
        for i in range(cfg.episodes):
            say(f"{name}: episode {i + 1}/{cfg.episodes}")
            if learned is not None and kept is not None:
                kept[0].load_identification(learned)
            made = horizon_controller(cfg, name) if name in HORIZON and cfg.fresh else kept
            episodes.append(run_episode(cfg, name, i, made))
        returns = np.array([e.ret for e in episodes])
        latency = np.concatenate([e.latency_us for e in episodes])
        traces[name] = [e.errors for e in episodes]
        rows[name] = {
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "returns": returns.tolist(),
            "steps": [e.steps for e in episodes],
            "tracking_rms": float(np.mean([e.tracking_rms for e in episodes])),
            "saturated_share": float(np.mean([e.saturated_share for e in episodes])),
            "at_limit_share": float(np.mean([e.at_limit_share for e in episodes])),
            "latency_us_median": float(np.median(latency)),
            "latency_us_p99": float(np.percentile(latency, 99)),
            "identified_gain": episodes[-1].gain,
        }
        if all(e.distance_return is not None for e in episodes):
            distance = np.array([e.distance_return for e in episodes], float)
            rows[name]["distance_return_mean"] = float(distance.mean())
            rows[name]["distance_returns"] = distance.tolist()
            rows[name]["distance_mean"] = float(np.mean([-e.distance_return / e.steps for e in episodes]))  # type: ignore[operator]
    # The error over time is shown for the episode some controller kept going longest.
    shown = int(np.argmax([max(rows[n]["steps"][i] for n in rows) for i in range(cfg.episodes)]))
    for name in rows:
        rows[name]["error_trace"] = [float(x) for x in traces[name][shown]]
    return {
        "env_id": env_id,
        "policy": shown_path(cfg.policy),
        "model": shown_path(cfg.model),
        "scenario": cfg.scenario,
        "twin": cfg.twin,
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "warmup_steps": cfg.warmup_steps,
        "fresh": cfg.fresh,
        "solve_iterations": cfg.solve_iterations,
        "trace_episode": shown,
        "controllers": rows,
    }


def plot(result: dict[str, Any], path: Path) -> Path:
    """Return per controller (mean and episodes), and the tracking error over the first episode."""
    from dimctrl.plotting import pyplot, save_figure

    rows = result["controllers"]
    names = list(rows)
    fig, (left, right) = pyplot().subplots(1, 2, figsize=(11, 4), dpi=120)
    x = np.arange(len(names))
    left.bar(x, [rows[n]["return_mean"] for n in names], alpha=0.8, label="mean")
    for i, n in enumerate(names):
        label = "episodes" if i == 0 else None
        left.plot([i] * len(rows[n]["returns"]), rows[n]["returns"], "k.", alpha=0.6, label=label)
    left.legend(loc="upper right")
    left.set_xticks(x, names)
    left.set_ylabel("episode return")
    left.set_title(f"{result['env_id']} on {result['scenario'] or 'nominal'}")
    left.grid(alpha=0.3, axis="y")
    for n in names:
        right.plot(rows[n]["error_trace"], label=n, lw=1)
    right.set_yscale("log")
    right.set_xlabel(f"step (episode seed {result['seed'] + result.get('trace_episode', 0)})")
    right.set_ylabel("tracking error (normalised RMS)")
    right.grid(alpha=0.3)
    right.legend()
    fig.tight_layout()
    return save_figure(fig, path)
