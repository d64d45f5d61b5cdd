"""Rewards and terminations of imagined transitions, on any task.

Model-based training scores each imagined step ``(s, a, s')`` with a reward and asks
whether it ended the episode. For four tasks dimctrl knows both functions
(:mod:`dimctrl.models.tasks`); elsewhere they come from data or from the user:

=================== ===========================================================================
source              what it is
=================== ===========================================================================
known               the hand-written function of one of the four tasks (exact or nearly so)
learned (reward)    :class:`RewardModel`, an MLP ``r(s, a, s')`` fitted on the real transitions
                    at every model refit
learned (done)      :class:`TerminationModel`, a classifier ``P(done | s')`` fitted on the real
                    transitions; it predicts "never" until a termination has been seen
never               imagined episodes never end (dm_control suite tasks never terminate)
``module:function`` the user's termination: called with the ``(B, n)`` next observations as a
                    float64 NumPy array, it returns ``(B,)`` booleans; checked on the task's own
                    observations before training starts (:func:`user_termination`)
=================== ===========================================================================

``auto`` (the default of both) picks ``known`` where dimctrl knows the task; otherwise the
learned reward, and for termination ``never`` on dm_control tasks and the learned classifier on
Gymnasium tasks (whose terminations are health checks on the state: Walker2d, Hopper, Ant).

Why the reward is learned beside the dynamics model rather than as one more output of it (as
MBPO's ensemble does): a reward of ``(s, a, s')`` sees the next state, so on a task whose reward
is a function of the state reached (a height, a velocity, a distance to a target) it has to
learn that function only, not the dynamics again; it serves every dynamics model alike (the
deep incremental model's output is a state increment linear in the action change, no place
for a reward) and the simulator oracle too.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from dimctrl.config import REWARDS, TERMINATIONS, FitConfig
from dimctrl.errors import DimctrlError
from dimctrl.models.data import TransitionData, input_scales
from dimctrl.models.fit import FitReport, fit_model
from dimctrl.models.incremental import standardised_change
from dimctrl.models.tasks import TaskFunctions, never_terminated, task_functions
from dimctrl.networks import mlp

HIDDEN = (200, 200)
"""Hidden widths of the reward model and the termination classifier."""


def _as_float(x: np.ndarray) -> Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


class RewardModel(nn.Module):
    """A learned reward ``r(s, a, s')``: an MLP on the standardised state, action and state change.

    Fitted by :func:`~dimctrl.models.fit.fit_model` (the same early stopping as the dynamics
    models) to the standardised reward; its held-out error is the mean squared error in units
    of the reward's variance (1.0 = "predict the mean reward").
    """

    s_mean: Tensor
    s_std: Tensor
    a_mean: Tensor
    a_std: Tensor
    d_std: Tensor
    r_mean: Tensor
    r_std: Tensor

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...] = HIDDEN) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden = obs_dim, action_dim, tuple(hidden)
        self.net = mlp(2 * obs_dim + action_dim, 1, self.hidden, activation=nn.SiLU)
        for name, size in (("s_mean", obs_dim), ("s_std", obs_dim), ("a_mean", action_dim), ("a_std", action_dim)):
            self.register_buffer(name, torch.zeros(size) if name.endswith("mean") else torch.ones(size))
        self.register_buffer("d_std", torch.ones(obs_dim))
        self.register_buffer("r_mean", torch.zeros(()))
        self.register_buffer("r_std", torch.ones(()))

    def set_normalizer(self, data: TransitionData) -> None:
        """Input scales as the dynamics models take them, and the reward's mean and spread."""
        for name, value in data.scales(with_prev_action=False).items():
            getattr(self, name).copy_(_as_float(value))
        self.r_mean.copy_(torch.tensor(float(data.reward.mean())))
        self.r_std.copy_(torch.tensor(max(float(data.reward.std()), 1e-6)))

    def rows(self, data: TransitionData, device: torch.device | str = "cpu") -> tuple[Tensor, ...]:
        """``(s, a, s', r)`` as float32 tensors, the rows :meth:`loss` and :meth:`errors` take."""
        return tuple(_as_float(x).to(device) for x in (data.obs, data.action, data.next_obs, data.reward))

    def _standardised(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        x = torch.cat([(s - self.s_mean) / self.s_std, (a - self.a_mean) / self.a_std,
                       standardised_change(s_next - s, self.d_std)], -1)  # fmt: skip
        return self.net(x).squeeze(-1)

    def forward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """Rewards ``(B,)`` of the transitions ``(s, a, s')`` (differentiable in ``s'``)."""
        return self.r_mean + self.r_std * self._standardised(s, a, s_next)

    def loss(self, s: Tensor, a: Tensor, s_next: Tensor, r: Tensor) -> Tensor:
        """Mean squared error of the standardised reward."""
        return self.errors(s, a, s_next, r)

    def errors(self, s: Tensor, a: Tensor, s_next: Tensor, r: Tensor) -> Tensor:
        """Mean squared error in units of the reward's variance (a scalar)."""
        return (self._standardised(s, a, s_next) - (r - self.r_mean) / self.r_std).square().mean()


class TerminationModel(nn.Module):
    """A learned termination ``P(done | s')``: a classifier on the standardised next state.

    Fitted by binary cross-entropy with the same early stopping; an imagined step ends the
    episode where the probability exceeds one half. Until it has been fitted on data holding a
    termination (:attr:`seen`), it predicts that no step ends an episode.
    """

    s_mean: Tensor
    s_std: Tensor
    seen: Tensor

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = HIDDEN) -> None:
        super().__init__()
        self.obs_dim, self.hidden = obs_dim, tuple(hidden)
        self.net = mlp(obs_dim, 1, self.hidden, activation=nn.SiLU)
        self.register_buffer("s_mean", torch.zeros(obs_dim))
        self.register_buffer("s_std", torch.ones(obs_dim))
        self.register_buffer("seen", torch.zeros((), dtype=torch.bool))

    def set_normalizer(self, data: TransitionData) -> None:
        """Scales of the next states (coordinates the data holds constant standardise to 0)."""
        mean, std = input_scales(data.next_obs)
        self.s_mean.copy_(_as_float(mean))
        self.s_std.copy_(_as_float(std))

    def rows(self, data: TransitionData, device: torch.device | str = "cpu") -> tuple[Tensor, ...]:
        """``(s', done)`` as float32 tensors."""
        return _as_float(data.next_obs).to(device), _as_float(data.terminated.astype(np.float32)).to(device)

    def logits(self, s_next: Tensor) -> Tensor:
        """Logits ``(B,)`` of "this step ended the episode"."""
        x = torch.nan_to_num((s_next - self.s_mean) / self.s_std, nan=0.0)
        return self.net(x).squeeze(-1)

    def forward(self, s_next: Tensor) -> Tensor:
        """Whether each step ends the episode ``(B,)`` (bool); non-finite states always do."""
        if not bool(self.seen):
            return ~torch.isfinite(s_next).all(-1)
        return (self.logits(s_next) > 0) | ~torch.isfinite(s_next).all(-1)

    def loss(self, s_next: Tensor, done: Tensor) -> Tensor:
        return self.errors(s_next, done)

    def errors(self, s_next: Tensor, done: Tensor) -> Tensor:
        """Binary cross-entropy (a scalar)."""
        return F.binary_cross_entropy_with_logits(self.logits(s_next), done)


@dataclass(frozen=True)
class ClassifierScore:
    """How a termination classifier does on held-out transitions against the true labels."""

    accuracy: float
    balanced_accuracy: float
    precision: float | None
    recall: float | None
    terminations: int
    rows: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def score_termination(predicted: np.ndarray, true: np.ndarray) -> ClassifierScore:
    """Accuracy, balanced accuracy, precision and recall of ``predicted`` against ``true`` labels."""
    predicted, true = np.asarray(predicted, bool), np.asarray(true, bool)
    tp = int((predicted & true).sum())
    tn = int((~predicted & ~true).sum())
    positives, negatives, flagged = int(true.sum()), int((~true).sum()), int(predicted.sum())
    recall = tp / positives if positives else None
    specificity = tn / negatives if negatives else None
    parts = [x for x in (recall, specificity) if x is not None]
    return ClassifierScore(
        accuracy=float((predicted == true).mean()) if len(true) else float("nan"),
        balanced_accuracy=float(np.mean(parts)) if parts else float("nan"),
        precision=tp / flagged if flagged else None,
        recall=recall,
        terminations=positives,
        rows=len(true),
    )


def fit_outcomes(
    train: TransitionData, test: TransitionData, fit: FitConfig, seed: int
) -> tuple[dict[str, RewardModel | TerminationModel], dict[str, Any]]:
    """Fit a reward model, and a termination classifier where ``train`` holds terminations, and
    score them on ``test`` (``dimctrl fit-model``: held-out episodes).

    Returns
    -------
    parts : dict
        ``reward`` and, where fitted, ``termination``.
    scores : dict
        ``reward``: the held-out error in units of the reward's variance (as
        :meth:`RewardModel.errors`), and its root mean squared error in reward units;
        ``termination`` (where fitted): :class:`ClassifierScore` against the data's labels.
    """
    reward = RewardModel(train.obs_dim, train.action_dim)
    report = fit_model(reward, train, fit, seed=seed)
    parts: dict[str, RewardModel | TerminationModel] = {"reward": reward.eval()}
    with torch.no_grad():
        rows = reward.rows(test)
        error = float(reward.errors(*rows))
        rmse = float((reward(*rows[:3]) - rows[3]).square().mean().sqrt())
    scores: dict[str, Any] = {"reward": {"holdout_error": error, "rmse": rmse, "fit": report.to_dict()}}
    if train.terminated.any():
        done = TerminationModel(train.obs_dim)
        done.seen.fill_(True)
        report = fit_model(done, train, fit, seed=seed)
        parts["termination"] = done.eval()
        with torch.no_grad():
            predicted = done(_as_float(test.next_obs)).numpy()
        scores["termination"] = {**score_termination(predicted, test.terminated).to_dict(), "fit": report.to_dict()}
    return parts, scores


# -- the user's termination function ----------------------------------------------------------

TerminationFn = Callable[[np.ndarray], Any]


def user_termination(spec: str, sample: np.ndarray) -> TerminationFn:
    """Import ``module:function`` and check it on ``sample``, a ``(B, n)`` batch of observations.

    Raises
    ------
    DimctrlError
        Naming what is wrong: the form of ``spec``, a module that cannot be imported, a missing
        or non-callable attribute, a signature that does not take one argument, an exception
        raised on the sample, or a result that is not ``(B,)`` booleans.
    """
    module_name, sep, name = spec.partition(":")
    if not sep or not module_name or not name:
        raise DimctrlError(f"--termination {spec!r}: expected auto, known, learned, never or module:function")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or whatever the module raises while it loads
        why = f"{type(exc).__name__}: {exc}"
        raise DimctrlError(f"--termination {spec}: cannot import module {module_name!r} ({why})") from None
    fn: Any = module
    for part in name.split("."):
        fn = getattr(fn, part, None)
    if fn is None or not callable(fn):
        raise DimctrlError(f"--termination {spec}: module {module_name!r} has no function {name!r}")
    check_termination(fn, sample, spec)
    return fn


def check_termination(fn: Callable[..., Any], sample: np.ndarray, label: str) -> None:
    """Refuse a termination function that does not map ``(B, n)`` observations to ``(B,)`` booleans."""
    try:
        inspect.signature(fn).bind(sample)
    except TypeError:
        raise DimctrlError(
            f"termination {label}: it must take one argument, the (B, n) next observations; "
            f"its signature is {inspect.signature(fn)}"
        ) from None
    except ValueError:  # a builtin without a signature: let the call decide
        pass
    try:
        out = fn(sample.copy())
    except Exception as exc:
        raise DimctrlError(
            f"termination {label}: raised {type(exc).__name__} on a ({sample.shape[0]}, {sample.shape[1]}) batch "
            f"of the task's observations: {exc}"
        ) from None
    if isinstance(out, Tensor):
        out = out.detach().cpu().numpy()
    arr = np.asarray(out)
    if arr.dtype != np.bool_:
        raise DimctrlError(
            f"termination {label}: returned {arr.dtype} values; it must return booleans "
            f"(a NumPy bool array of shape ({sample.shape[0]},), one per observation)"
        )
    if arr.shape != (sample.shape[0],):
        raise DimctrlError(
            f"termination {label}: returned shape {arr.shape} for {sample.shape[0]} observations; expected "
            f"({sample.shape[0]},)"
        )


def _numpy_termination(fn: TerminationFn) -> Callable[[Tensor], Tensor]:
    def terminated(s_next: Tensor) -> Tensor:
        out = np.asarray(fn(s_next.detach().cpu().double().numpy()), dtype=bool)
        return torch.as_tensor(out, device=s_next.device) | ~torch.isfinite(s_next).all(-1)

    return terminated


# -- the pair used by training -----------------------------------------------------------------


def resolve(env_id: str, reward: str, termination: str) -> tuple[str, str]:
    """The sources ``auto`` stands for on ``env_id``, and a check that ``known`` exists there.

    Returns
    -------
    tuple of str
        ``(reward, termination)``, each ``known``, ``learned``, ``never``, a ``module:function``
        or ``python`` (a Python function given to the trainer, not importable by name).

    Raises
    ------
    DimctrlError
        On an unknown name, or ``known`` for a task whose functions dimctrl does not know.
    """
    if reward not in REWARDS:
        raise DimctrlError(f"--reward {reward!r}: choose from {', '.join(REWARDS)}")
    if termination not in (*TERMINATIONS, "python") and ":" not in termination:
        raise DimctrlError(f"--termination {termination!r}: choose from {', '.join(TERMINATIONS)} or module:function")
    known = task_functions(env_id) is not None
    for what, value in (("reward", reward), ("termination", termination)):
        if value == "known" and not known:
            from dimctrl.models.tasks import known_tasks

            raise DimctrlError(
                f"--{what} known: dimctrl knows the reward and termination of {', '.join(known_tasks())} only, not "
                f"of {env_id}; use --{what} learned"
                + (" (or never, or module:function)" if what == "termination" else "")
            )
    if reward == "auto":
        reward = "known" if known else "learned"
    if termination == "auto":
        termination = "known" if known else ("never" if env_id.startswith("dmc:") else "learned")
    return reward, termination


class Outcomes:
    """The reward and termination functions imagined transitions are scored with, for one run.

    Parameters
    ----------
    env_id : str
        The task.
    obs_dim, action_dim : int
        The robot's observation and action widths.
    reward, termination : str
        Sources (see the module docstring); ``auto`` is resolved by :func:`resolve`.
    device : torch.device
        Where the learned parts live.
    termination_fn : callable, optional
        A Python termination function (checked by :func:`check_termination` by the caller);
        it replaces ``termination``.
    """

    def __init__(
        self,
        env_id: str,
        obs_dim: int,
        action_dim: int,
        reward: str,
        termination: str,
        device: torch.device,
        termination_fn: TerminationFn | None = None,
    ) -> None:
        self.reward_source, self.termination_source = resolve(env_id, reward, termination)
        known: TaskFunctions | None = task_functions(env_id)
        self.reward_model = RewardModel(obs_dim, action_dim).to(device) if self.reward_source == "learned" else None
        learn_done = self.termination_source == "learned" and termination_fn is None
        self.termination_model = TerminationModel(obs_dim).to(device) if learn_done else None
        self._optimizers = {
            name: torch.optim.Adam(m.parameters(), lr=1e-3)
            for name, m in (("reward", self.reward_model), ("termination", self.termination_model))
            if m is not None
        }
        self.reports: dict[str, FitReport] = {}
        self.reward: Callable[[Tensor, Tensor, Tensor], Tensor]
        self.terminated: Callable[[Tensor], Tensor]
        if self.reward_model is not None:
            self.reward = self.reward_model
        else:
            assert known is not None  # resolve() refused "known" otherwise
            self.reward = known.reward
        if termination_fn is not None:
            self.terminated = _numpy_termination(termination_fn)
        elif self.termination_model is not None:
            self.terminated = self.termination_model
        elif self.termination_source == "never":
            self.terminated = never_terminated
        elif self.termination_source == "known":
            assert known is not None
            self.terminated = known.terminated
        else:  # a module:function recorded in the config
            raise DimctrlError(
                f"termination {self.termination_source}: load it with user_termination() and pass it as termination_fn"
            )

    @property
    def learned(self) -> dict[str, RewardModel | TerminationModel]:
        """The learned parts by name (``reward``, ``termination``), those this run has."""
        parts: dict[str, RewardModel | TerminationModel | None] = {
            "reward": self.reward_model,
            "termination": self.termination_model,
        }
        return {k: v for k, v in parts.items() if v is not None}

    def refit(self, data: TransitionData, fit: FitConfig, seed: int) -> None:
        """Refit the learned parts on the real transitions (warm start, early stopping)."""
        for name, model in self.learned.items():
            if name == "termination":
                assert isinstance(model, TerminationModel)
                if not data.terminated.any():
                    continue  # nothing to learn from yet: it keeps predicting "never"
                model.seen.fill_(True)
            model.train()
            self.reports[name] = fit_model(model, data, fit, seed=seed, optimizer=self._optimizers[name])
            model.eval()

    def metrics(self) -> dict[str, float]:
        """Held-out errors of the learned parts' last fits, for the training log."""
        return {f"model/{name}_holdout_error": r.holdout_error for name, r in self.reports.items()}

    def state_dict(self) -> dict[str, Any]:
        return {
            "models": {k: v.state_dict() for k, v in self.learned.items()},
            "optimizers": {k: o.state_dict() for k, o in self._optimizers.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, model in self.learned.items():
            model.load_state_dict(state["models"][name])
            self._optimizers[name].load_state_dict(state["optimizers"][name])
