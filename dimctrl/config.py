"""Configuration: one frozen dataclass per component.

The CLI builds these at the edge and passes them down; nothing below the CLI mutates a
config or writes derived values back into one. Every field carries a one-line docstring
(the string literal after it), which the CLI uses as help text.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import math
import numbers
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal


@dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic hyperparameters (defaults follow Haarnoja et al. 2018 and SB3)."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics and temperature (one fused optimiser step)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak factor of the target critics (target <- (1 - tau) target + tau online)."""
    batch_size: int = 256
    """Transitions per gradient update."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    target_entropy: float | None = None
    """Entropy target; None means -action_dim."""
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    """Bounds of the actor's log standard deviation."""
    fast_matmul: bool = True
    """Use oneDNN's fp32 kernels where they are fp32-accurate on this machine (dimctrl.fastmath)."""
    hand_backward: bool = True
    """Compute the update's gradients with the backward pass written out in
    ``dimctrl.agents.sac_backward`` (the same gradients as autograd on ``SAC.losses``, to
    rounding, and faster on a CPU); False differentiates ``SAC.losses`` with autograd, for
    anyone changing the losses."""
    actor_delay: int = 0
    """Updates in which only the critics learn (the actor and the temperature wait): fine-tuning
    a pretrained actor with fresh critics (``--init-from`` a policy artifact), an actor
    improved against an untrained critic first unlearns what it knew. Measured (shipped
    DIM-SAC actors, 10 episodes): 400 critic-only updates (learning from step 200) did not
    stop that: Hopper with weakened motors 56 / 316 after 1000 / 5000 real steps (49 / 341
    without, the pretrained actor 435), InvertedDoublePendulum damped 132 / 204 (25 / 215;
    285)."""

    def __post_init__(self) -> None:
        check_types(self)
        _require(all(h > 0 for h in self.hidden) and len(self.hidden) > 0, "hidden", "positive widths")
        _require(self.actor_delay >= 0, "actor_delay", "a non-negative integer")
        for name in ("lr", "init_alpha"):
            _require(getattr(self, name) > 0, name, "a positive number")
        _require(0.0 <= self.gamma <= 1.0, "gamma", "a number in [0, 1]")
        _require(0.0 < self.tau <= 1.0, "tau", "a number in (0, 1]")
        _require(self.batch_size > 0, "batch_size", "a positive integer")
        _require(self.log_std_bounds[0] < self.log_std_bounds[1], "log_std_bounds", "(low, high) with low < high")


FORMS: tuple[str, ...] = ("paper", "affine", "delta")
"""Forms of the deep incremental model (see dimctrl.models.incremental)."""
INPUTS: tuple[str, ...] = ("s", "a_prev", "a")
"""Possible inputs of the model's networks."""
LOSSES: tuple[str, ...] = ("mse", "nll")
"""Training losses of the deep incremental model (see dimctrl.models.incremental)."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a deep incremental model."""

    form: str = "affine"
    """paper (s + L da), affine (s + g + L da) or delta (s + f(s, a))."""
    inputs: tuple[str, ...] = ("s", "a_prev")
    """Inputs of the networks for L and g, from s, a_prev, a (delta always uses s, a)."""
    hidden: tuple[int, ...] = (200, 200, 200)
    """Hidden layer widths."""
    diagonal: bool = False
    """Diagonal L (square L only: as many state coordinates as actions)."""
    loss: str = "mse"
    """mse (squared error of the standardised state change) or nll (the same prediction
    plus a learned log-variance per coordinate, fitted by the Gaussian negative
    log-likelihood as MBPO's ensemble members are)."""
    members: int = 1
    """Networks of this form fitted side by side (each on its own minibatches) whose
    predictions are averaged: the mean of affine-in-da predictions is affine in da again."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.members < 1:
            raise ValueError(f"config field 'members' must be a positive integer, got {self.members}")
        if self.loss not in LOSSES:
            raise ValueError(f"config field 'loss' must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.form not in FORMS:
            raise ValueError(f"config field 'form' must be one of {', '.join(FORMS)}, got {self.form!r}")
        if not self.inputs or any(i not in INPUTS for i in self.inputs) or len(set(self.inputs)) != len(self.inputs):
            raise ValueError(
                f"config field 'inputs' must be distinct names from {', '.join(INPUTS)}, got {self.inputs}"
            )
        if self.form == "affine" and "a" in self.inputs:
            raise ValueError("the affine form must not feed a_t to g and L: it would no longer be linear in da")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError("config field 'hidden' must be positive widths")

    @property
    def label(self) -> str:
        """A short name such as ``paper[s,a_prev,a]`` or ``affine``."""
        suffix = ("-diag" if self.diagonal else "") + ("-nll" if self.loss == "nll" else "")
        suffix += f"-x{self.members}" if self.members > 1 else ""
        if self.form == "paper" and self.inputs != ("s", "a_prev"):
            return f"paper[{','.join(self.inputs)}]{suffix}"
        return self.form + suffix


@dataclass(frozen=True)
class EnsembleConfig:
    """Architecture of the probabilistic ensemble (MBPO's defaults)."""

    members: int = 7
    """Ensemble members."""
    elites: int = 5
    """Members used for prediction, by held-out error."""
    hidden: tuple[int, ...] = (200, 200, 200, 200)
    """Hidden layer widths of each member."""

    def __post_init__(self) -> None:
        check_types(self)
        if not 1 <= self.elites <= self.members:
            raise ValueError(f"need 1 <= elites <= members, got {self.elites} of {self.members}")


@dataclass(frozen=True)
class FitConfig:
    """Settings of model fitting."""

    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 0.0
    """Adam (L2) weight decay."""
    batch_size: int = 256
    """Rows per minibatch (per member for ensembles)."""
    holdout: float = 0.2
    """Share of rows held out for early stopping."""
    patience: int = 5
    """Epochs without improvement before stopping."""
    min_rel_improvement: float = 0.01
    """Relative drop of the held-out error that counts as an improvement."""
    max_epochs: int = 200
    """Upper bound on epochs."""
    max_holdout: int = 5000
    """Upper bound on held-out rows (keeps evaluation cheap on large buffers)."""

    def __post_init__(self) -> None:
        check_types(self)
        if not 0.0 < self.holdout < 1.0:
            raise ValueError("config field 'holdout' must be in (0, 1)")
        for name in ("lr", "batch_size", "patience", "max_epochs", "max_holdout"):
            if getattr(self, name) <= 0:
                raise ValueError(f"config field {name!r} must be positive")


@dataclass(frozen=True)
class DynaConfig:
    """Model-based settings of DIM-SAC (defaults follow MBPO's InvertedPendulum setup)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Form and architecture of the deep incremental model."""
    fit: FitConfig = field(default_factory=lambda: FitConfig(max_epochs=25, patience=3))
    """Stopping rule of each refit (warm-started, so a few epochs suffice)."""
    epoch_length: int = 250
    """Environment steps between model refits."""
    rollouts_per_step: int = 400
    """One-step model rollouts per environment step."""
    model_retain_epochs: int = 1
    """Epochs of rollouts the model buffer keeps."""
    real_ratio: float = 0.05
    """Share of real transitions in each SAC batch."""
    prior: str = "none"
    """Prior for L: none, or simulator (the nominal simulator's input matrix)."""
    rollout_schedule: tuple[int, int, int, int] = (1, 1, 1, 1)
    """Model rollout length: (first epoch, last epoch, length before, length after), linear
    in between (MBPO's schedule); DIM-SAC's paper form imagines one step."""
    oracle: bool = False
    """Imagine with the nominal simulator instead of the learned model: DIM-SAC's scheme with
    perfect predictions, the ceiling a better model could reach (a diagnosis, not a method;
    the model is still fitted and saved)."""

    def __post_init__(self) -> None:
        check_types(self)
        _check_model_based(self)
        if self.prior not in ("none", "simulator"):
            raise ValueError(f"config field 'prior' must be none or simulator, got {self.prior!r}")


def _check_model_based(cfg: Any) -> None:
    if cfg.epoch_length <= 0 or cfg.rollouts_per_step <= 0 or cfg.model_retain_epochs <= 0:
        raise ValueError("epoch_length, rollouts_per_step and model_retain_epochs must be positive")
    if not 0.0 <= cfg.real_ratio <= 1.0:
        raise ValueError("config field 'real_ratio' must be in [0, 1]")
    first, last, before, after = cfg.rollout_schedule
    if not (0 <= first <= last and before >= 1 and after >= 1):
        raise ValueError(
            "config field 'rollout_schedule' must be (first epoch, last epoch, length before, length after) "
            f"with 0 <= first <= last and lengths >= 1, got {cfg.rollout_schedule}"
        )


def rollout_length(schedule: tuple[int, int, int, int], epoch: int) -> int:
    """The model rollout length at a training epoch (MBPO's linear schedule)."""
    first, last, before, after = schedule
    if epoch <= first or last == first:
        return before if epoch <= first else after
    frac = min(1.0, (epoch - first) / (last - first))
    return int(before + frac * (after - before))  # truncated, as in MBPO


@dataclass(frozen=True)
class MBPOConfig:
    """Model-based settings of MBPO (Janner et al. 2019); defaults are its InvertedPendulum
    configuration (per-task values: :data:`dimctrl.bench.learning_curves.PRESETS`, which
    ``dimctrl pretrain --algo mbpo`` applies)."""

    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    """The probabilistic ensemble (7 members, 5 elites, 4x200 swish)."""
    fit: FitConfig = field(default_factory=lambda: FitConfig(patience=5, max_epochs=100))
    """Each refit (warm-started; stops after 5 epochs without held-out improvement)."""
    epoch_length: int = 250
    """Environment steps between model refits."""
    rollouts_per_step: int = 400
    """Model rollouts started per environment step (MBPO's 100k per 250-step epoch)."""
    rollout_schedule: tuple[int, int, int, int] = (20, 100, 1, 1)
    """Rollout length: (first epoch, last epoch, length before, length after), linear between."""
    model_retain_epochs: int = 1
    """Epochs of rollouts the model buffer keeps."""
    real_ratio: float = 0.05
    """Share of real transitions in each SAC batch."""

    def __post_init__(self) -> None:
        check_types(self)
        _check_model_based(self)


@dataclass(frozen=True)
class MnMConfig:
    """The additions of MnM (Eysenbach et al. 2022) to MBPO's settings (see dimctrl.training.mnm)."""

    classifier_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each of the two real-vs-model classifiers."""
    classifier_lr: float = 3e-4
    """Adam learning rate of the classifiers."""
    classifier_batch: int = 256
    """Real and model rows each per classifier update."""
    input_noise: float = 0.1
    """Gaussian noise (in standardised units) added to the classifiers' inputs while they
    learn, which keeps the log-ratio smooth (DARC's regulariser)."""
    reward_weight: float = 1.0
    """Weight of the log-ratio added to the reward of model transitions."""
    ratio_clip: float = 10.0
    """The log-ratio is clipped to [-ratio_clip, ratio_clip]."""
    model_steps: int = 50
    """Gradient steps on the model's share of the bound after each maximum-likelihood refit."""
    model_weight: float = 0.1
    """Weight of the bound (log-ratio and value) against the likelihood in those steps."""

    def __post_init__(self) -> None:
        check_types(self)
        _require(all(h > 0 for h in self.classifier_hidden), "classifier_hidden", "positive widths")
        for name in ("classifier_lr", "classifier_batch", "ratio_clip"):
            _require(getattr(self, name) > 0, name, "a positive number")
        for name in ("input_noise", "reward_weight", "model_steps", "model_weight"):
            _require(getattr(self, name) >= 0, name, "a non-negative number")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (environment interaction, evaluation, checkpoints)."""

    env_id: str = "InvertedPendulum-v5"
    """Environment id (Gymnasium id, or dmc:DOMAIN-TASK for the dm_control suite)."""
    algo: str = "sac"
    """Training algorithm."""
    steps: int = 20_000
    """Environment steps to train for."""
    seed: int = 0
    """Seed of the environment, the networks and the replay sampling."""
    learning_starts: int = 1_000
    """Steps of uniform random actions before learning begins."""
    updates_per_step: int = 1
    """Gradient updates per environment step (update-to-data ratio)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (capped at the number of steps)."""
    eval_every: int = 1_000
    """Evaluate the deterministic policy every this many steps (0 disables)."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    checkpoint_every: int = 5_000
    """Write a resumable checkpoint every this many steps (0: only at the end or on interrupt)."""
    log_every: int = 250
    """Write training metrics every this many steps."""
    device: str = "auto"
    """Torch device: auto, cpu or cuda."""
    scenario: str | None = None
    """Train on a perturbed scenario (name or TOML path) instead of the nominal task."""
    init_from: str | None = None
    """Start from the SAC agent (networks, temperature, optimiser) in this run folder's
    checkpoint, e.g. to fine-tune a pretrained policy on a scenario; or from a policy artifact
    (a shipped policy's name): its actor, with fresh critics. The first learning_starts steps
    then act with that policy instead of uniformly at random."""
    policy: str = "absolute"
    """absolute (the policy maps s_t to a_t) or incremental (the paper's da_d: it sees
    (s_t, a_{t-1}) and moves each actuator by at most increment_limit of its range per step;
    see dimctrl.envs.incremental)."""
    increment_limit: float = 0.2
    """Incremental policies: the largest change of an actuator per step, share of its range."""
    sac: SACConfig = field(default_factory=SACConfig)
    """SAC hyperparameters."""
    dyna: DynaConfig = field(default_factory=DynaConfig)
    """Model-based settings (algo dim-sac only)."""
    mbpo: MBPOConfig = field(default_factory=MBPOConfig)
    """Model-based settings of algos mbpo and mnm."""
    mnm: MnMConfig = field(default_factory=MnMConfig)
    """MnM's classifier and bound (algo mnm only)."""
    reward: str = "auto"
    """Reward of imagined transitions (model-based algos): known (the task's function, four
    tasks), learned (a model r(s, a, s') fitted on the real transitions), or auto (known where
    dimctrl knows the task, else learned); see dimctrl.models.outcomes."""
    termination: str = "auto"
    """Termination of imagined transitions: known, learned (a classifier of the next state),
    never, module:function (the user's, called with the (B, n) next observations, returning
    (B,) booleans), or auto (known; never on dm_control tasks; else learned)."""

    def __post_init__(self) -> None:
        check_types(self)
        _require(self.steps > 0, "steps", "a positive integer")
        _require(0 <= self.seed < 2**32, "seed", "an integer in [0, 2**32)")
        _require(self.learning_starts >= 0, "learning_starts", "a non-negative integer")
        _require(self.updates_per_step >= 1, "updates_per_step", "an integer >= 1")
        _require(self.buffer_size > 0, "buffer_size", "a positive integer")
        _require(self.eval_every >= 0, "eval_every", "a non-negative integer")
        _require(self.eval_episodes >= 1, "eval_episodes", "an integer >= 1")
        _require(self.checkpoint_every >= 0, "checkpoint_every", "a non-negative integer")
        _require(self.log_every >= 1, "log_every", "an integer >= 1")
        _require(self.device in ("auto", "cpu", "cuda"), "device", "one of auto, cpu, cuda")
        _require(self.algo in ALGOS, "algo", f"one of {', '.join(ALGOS)}")
        _require(self.policy in POLICIES, "policy", f"one of {', '.join(POLICIES)}")
        _require(0.0 < self.increment_limit <= 1.0, "increment_limit", "a number in (0, 1]")
        _require(self.reward in REWARDS, "reward", "one of auto, known, learned")
        _require(
            self.termination in (*TERMINATIONS, "python") or ":" in self.termination,
            "termination",
            "one of auto, known, learned, never, or module:function",
        )


ALGOS = ("sac", "dim-sac", "mbpo", "mnm")
"""Training algorithms `dimctrl pretrain` knows."""
POLICIES = ("absolute", "incremental")
"""Policy forms (TrainConfig.policy)."""
REWARDS = ("auto", "known", "learned")
"""Values of TrainConfig.reward (dimctrl.models.outcomes)."""
TERMINATIONS = ("auto", "known", "learned", "never")
"""Named values of TrainConfig.termination, besides module:function (and python: a function
given to the trainer that cannot be imported by name)."""


def _require(ok: bool, name: str, expected: str) -> None:
    if not ok:
        raise ValueError(f"config field {name!r} must be {expected}")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of the annotation ``hint``: integers are integers (not booleans, not
    2.5), floats are finite real numbers, literals one of their values, tuples item by item."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args, strict=True))
    if origin is dict:
        return isinstance(value, dict) and all(_fits(k, args[0]) and _fits(v, args[1]) for k, v in value.items())
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True  # an annotation this check does not read


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a tuple of {_describe(args[0])}"
        return f"a tuple ({', '.join(_describe(a) for a in args)})"
    named = {bool: "True or False", int: "an integer", float: "a finite number", str: "a string",
             type(None): "None"}  # fmt: skip
    return named.get(hint, getattr(hint, "__name__", str(hint)))


def check_types(config: Any) -> None:
    """Refuse a config whose fields do not hold what their annotations say.

    Every config calls this first in ``__post_init__``, so that NaN, infinity, 2.5 steps, a
    string where a number belongs or a name outside a ``Literal`` is refused where the config
    is built, with the field named, instead of failing (or not failing) later.

    Raises
    ------
    ValueError
        Naming the field, what it must be and what it holds.
    """
    hints = _hints(type(config))  # type: ignore[arg-type]
    for f in dataclasses.fields(config):
        value, hint = getattr(config, f.name), hints[f.name]
        if not _fits(value, hint):
            raise ValueError(f"config field {f.name!r} must be {_describe(hint)}, got {value!r}")


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    return dataclasses.asdict(config)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from :func:`to_dict` output, checking field names.

    Raises
    ------
    ValueError
        If ``data`` holds a key that is not a field of ``cls``.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {', '.join(unknown)}; valid: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(cls(), name) if _has_default(fields[name]) else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = from_dict(type(default), value)
        elif isinstance(value, list) and (isinstance(default, tuple) or "tuple" in str(fields[name].type)):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[name] = value
    return cls(**kwargs)


def same_config(cls: type, recorded: Any, current: Any) -> bool:
    """Whether two :func:`to_dict` outputs describe the same ``cls`` config once both are rebuilt
    with today's defaults (a field added since ``recorded`` was written counts as its default);
    False for anything that does not rebuild."""
    try:
        return bool(from_dict(cls, recorded) == from_dict(cls, current))
    except (KeyError, TypeError, ValueError, AttributeError):
        return False


def _has_default(f: dataclasses.Field[Any]) -> bool:
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its source."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for prev, node in itertools.pairwise(body):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = node.value.value
    return docs
