"""Transition data sets for model fitting: collection, splitting, saving and loading.

Each row is one environment step with its one-step-lookback datum, the data the deep
incremental model needs: ``(s_t, a_{t-1}, a_t, s_{t+1}, r_t, terminated_t)``, plus the
episode and time index so that whole trajectories can be held out and rolled forward.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl import atomic
from dimctrl.errors import ArtifactError
from dimctrl.rollout import transitions, with_noise

_FLOAT = ("obs", "action", "prev_action", "next_obs", "reward")

RARE_SHARE = 0.01
"""A state coordinate that varies (or changes) in fewer than this share of the rows is
switched off by :meth:`TransitionData.scales`."""
_SAME = 1e-9  # relative difference below which two values count as equal
MIN_ROWS = 50
"""Fewest transitions :meth:`TransitionData.check_fittable` accepts."""


def input_scales(x: np.ndarray, floor: float = 1e-6, min_share: float = RARE_SHARE) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the rows of ``x`` ``(N, n)`` for standardising inputs; the
    deviation is infinite (the coordinate standardises to 0) where fewer than ``min_share`` of
    the rows differ from the median, and floored at ``floor`` elsewhere (see
    :meth:`TransitionData.scales`)."""
    median = np.median(x, 0)
    varies = np.mean(np.abs(x - median) > _SAME * (1.0 + np.abs(median)), 0) >= min_share
    return x.mean(0), np.where(varies, np.maximum(x.std(0), floor), np.inf)


@dataclass(frozen=True)
class TransitionData:
    """Transitions as numpy arrays with a common leading dimension N.

    Attributes
    ----------
    obs, next_obs : ndarray
        ``(N, n)`` states before and after the step.
    action, prev_action : ndarray
        ``(N, m)`` the action applied and the one applied a step earlier (zeros at an
        episode's first step).
    reward : ndarray
        ``(N,)``.
    terminated : ndarray
        ``(N,)`` bool; true when the step ended the episode by termination.
    episode, t : ndarray
        ``(N,)`` int; episode index and step index within the episode.
    """

    obs: np.ndarray
    action: np.ndarray
    prev_action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    episode: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.obs)
        for f in fields(self):
            arr = getattr(self, f.name)
            if not isinstance(arr, np.ndarray) or len(arr) != n:
                raise ValueError(f"transition field {f.name!r} must be an array of length {n}")
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise ValueError(
                f"obs and next_obs must be (N, n) of one shape, got {self.obs.shape}, {self.next_obs.shape}"
            )
        if self.action.ndim != 2 or self.prev_action.shape != self.action.shape:
            raise ValueError(
                f"action and prev_action must be (N, m), got {self.action.shape}, {self.prev_action.shape}"
            )
        for name in _FLOAT:
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"transition field {name!r} holds NaN or inf")

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def subset(self, index: np.ndarray) -> TransitionData:
        """Rows ``index`` (an integer or boolean array)."""
        return TransitionData(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concat(parts: list[TransitionData]) -> TransitionData:
        """Join data sets, renumbering episodes so they stay distinct."""
        out: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(TransitionData)}
        offset = 0
        for part in parts:
            for f in fields(part):
                value = getattr(part, f.name)
                out[f.name].append(value + offset if f.name == "episode" else value)
            offset += int(part.episode.max()) + 1 if len(part) else 0
        return TransitionData(**{k: np.concatenate(v) for k, v in out.items()})

    def split_episodes(self, holdout: float, rng: np.random.Generator) -> tuple[TransitionData, TransitionData]:
        """Split by whole episodes: ``(train, held_out)`` with about ``holdout`` of the rows held out."""
        episodes = np.unique(self.episode)
        rng.shuffle(episodes)
        sizes = np.array([np.sum(self.episode == e) for e in episodes])
        cut = int(np.searchsorted(np.cumsum(sizes), holdout * len(self)) + 1)
        held = np.isin(self.episode, episodes[: min(cut, len(episodes) - 1)])
        return self.subset(~held), self.subset(held)

    def scales(
        self, with_prev_action: bool, floor: float = 1e-6, min_share: float = RARE_SHARE
    ) -> dict[str, np.ndarray]:
        """Normaliser statistics: means and standard deviations of states, actions
        (optionally pooled with the previous actions) and one-step state changes.

        Two kinds of coordinate get a scale that switches them off instead of a standard
        deviation, since a tiny one would turn a value the data barely holds into a huge
        standardised number:

        * a state coordinate that differs from its median in fewer than ``min_share`` of
          the rows (a constraint force that is non-zero in 0.03% of the steps) is no input:
          ``s_std`` is infinite, so it standardises to 0 whatever its value;
        * a state coordinate that changes in fewer than ``min_share`` of the steps (the
          same force, Reacher's target) is held constant: ``d_std`` is 0, so a model predicts
          no change there and its losses and held-out errors leave that coordinate out.

        Without this one held-out row of such a coordinate could outweigh every other error
        by ten orders of magnitude and pick the elites by itself. Other standard deviations
        are floored at ``floor``.
        """
        actions = np.concatenate([self.action, self.prev_action]) if with_prev_action else self.action
        change = self.next_obs - self.obs
        moves = np.mean(np.abs(change) > _SAME * (1.0 + np.abs(self.obs)), 0) >= min_share
        s_mean, s_std = input_scales(self.obs, floor, min_share)
        return {
            "s_mean": s_mean,
            "s_std": s_std,
            "a_mean": actions.mean(0),
            "a_std": np.maximum(actions.std(0), floor),
            "d_std": np.where(moves, np.maximum(change.std(0), floor), 0.0),
        }

    def check_fittable(self, min_rows: int = MIN_ROWS) -> None:
        """Refuse data too small to fit a model on: a fit holds out whole episodes to score it,
        so it needs two episodes or more, and ``min_rows`` transitions.

        Raises
        ------
        ValueError
            Saying how much data there is and how much is needed.
        """
        episodes = len(np.unique(self.episode))
        if len(self) < min_rows:
            raise ValueError(f"{len(self)} transitions are too few to fit a model on; it needs at least {min_rows}")
        if episodes < 2:
            raise ValueError(
                f"the {len(self)} transitions form {episodes} episode: too few to fit a model on, which holds out "
                "whole episodes to score the fit; collect until a second episode begins (dm_control's last "
                "1000 steps)"
            )

    def save(self, path: str | os.PathLike[str], **meta: Any) -> None:
        """Write an ``.npz`` file atomically (``meta`` values are stored as strings)."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        arrays.update({f"meta_{k}": np.array(str(v)) for k, v in meta.items()})
        atomic.write_with(path, lambda f: np.savez_compressed(f, **arrays))

    @staticmethod
    def load(path: str | os.PathLike[str]) -> tuple[TransitionData, dict[str, str]]:
        """Read a file written by :meth:`save`; returns the data and its metadata.

        Raises
        ------
        ArtifactError
            If the file is missing, unreadable, lacks a field, or its arrays disagree.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as npz:
                contents = {k: npz[k] for k in npz.files}
        except FileNotFoundError as exc:
            raise ArtifactError(f"{path}: no such data file") from exc
        except Exception as exc:  # zipfile/numpy raise several types for damaged files
            raise ArtifactError(f"{path}: not a readable .npz data file ({type(exc).__name__}: {exc})") from exc
        names = [f.name for f in fields(TransitionData)]
        missing = [n for n in names if n not in contents]
        if missing:
            raise ArtifactError(f"{path}: data file lacks field(s) {', '.join(missing)}")
        try:
            data = TransitionData(**{n: contents[n] for n in names})
        except ValueError as exc:
            raise ArtifactError(f"{path}: {exc}") from exc
        meta = {k.removeprefix("meta_"): str(v) for k, v in contents.items() if k.startswith("meta_")}
        return data, meta


def smooth_random_actor(
    low: np.ndarray, high: np.ndarray, rng: np.random.Generator, keep: float = 0.8, scale: float = 0.4
) -> Callable[[np.ndarray], np.ndarray]:
    """Exploration ``a <- clip(keep * a + scale * U(low, high))``: random but correlated in time.

    Call the returned function's ``reset()`` attribute at episode starts.
    """
    state = {"a": np.zeros_like(low)}

    def act(obs: np.ndarray) -> np.ndarray:
        state["a"] = np.clip(keep * state["a"] + scale * rng.uniform(low, high), low, high)
        return state["a"].astype(np.float32)

    act.reset = lambda: state.update(a=np.zeros_like(low))  # type: ignore[attr-defined]
    return act


def collect(
    env: Any,
    steps: int,
    act: Callable[[np.ndarray], np.ndarray],
    seed: int,
    action_noise: float = 0.0,
    rng: np.random.Generator | None = None,
) -> TransitionData:
    """Run ``act`` in ``env`` for ``steps`` steps and record the transitions.

    Parameters
    ----------
    env : gymnasium.Env
        The environment (reset with ``seed`` for the first episode).
    steps : int
        Transitions to record.
    act : callable
        ``obs -> action``; if it has a ``reset()`` attribute, that is called at every
        episode start.
    seed : int
        Seed of the first reset.
    action_noise : float
        Standard deviation of Gaussian noise added to ``act``'s actions, as a fraction of
        the action range (to widen a deterministic policy's data); actions are clipped.
    rng : numpy Generator, optional
        Source of the action noise.
    """
    if steps < 1:
        raise ValueError(f"collect needs steps >= 1, got {steps}")
    if not (np.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"action_noise must be a finite share of the action range >= 0, got {action_noise}")
    rng = rng or np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high

    def as_sent(obs: np.ndarray) -> np.ndarray:
        return np.asarray(act(obs), dtype=np.float32)

    as_sent.reset = getattr(act, "reset", None)  # type: ignore[attr-defined]
    std = action_noise * (high - low) / 2 if action_noise else None
    actor = with_noise(as_sent, low, high, rng, std=std, batched=False) if std is not None else as_sent
    rows: dict[str, list[Any]] = {f.name: [] for f in fields(TransitionData)}
    prev = np.zeros(env.action_space.shape, dtype=np.float32)
    for step in itertools.islice(transitions(env, actor, seed), steps):
        for name in ("obs", "action", "next_obs", "reward", "terminated", "episode", "t"):
            rows[name].append(getattr(step, name))
        rows["prev_action"].append(prev if step.t else np.zeros_like(prev))
        prev = step.action
    dtypes = {"terminated": bool, "episode": np.int64, "t": np.int64}
    return TransitionData(**{k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in rows.items()})
